"""What the fault tests share (docs/faults.md): a study long enough to be hit mid-play,
servers started as real ``assistlab serve`` processes, bots played in a thread while the
test breaks something, a PostgreSQL role of the test's own, and the check, key by key,
of the bots' summary against the ``step`` rows."""

from __future__ import annotations

import os
import secrets
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa

from server.bots import run_bots
from server.db import make_engine, normalize_url, readonly_session
from server.study.models.study import Episode, Step

# Two maps with long paths and four scored trials: at THINK_MS a bot plays 7 to 11 s,
# so a fault that starts after the first few hundred keys and lasts a few seconds hits
# bots in every phase (playing, and some joining or submitting).
STUDY = """
id = "faults-test"
name = "faults test"
maps = ["maze", "corridors"]
conditions = ["timeopt", "prior"]
trials_per_participant = 4
practice_trials = 1
"""
N_BOTS = 6
THINK_MS = 50.0
EPISODES = N_BOTS * 5  # 1 practice + 4 trials each
OUTAGE_S = 30.0  # the bots' patience; every fault here lasts far less
BACKOFF_MAX_S = 1.0  # retry at least every second once the fault is over
SETTINGS = {
    "ASSISTLAB_TRAINER": "off",  # no fit's child process to outlive a killed server
    "ASSISTLAB_MIN_KEY_INTERVAL_MS": "0",
    "ASSISTLAB_MAX_FRAMES_PER_SECOND": "100000",
    "ASSISTLAB_JOIN_RATE_LIMIT": "off",  # all bots join from 127.0.0.1 (also in local.py)
}
POSTGRES_ENV = "ASSISTLAB_TEST_POSTGRES_URL"


@pytest.fixture
def study_file(tmp_path: Path) -> Path:
    path = tmp_path / "study.toml"
    path.write_text(STUDY)
    return path


@dataclass
class BotsThread:
    """``run_bots`` in a thread of its own (its own event loop), so that the test can
    break the server meanwhile. :meth:`result` joins it and returns the summary."""

    url: str
    options: dict[str, Any] = field(default_factory=dict)
    summary: dict[str, Any] | None = None
    error: BaseException | None = None

    def __post_init__(self) -> None:
        self.thread = threading.Thread(target=self._run, name="bots", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self.summary = run_bots(
                self.url,
                n=N_BOTS,
                population="boltzmann",
                concurrency=N_BOTS,
                think_ms=THINK_MS,
                timeout_s=90.0,
                outage_s=OUTAGE_S,
                backoff_max_s=BACKOFF_MAX_S,
                **self.options,
            )
        except BaseException as exc:  # re-raised in the test's thread by result()
            self.error = exc

    def running(self) -> bool:
        return self.thread.is_alive()

    def result(self, timeout_s: float = 120.0) -> dict[str, Any]:
        self.thread.join(timeout_s)
        assert not self.thread.is_alive(), f"the bots did not stop within {timeout_s} s"
        if self.error is not None:
            raise self.error
        assert self.summary is not None
        return self.summary


def step_count(database_url: str) -> int:
    with readonly_session(database_url) as session:
        return int(session.execute(sa.select(sa.func.count()).select_from(Step)).scalar_one())


def wait_until(what: str, predicate: Callable[[], bool], timeout_s: float = 30.0) -> float:
    """Poll ``predicate`` every 50 ms until it holds; the seconds it took."""
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"{what}: not within {timeout_s} s")
        time.sleep(0.05)
    return time.monotonic() - t0


def wait_for_steps(database_url: str, bots: BotsThread, n: int = 150) -> None:
    """Until the bots have stored ``n`` steps: the fault then hits them mid-play."""
    wait_until(f"{n} steps stored", lambda: not bots.running() or step_count(database_url) >= n, 30)
    assert bots.running(), "the bots finished before the fault"


def check_summary(s: dict[str, Any], episodes: int = EPISODES) -> None:
    """Every bot rode the fault out and finished; nothing lost, nothing unexplained."""
    assert s["errors"] == 0, s["error_samples"]
    assert (s["participants"], s["completed"]) == (N_BOTS, N_BOTS), s["error_samples"]
    assert s["episodes"] == episodes
    assert (s["lost_steps"], s["acked_mismatch"]) == (0, 0)
    # every key sent (once as a first send) was in the end acknowledged
    assert s["steps"] == s["acked_keys"] == s["keys_sent"] > 0
    # every key went out at least once (a first send on a socket already dead is re-sent)
    assert s["key_frames"] >= s["keys_sent"]
    print(observed(s))


