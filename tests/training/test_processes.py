"""The trainer and the hot swap as processes: ``assistlab trainer`` killed mid-fit, and
a new version reaching two ``assistlab serve`` processes that share PostgreSQL."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx2
import numpy as np
import pytest
import sqlalchemy as sa
from websockets.sync.client import connect

from server.bots.local import ROOT, local_server
from server.db import Database, make_engine, session_factory, upgrade
from server.study.config import StudyConfig, Training
from server.study.models.study import Episode
from server.study.models.training import TrainerLease, TrainerRun
from server.study.play import model_version_for
from server.study.repository import Repository
from server.training.synthetic import fill_study
from server.training.trainer import Trainer
from tests.training.conftest import loop_study


def _trainer_cmd(study_file: Path, url: str) -> list[str]:
    return [
        sys.executable, "-m", "server.cli", "trainer", "--once",
        "--study", str(study_file), "--database-url", url,
    ]  # fmt: skip


def _env(**settings: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ASSISTLAB_")}
    env.update(settings)
    return env


@pytest.mark.slow
def test_a_trainer_killed_mid_fit_loses_only_that_fit(tmp_path: Path) -> None:
    # A grid of 40 lambdas over 10 folds makes the fit take seconds: time to kill it.
    study = loop_study(lambdas=[float(x) for x in np.logspace(-6, 1, 40)], folds=10)
    study_file = tmp_path / "study.toml"
    study_file.write_text(study.to_toml())
    url = f"sqlite:///{tmp_path / 'kill.db'}"
    upgrade(url)
    engine = make_engine(url)
    sessions = session_factory(engine)
    fill_study(sessions, study, participants=300, population="stubborn")
    env = _env(ASSISTLAB_TRAINER_LEASE_SECONDS="2")
    proc = subprocess.Popen(_trainer_cmd(study_file, url), cwd=ROOT, env=env)
    try:
        deadline = time.monotonic() + 60
        while True:
            with sessions() as s:
                running = s.scalars(sa.select(TrainerRun).where(TrainerRun.status == "running"))
                run = running.first()
            if run is not None:
                break
            assert proc.poll() is None, "the trainer ended before its fit started"
            assert time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(0.3)  # well inside the fit (it reads, then fits for seconds)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    with sessions() as s:
        dead = s.get(TrainerRun, run.id)
        assert dead is not None
        assert dead.status == "running"  # nobody could say otherwise yet
        lease = s.get(TrainerLease, study.id)
        assert lease is not None
        assert lease.holder is not None  # still held, until it expires
        # the active version keeps serving
        assert model_version_for(Repository(s), study.id, "learned") == 0
    time.sleep(2.2)  # the lease expires unrenewed
    again = subprocess.run(
        _trainer_cmd(study_file, url), cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=120, check=False,
    )  # fmt: skip
    assert again.returncode == 0, again.stderr
    out = json.loads(again.stdout)
    assert out["status"] == "accepted"
    with sessions() as s:
        dead = s.get(TrainerRun, run.id)
        assert dead is not None
        assert dead.status == "failed"
        assert "stopped mid-fit" in (dead.reason or "")
        lease = s.get(TrainerLease, study.id)
        assert lease is not None
        assert lease.holder is None  # freed by the run that finished
        assert model_version_for(Repository(s), study.id, "learned") == out["model_version"]
    engine.dispose()


SWAP_STUDY = """
id = "swap-test"
name = "hot swap"
maps = ["open"]
conditions = ["learned"]
trials_per_participant = 2
practice_trials = 0
max_steps = 12

[training]
every_episodes = 10
min_steps = 50
include_bots = true
"""


def _admin(url: str) -> dict[str, str]:
    """An admin API token's header: /healthz tells the served versions only to admins."""
    from server.admin.tokens import create_token

    engine = make_engine(url)
    try:
        with session_factory(engine).begin() as session:
            _, token = create_token(session, "processes-test", "read")
    finally:
        engine.dispose()
    return {"Authorization": f"Bearer {token}"}


def _served(base: str, admin: dict[str, str]) -> dict[str, Any]:
    r = httpx2.get(f"{base}/healthz", headers=admin, timeout=5)
    models: dict[str, Any] = r.json()["models"]
    return models


