"""Logs, metrics and /healthz (server/observability.py, docs/monitoring.md) through
TestClient: what the public and an admin see, the write check, the counters."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from server.admin.tokens import create_token
from server.app import create_app
from server.config import Settings
from server.db import make_engine, upgrade
from server.observability import (
    REGISTRY,
    AccessFilter,
    JsonFormatter,
    hide_password,
    register_secret,
    scrub,
)
from server.study.models.study import Study
from server.study.service import advance, allocate
from tests.study.wsclient import Sock

STUDY = """
id = "obs-test"
name = "observability test"
maps = ["open"]
conditions = ["timeopt"]
trials_per_participant = 1
practice_trials = 1
"""


def _app(tmp_path: Path, url: str | None = None) -> Any:
    url = url or f"sqlite:///{tmp_path / 'obs.db'}"
    upgrade(url)
    (tmp_path / "study.toml").write_text(STUDY)
    settings = Settings(
        env="test",
        database_url=url,
        study_file=tmp_path / "study.toml",
        min_key_interval_ms=0,
        secret_key="k" * 40,
        max_frames_per_second=1000.0,
        trainer="off",
    )
    return create_app(settings)


def _token(app: Any, scope: str = "read") -> str:
    with app.state.runtime.database().write() as session:
        _, token = create_token(session, f"obs-{scope}", scope)
    return token


def _participant(app: Any, worker: str) -> str:
    with app.state.runtime.db.sessions() as s:
        alloc = allocate(
            s,
            app.state.runtime.study,
            platform="mturk",
            worker_id=worker,
            assignment_id=f"A-{worker}",
            hit_id="H",
            external_session_id=None,
            secret=app.state.runtime.settings.secret_key,
        )
        advance(s, alloc.participant, "consented")
        s.commit()
        return alloc.token


def _samples(text: str) -> dict[str, float]:
    """``name{labels}`` -> value of a Prometheus text exposition."""
    out: dict[str, float] = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, _, value = line.rpartition(" ")
            out[name] = float(value)
    return out


WRITER_METRICS = ("assistlab_writer_", "assistlab_keys_applied_total", "assistlab_ack_latency")


def _settled(client: TestClient, headers: dict[str, str]) -> dict[str, float]:
    """``/metrics`` once the writers are between batches. The registry is the process's:
    a writer (this app's, or one of a test before it still storing its last rows) counts
    a batch in several metrics one after the other, so a scrape in the middle of that
    sees the batch in some and not yet in others. Two scrapes alike, 50 ms apart, are
    between batches."""

    def writer_part(sample: dict[str, float]) -> dict[str, float]:
        return {k: v for k, v in sample.items() if k.startswith(WRITER_METRICS)}

    last = _samples(client.get("/metrics", headers=headers).text)
    for _ in range(100):
        time.sleep(0.05)
        now = _samples(client.get("/metrics", headers=headers).text)
        if writer_part(now) == writer_part(last):
            return now
        last = now
    raise AssertionError("the writer metrics did not settle in 5 s")


def _value(name: str, labels: dict[str, str] | None = None) -> float:
    return REGISTRY.get_sample_value(name, labels or {}) or 0.0


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(_app(tmp_path)) as c:
        yield c


# --- /healthz ---------------------------------------------------------------------------


def test_healthz_tells_the_public_only_the_status(client: TestClient) -> None:
    r = client.get("/healthz")
    assert r.status_code == 200
    assert r.json() == {"status": "ok"}
    assert r.headers["content-type"] == "application/json"


def test_healthz_gives_an_admin_token_the_details(client: TestClient) -> None:
    r = client.get("/healthz", headers={"Authorization": f"Bearer {_token(client.app)}"})
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ok"
    assert body["study"] == "obs-test"
    assert set(body["database"]) >= {"backend", "url", "read", "write", "checked_at"}
    write = body["database"]["write"]
    assert write["ok"] is True
    assert write["error"] is None
    assert write["lock_held_ms"] >= 0  # SQLite: through the app's write lock
    assert body["models"] == {"prior": 0, "learned": None}


def test_healthz_refuses_a_wrong_token(client: TestClient) -> None:
    r = client.get("/healthz", headers={"Authorization": "Bearer al_not-a-token"})
    assert r.status_code == 401


def test_healthz_write_check_is_cached_and_leaves_nothing(client: TestClient) -> None:
    app: Any = client.app
    check = app.state.runtime.health
    check.invalidate()
    before = check.runs
    for _ in range(20):
        assert client.get("/healthz").status_code == 200
    assert check.runs == before + 1  # a flood of requests: one write check
    with app.state.runtime.database().read() as s:
        ids = s.scalars(sa.select(Study.id)).all()
    assert ids == ["obs-test"]  # the check's row was rolled back


def test_healthz_is_unavailable_when_sqlite_refuses_writes(client: TestClient) -> None:
    """A read-only SQLite database (query_only on every new connection): SELECT 1 still
    answers, the write check does not."""
    app: Any = client.app
    db = app.state.runtime.database()

    def read_only(dbapi_connection: Any, _record: Any) -> None:
        dbapi_connection.execute("PRAGMA query_only=ON")

    sa.event.listen(db.engine, "connect", read_only)
    db.engine.dispose()  # new connections, read-only
    try:
        app.state.runtime.health.invalidate()
        r = client.get("/healthz")
        assert r.status_code == 503
        assert r.json() == {"status": "unavailable"}
        sa.event.remove(db.engine, "connect", read_only)
        db.engine.dispose()
        time.sleep(0.01)
        app.state.runtime.health.invalidate()
        assert client.get("/healthz").status_code == 200
    finally:
        if sa.event.contains(db.engine, "connect", read_only):
            sa.event.remove(db.engine, "connect", read_only)
        db.engine.dispose()


@pytest.mark.postgres
def test_healthz_is_unavailable_when_postgres_refuses_inserts(
    tmp_path: Path, postgres_url: str
) -> None:
    """The app connects as a role of its own; REVOKE INSERT makes /healthz 503 although
    SELECT 1 still answers."""
    role = "assistlab_obs_" + postgres_url.rsplit("_", 1)[-1]
    upgrade(postgres_url)
    admin = make_engine(postgres_url, isolation_level="AUTOCOMMIT", poolclass=sa.pool.NullPool)
    with admin.connect() as conn:
        conn.exec_driver_sql(f'CREATE ROLE "{role}" LOGIN')
        conn.exec_driver_sql(f'GRANT ALL ON ALL TABLES IN SCHEMA public TO "{role}"')
        conn.exec_driver_sql(f'GRANT ALL ON ALL SEQUENCES IN SCHEMA public TO "{role}"')
    url = sa.make_url(postgres_url).set(username=role, password="s3cret-pw")
    try:
        app = _app(tmp_path, url.render_as_string(hide_password=False))
        with TestClient(app) as client:
            headers = {"Authorization": f"Bearer {_token(app)}"}
            r = client.get("/healthz", headers=headers)
            assert r.status_code == 200, r.text
            shown = r.json()["database"]["url"]
            assert shown == url.render_as_string(hide_password=True)
            assert "s3cret-pw" not in r.text
            assert "***" in r.json()["database"]["url"]
            with admin.connect() as conn:
                conn.exec_driver_sql(f'REVOKE INSERT ON study FROM "{role}"')
            app.state.runtime.health.invalidate()
            r = client.get("/healthz")
            assert r.status_code == 503
            assert r.json() == {"status": "unavailable"}
            app.state.runtime.health.invalidate()
            r = client.get("/healthz", headers=headers)
            body = r.json()
            assert body["database"]["read"]["ok"] is True
            assert body["database"]["write"]["ok"] is False
            assert "InsufficientPrivilege" in body["database"]["write"]["error"]
    finally:
        with admin.connect() as conn:
            conn.exec_driver_sql(
                f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE usename = '{role}'"
            )
            conn.exec_driver_sql(f'REVOKE ALL ON ALL TABLES IN SCHEMA public FROM "{role}"')
            conn.exec_driver_sql(f'REVOKE ALL ON ALL SEQUENCES IN SCHEMA public FROM "{role}"')
            conn.exec_driver_sql(f'DROP ROLE "{role}"')
        admin.dispose()


# --- /metrics ---------------------------------------------------------------------------


def test_metrics_need_an_admin_credential(client: TestClient) -> None:
    assert client.get("/metrics").status_code == 401
    assert client.get("/metrics", headers={"Authorization": "Bearer al_wrong"}).status_code == 401
    assert client.get("/metrics", headers={"Authorization": "Basic eDp5"}).status_code == 401
    ok = client.get("/metrics", headers={"Authorization": f"Bearer {_token(client.app)}"})
    assert ok.status_code == 200
    assert ok.headers["content-type"].startswith("text/plain")
    assert "assistlab_keys_applied_total" in ok.text


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def any_client(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[TestClient]:
    url = None if request.param == "sqlite" else request.getfixturevalue("postgres_url")
    with TestClient(_app(tmp_path, url)) as c:
        yield c


def test_metrics_count_every_key_played(any_client: TestClient) -> None:
    client = any_client
    app: Any = client.app
    headers = {"Authorization": f"Bearer {_token(app)}"}
    before = _settled(client, headers)
    played = 0
    for n in range(2):
        token = _participant(app, f"M{n}")
        with client.websocket_connect("/ws") as ws:
            sock = Sock(ws, token)
            sock.hello()
            assert _value("assistlab_game_sockets") >= 1
            for seq, key in enumerate(["up", "rotate", "right", "up", "down"]):
                sock.press(seq, key)
                played += 1
    after = _settled(client, headers)

    def delta(name: str) -> float:
        return after.get(name, 0.0) - before.get(name, 0.0)

    assert delta("assistlab_keys_applied_total") == played
    assert delta("assistlab_ack_latency_seconds_count") == played
    assert delta('assistlab_ack_latency_seconds_bucket{le="+Inf"}') == played
    assert 0 < delta("assistlab_ack_latency_seconds_sum") < played * 5.0
    assert delta('assistlab_writer_rows_total{table="step"}') == played
    rows = sum(delta(f'assistlab_writer_rows_total{{table="{t}"}}') for t in ("step", "event"))
    assert delta("assistlab_writer_batch_rows_sum") == rows + delta(
        'assistlab_writer_rows_total{table="keydown"}'
    )
    assert delta("assistlab_writer_batch_rows_count") >= 1
    assert delta("assistlab_writer_batch_seconds_count") >= delta(
        "assistlab_writer_batch_rows_count"
    )
    assert after["assistlab_game_sockets"] == before.get("assistlab_game_sockets", 0.0)
    assert after['assistlab_model_version{kind="prior"}'] == 0
    assert after['assistlab_model_version{kind="learned"}'] == -1


# --- logs -------------------------------------------------------------------------------


def _access_record(target: str) -> logging.LogRecord:
    return logging.LogRecord(
        "uvicorn.access",
        logging.INFO,
        __file__,
        1,
        '%s - "%s %s HTTP/%s" %d',
        ("127.0.0.1:5000", "GET", target, "1.1", 200),
        None,
    )


def test_the_access_filter_cuts_the_query_string() -> None:
    record = _access_record("/?workerId=W-SECRET&assignmentId=A-SECRET")
    assert AccessFilter().filter(record)
    assert "SECRET" not in record.getMessage()
    assert record.getMessage() == '127.0.0.1:5000 - "GET / HTTP/1.1" 200'
    line = json.loads(JsonFormatter().format(record))
    assert line["path"] == "/"
    assert line["method"] == "GET"
    assert line["status"] == 200
    assert line["client"] == "127.0.0.1:5000"
    assert set(line) >= {"time", "level", "logger", "message", "duration_ms"}
    ws = logging.LogRecord(
        "uvicorn.error",
        logging.INFO,
        __file__,
        1,
        '%s - "WebSocket %s" [accepted]',
        ("127.0.0.1:5000", "/ws?token=T-SECRET"),
        None,
    )
    AccessFilter().filter(ws)
    assert ws.getMessage() == '127.0.0.1:5000 - "WebSocket /ws" [accepted]'


def test_passwords_and_secrets_are_scrubbed() -> None:
    url = "postgresql+psycopg://app:pa55word@db.example:5432/study"
    assert hide_password(url) == "postgresql+psycopg://app:***@db.example:5432/study"
    assert "pa55word" not in scrub(f"cannot connect to {url}")
    register_secret("a-registered-secret")
    assert scrub("the key is a-registered-secret.") == "the key is ***."


def test_json_lines_scrub_tracebacks_too() -> None:
    try:
        raise RuntimeError("could not connect to postgresql://app:tr4ceback-pw@db/x")
    except RuntimeError:
        import sys

        record = logging.LogRecord(
            "server.x",
            logging.ERROR,
            __file__,
            1,
            "failed on %s",
            ("sqlite:///a.db",),
            sys.exc_info(),
        )
    line = json.loads(JsonFormatter().format(record))
    assert line["message"] == "failed on sqlite:///a.db"
    assert "tr4ceback-pw" not in line["exc_info"]
    assert "postgresql://app:***@db/x" in line["exc_info"]


def test_serve_prepares_the_multiprocess_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os

    from server.observability import MULTIPROC_ENV, prepare_metrics_dir

    monkeypatch.delenv(MULTIPROC_ENV, raising=False)
    assert prepare_metrics_dir(1) is None  # one process, no variable: values in memory
    made = prepare_metrics_dir(3)
    assert made is not None
    assert os.environ[MULTIPROC_ENV] == made
    assert Path(made).is_dir()
    # a directory of the operator's: a previous run's files go, this process's stay
    given = tmp_path / "metrics"
    given.mkdir()
    (given / "counter_999999.db").write_bytes(b"old")
    (given / "gauge_livesum_999998.db").write_bytes(b"old")
    (given / f"counter_{os.getpid()}.db").write_bytes(b"mine")
    (given / "notes.txt").write_text("kept")
    monkeypatch.setenv(MULTIPROC_ENV, str(given))
    assert prepare_metrics_dir(2) == str(given)
    assert sorted(p.name for p in given.iterdir()) == [f"counter_{os.getpid()}.db", "notes.txt"]