def observed(s: dict[str, Any]) -> str:
    """What the bots saw of the fault (printed; ``pytest -s`` shows it)."""
    keep = (
        "seconds", "keys_sent", "resent", "key_frames", "acked_keys", "reconnects",
        "http_retries", "write_failed", "close_codes", "longest_outage_s", "incident_samples",
    )  # fmt: skip
    return "\n".join(f"{k}: {s[k]}" for k in keep)


def check_database(s: dict[str, Any], database_url: str) -> dict[str, int]:
    """Key by key: the ``step`` rows of the bots' participants (by the participant id
    each join answered, not the worker id) against what each bot sent and what was
    acknowledged to it. Every acknowledged key is stored exactly once, nothing stored was
    never sent, and (the bots finished) every stored key was acknowledged. Returns counts."""
    ids = [b["participant"] for b in s["per_bot"]]
    assert all(ids), ids
    query = (
        sa.select(Step.episode_id, Step.seq)
        .join(Episode, Episode.id == Step.episode_id)
        .where(Episode.participant_id.in_(ids))
    )
    with readonly_session(database_url) as session:
        rows = [(e, q) for e, q in session.execute(query).all()]
    assert len(rows) == len(set(rows)), "a key stored twice"
    stored: dict[str, set[int]] = {}
    for episode, seq in rows:
        stored.setdefault(episode, set()).add(seq)
    seen: set[str] = set()
    for bot in s["per_bot"]:
        for episode, seqs in bot["episodes"].items():
            seen.add(episode)
            sent, acked = set(seqs["sent"]), set(seqs["acked"])
            got = stored.get(episode, set())
            assert acked <= got, (bot["worker_id"], episode, sorted(acked - got))
            assert got <= sent, (bot["worker_id"], episode, sorted(got - sent))
            assert got == acked, (bot["worker_id"], episode, sorted(got - acked))
    assert set(stored) <= seen, "steps of an episode no bot played"
    assert len(rows) == s["acked_keys"]
    return {"rows": len(rows), "episodes": len(stored)}


# -- PostgreSQL: a database and a login role of the test's own ---------------------------
@dataclass
class PostgresRole:
    """A fresh database owned by a fresh login role ``role``; the app connects as the
    role (``url``), the test acts on it as the superuser (``admin``)."""

    role: str
    database: str
    url: str  # the app's: as the role
    admin_url: str  # the test's: as the server URL's superuser, on the same database
    admin: sa.Engine  # autocommit, on the server URL's database

    def sql(self, statement: str) -> None:
        """``statement`` as the superuser, in the test's database (autocommit)."""
        engine = make_engine(
            self.admin_url, isolation_level="AUTOCOMMIT", poolclass=sa.pool.NullPool
        )
        try:
            with engine.connect() as conn:
                conn.exec_driver_sql(statement)
        finally:
            engine.dispose()

    def app_backends(self) -> int:
        with self.admin.connect() as conn:
            return int(
                conn.exec_driver_sql(
                    f"SELECT count(*) FROM pg_stat_activity WHERE usename = '{self.role}'"
                ).scalar_one()
            )


@pytest.fixture
def postgres_role() -> Iterator[PostgresRole]:
    server_url = os.environ.get(POSTGRES_ENV)
    if not server_url:
        pytest.skip(f"{POSTGRES_ENV} is not set (e.g. postgresql://postgres@127.0.0.1:5432/test)")
    suffix = secrets.token_hex(5)
    role, database = f"assistlab_fault_{suffix}", f"assistlab_fault_{suffix}"
    admin = make_engine(server_url, isolation_level="AUTOCOMMIT", poolclass=sa.pool.NullPool)
    base = normalize_url(server_url)
    with admin.connect() as conn:
        conn.exec_driver_sql(f'CREATE ROLE "{role}" LOGIN')
        conn.exec_driver_sql(f'CREATE DATABASE "{database}" OWNER "{role}"')
    try:
        yield PostgresRole(
            role=role,
            database=database,
            url=base.set(database=database, username=role, password=None).render_as_string(
                hide_password=False
            ),
            admin_url=base.set(database=database).render_as_string(hide_password=False),
            admin=admin,
        )
    finally:
        with admin.connect() as conn:
            conn.exec_driver_sql(f'ALTER ROLE "{role}" LOGIN')
            conn.exec_driver_sql(f'DROP DATABASE IF EXISTS "{database}" WITH (FORCE)')
            conn.exec_driver_sql(f'DROP ROLE IF EXISTS "{role}"')
        admin.dispose()
