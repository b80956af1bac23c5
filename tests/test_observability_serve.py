"""What a real ``assistlab serve`` logs and exports (docs/monitoring.md): paths without
query strings, no tokens and no database password in any line, JSON lines, and one
/metrics scrape that adds up every worker's keys (prometheus-client's multiprocess mode).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import httpx2
import pytest
import sqlalchemy as sa
from websockets.sync.client import connect

from server.admin.tokens import create_token
from server.bots import run_bots
from server.bots.local import local_server
from server.db import make_engine, session_factory, upgrade
from server.study.models.study import Step

STUDY = """
id = "obs-serve"
name = "observability through serve"
maps = ["open"]
conditions = ["timeopt"]
trials_per_participant = 1
practice_trials = 1
"""
FAST = {
    "ASSISTLAB_MIN_KEY_INTERVAL_MS": "0",
    "ASSISTLAB_MAX_FRAMES_PER_SECOND": "100000",
    "ASSISTLAB_TRAINER": "off",
}


def _console_cookie(url: str) -> str:
    """The session cookie of a new researcher account (as /admin/login sets it)."""
    from server.admin.sessions import open_session
    from server.admin.users import create_user

    engine = make_engine(url, poolclass=sa.pool.NullPool)
    try:
        with session_factory(engine).begin() as session:
            user = create_user(session, "obs-researcher", "a long enough password", scope="read")
            _, cookie = open_session(session, user)
    finally:
        engine.dispose()
    return cookie


def _admin_token(url: str) -> str:
    engine = make_engine(url, poolclass=sa.pool.NullPool)
    try:
        with session_factory(engine).begin() as session:
            _, token = create_token(session, "obs-serve", "read")
    finally:
        engine.dispose()
    return token


def _play_one(base: str, worker: str) -> list[str]:
    """Join through the MTurk page's query string, consent, hello and a few keys; the
    secrets that went over the wire."""
    page = httpx2.get(
        f"{base}/?workerId={worker}&assignmentId=ASSIGN-{worker}&hitId=HIT-{worker}"
        "&turkSubmitTo=https%3A%2F%2Fworkersandbox.mturk.com",
        timeout=10,
    )
    assert page.status_code == 200
    r = httpx2.post(
        f"{base}/api/join",
        json={"platform": "local", "worker_id": worker, "assignment_id": f"ASSIGN-{worker}"},
        timeout=10,
    )
    assert r.status_code == 201, r.text
    token: str = r.json()["token"]
    auth = {"Authorization": f"Bearer {token}"}
    assert httpx2.post(f"{base}/api/consent", headers=auth, timeout=10).status_code == 200
    assert httpx2.get(f"{base}/api/me", headers=auth, timeout=10).status_code == 200
    with connect(base.replace("http://", "ws://") + "/ws", proxy=None) as ws:
        ws.send(json.dumps({"type": "hello", "token": token}))
        state = json.loads(ws.recv(timeout=10))
        for seq, key in enumerate(["up", "right", "rotate"]):
            frame = {"type": "key", "episode": state["episode"], "seq": seq, "key": key}
            ws.send(json.dumps(frame))
            while json.loads(ws.recv(timeout=10)).get("type") != "ack":
                pass
    return [worker, f"ASSIGN-{worker}", f"HIT-{worker}", token]


def _assert_clean(text: str, secrets: list[str]) -> None:
    for secret in secrets:
        assert secret not in text, f"{secret[:12]}... is in the log"
        if "." in secret:
            assert secret.split(".")[0] not in text


def test_serve_logs_paths_without_query_strings_or_tokens(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'serve.db'}"
    upgrade(url)
    (tmp_path / "study.toml").write_text(STUDY)
    admin = _admin_token(url)
    cookie = _console_cookie(url)
    log = tmp_path / "server.log"
    with local_server(tmp_path / "study.toml", url, log, settings=FAST) as base:
        secrets = _play_one(base, "WORKERSECRET1")
        headers = {"Authorization": f"Bearer {admin}"}
        assert httpx2.get(f"{base}/healthz", headers=headers, timeout=10).status_code == 200
        assert httpx2.get(f"{base}/metrics", headers=headers, timeout=10).status_code == 200
        r = httpx2.get(f"{base}/admin/api/participants?limit=5", headers=headers, timeout=10)
        assert r.status_code == 200
        export = httpx2.get(f"{base}/admin/api/export/event.csv", headers=headers, timeout=30)
        assert export.status_code == 200
        jar = {"assistlab_admin": cookie}
        console = httpx2.get(f"{base}/admin/participants?status=started", cookies=jar, timeout=10)
        assert console.status_code == 200
        assert httpx2.get(f"{base}/admin/api/summary", cookies=jar, timeout=10).status_code == 200
    text = log.read_text()
    _assert_clean(text, [*secrets, admin, cookie])
    assert '"GET /admin/participants HTTP/1.1" 200' in text
    assert '"GET / HTTP/1.1" 200' in text  # the page request, without its query string
    assert '"GET /admin/api/participants HTTP/1.1" 200' in text
    assert '"WebSocket /ws" [accepted]' in text
    line = next(li for li in text.splitlines() if '"GET /metrics HTTP/1.1" 200' in li)
    assert line.rstrip().endswith("ms")  # the duration


@pytest.mark.postgres
def test_two_workers_log_json_and_one_scrape_counts_every_key(
    tmp_path: Path, postgres_url: str
) -> None:
    """--workers 2 on PostgreSQL, with a password in the URL (trust auth ignores it):
    the start-up line and every log line hide it; every line but that one is JSON; a
    scrape of /metrics counts the keys of both workers."""
    url = sa.make_url(postgres_url).set(password="pg-s3cret-word")
    full = url.render_as_string(hide_password=False)
    upgrade(full)
    (tmp_path / "study.toml").write_text(STUDY)
    admin = _admin_token(full)
    log = tmp_path / "server.log"
    settings = {**FAST, "ASSISTLAB_WORKERS": "2", "ASSISTLAB_LOG_FORMAT": "json"}
    with local_server(tmp_path / "study.toml", full, log, settings=settings) as base:
        secrets = _play_one(base, "WORKERSECRET2")
        summary = run_bots(base, n=6, population="boltzmann", concurrency=6, timeout_s=90)
        assert summary["errors"] == 0, summary["error_samples"]
        assert summary["completed"] == 6
        headers = {"Authorization": f"Bearer {admin}"}
        scrapes = [
            _samples(httpx2.get(f"{base}/metrics", headers=headers, timeout=10).text)
            for _ in range(6)
        ]
        health = httpx2.get(f"{base}/healthz", headers=headers, timeout=10).json()
    engine = make_engine(full, poolclass=sa.pool.NullPool)
    with engine.connect() as conn:
        stored = conn.execute(sa.select(sa.func.count()).select_from(Step)).scalar_one()
    engine.dispose()
    assert stored > 0
    for samples in scrapes:  # whichever worker answered: the same totals
        assert samples["assistlab_keys_applied_total"] == stored
        assert samples["assistlab_ack_latency_seconds_count"] == stored
        assert samples['assistlab_writer_rows_total{table="step"}'] == stored
        assert samples["assistlab_game_sockets"] == 0
    assert health["database"]["url"] == url.render_as_string(hide_password=True)
    text = log.read_text()
    _assert_clean(text, [*secrets, admin, "pg-s3cret-word"])
    lines = [li for li in text.splitlines() if li.strip()]
    startup = [li for li in lines if li.startswith("assistlab: study")]
    assert len(startup) == 1
    assert "***" in startup[0]
    # serve's own lines before the log starts: the start-up line, and in development the
    # warning that the secret key is the placeholder (this server runs with it)
    plain = [li for li in lines if li.startswith("assistlab: ")]
    assert len(plain) == 2
    assert plain[0].startswith("assistlab: warning: the secret key is the placeholder")
    parsed = [json.loads(li) for li in lines if not li.startswith("assistlab: ")]
    assert all({"time", "level", "logger", "message"} <= set(p) for p in parsed)
    access = [p for p in parsed if p.get("path") is not None]
    page = [p for p in access if p["path"] == "/" and p["method"] == "GET"]
    assert page
    assert page[0]["status"] == 200
    assert isinstance(page[0]["duration_ms"], float)
    assert page[0]["client"].startswith("127.0.0.1:")
    assert {p["logger"] for p in parsed} >= {"uvicorn.access", "uvicorn.error"}


def _samples(text: str) -> dict[str, Any]:
    out: dict[str, float] = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, _, value = line.rpartition(" ")
            out[name] = out.get(name, 0.0) + float(value)  # pid labels (liveall) add up
    return out