def _join(base: str, worker: str) -> str:
    r = httpx2.post(
        f"{base}/api/join",
        json={"platform": "local", "worker_id": worker, "assignment_id": f"{worker}-A"},
        timeout=10,
    )
    assert r.status_code == 201, r.text
    token: str = r.json()["token"]
    r = httpx2.post(f"{base}/api/consent", headers={"Authorization": f"Bearer {token}"})
    assert r.status_code == 200, r.text
    return token


def _frames_until(ws: Any, kind: str) -> dict[str, Any]:
    while True:
        frame: dict[str, Any] = json.loads(ws.recv(timeout=10))
        if frame["type"] == kind:
            return frame
        assert frame["type"] != "error", frame


@pytest.mark.postgres
@pytest.mark.slow
def test_a_new_version_reaches_two_app_processes_within_5_s(
    tmp_path: Path, postgres_url: str
) -> None:
    study_file = tmp_path / "study.toml"
    study_file.write_text(SWAP_STUDY)
    from server.study.config import load_study

    study: StudyConfig = load_study(study_file)
    assert study.training == Training(every_episodes=10, min_steps=50, include_bots=True)
    # Polling every 30 s: only PostgreSQL's notification can bring the swap under 5 s.
    settings = {
        "ASSISTLAB_TRAINER": "off",
        "ASSISTLAB_MIN_KEY_INTERVAL_MS": "0",
        "ASSISTLAB_MAX_FRAMES_PER_SECOND": "1000",
        "ASSISTLAB_MODEL_POLL_SECONDS": "30",
    }
    with (
        local_server(study_file, postgres_url, tmp_path / "a.log", settings=settings) as a,
        local_server(study_file, postgres_url, tmp_path / "b.log", settings=settings) as b,
    ):
        admin = _admin(postgres_url)
        assert _served(a, admin)["learned"] is None
        assert _served(b, admin)["learned"] is None
        # A participant starts a trial on process A: it runs on version 0.
        token = _join(a, "swap-worker")
        ws_url = a.replace("http://", "ws://") + "/ws"
        with connect(ws_url, proxy=None) as ws:
            ws.send(json.dumps({"type": "hello", "token": token, "last_ack": -1}))
            first = _frames_until(ws, "state")
            for seq, key in enumerate(["left", "right", "left"]):
                frame = {"type": "key", "episode": first["episode"], "seq": seq, "key": key}
                ws.send(json.dumps(frame))
                _frames_until(ws, "ack")
            # Data to learn from, then a fit (in this process) that both servers pick up.
            engine = make_engine(postgres_url)
            try:
                fill_study(session_factory(engine), study, participants=10, population="stubborn")
                db = Database(postgres_url)
                try:
                    run = Trainer(db, study).run_now()
                finally:
                    db.dispose()
                assert run is not None
                assert run.status == "accepted"
                assert run.ended_at is not None
                new = run.model_version
                committed = time.monotonic()
                seen: dict[str, float] = {}
                while len(seen) < 2 and time.monotonic() - committed < 10:
                    for name, base in (("a", a), ("b", b)):
                        if name not in seen and _served(base, admin)["learned"] == new:
                            seen[name] = time.monotonic() - committed
                    time.sleep(0.05)
                assert set(seen) == {"a", "b"}, seen
                assert max(seen.values()) < 5.0, seen
                # The running episode keeps version 0 through the swap and plays on.
                seq = 3
                state = None
                while state is None:
                    frame = {"type": "key", "episode": first["episode"], "seq": seq, "key": "left"}
                    ws.send(json.dumps(frame))
                    step = _frames_until(ws, "step")
                    seq += 1
                    if step["done"]:
                        state = _frames_until(ws, "state")  # the next trial
                with session_factory(engine)() as s:
                    old = s.get(Episode, first["episode"])
                    nxt = s.get(Episode, state["episode"])
                    assert old is not None
                    assert nxt is not None
                    assert (old.model_version, old.outcome, old.n_steps) == (0, "step_limit", 12)
                    assert nxt.model_version == new  # the next trial: the new version
            finally:
                engine.dispose()
    log = (tmp_path / "a.log").read_text()
    assert "Traceback" not in log, log[-3000:]
