"""The paper's loop, live, over the network (issue "the paper's loop, live").

``assistlab serve`` on a fresh SQLite file, with the embedded trainer fitting every 10
learned episodes and counting bots; ``assistlab bots`` in its own process plays 60
participants of the ``learned`` condition through the real protocol, in three waves that
each wait for the trainer to fit on the one before. The trainer must
make at least 3 versions, later episodes must record them, and with stubborn users the
fights must fall below half and the cost fall, as in ``simulate``. With Boltzmann users
(the prior is right) the learned model must change nothing that matters: its cost,
measured with common random numbers against version 0, within 3%.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa

from server.bots.local import ROOT, local_server
from server.db import make_engine, session_factory
from server.engine import Assistant, FeatureSet, UserModel, World, soft_values
from server.engine.episode import run_episode
from server.engine.maps import load_map
from server.engine.users import resolve_population
from server.requester.rehearse import _wait_for_trainer
from server.study.config import load_study
from server.study.models.base import utcnow
from server.study.models.study import Episode
from server.study.models.training import ModelVersion, TrainerRun

pytestmark = pytest.mark.slow

STUDY = """
id = "live-loop"
name = "The live loop"
maps = ["open"]
conditions = ["learned"]
trials_per_participant = 3
practice_trials = 1
horizon = 2
feature_memory = 2

[training]
every_episodes = 10
min_steps = 100
include_bots = true
"""


def _play(tmp: Path, population: str) -> dict[str, Any]:
    """60 participants in 3 waves of 20; after each wave, wait until the trainer has
    fitted on it (as ``assistlab rehearse`` does). Without the waits the number of
    versions made would depend on how fast the bots play against how fast the trainer
    fits on this machine."""
    study_file = tmp / "study.toml"
    study_file.write_text(STUDY)
    study = load_study(study_file)
    url = f"sqlite:///{tmp / 'loop.db'}"
    settings = {
        "ASSISTLAB_MIN_KEY_INTERVAL_MS": "0",
        "ASSISTLAB_MAX_FRAMES_PER_SECOND": "1000",
        "ASSISTLAB_TRAINER_POLL_SECONDS": "0.5",
        "ASSISTLAB_MODEL_POLL_SECONDS": "0.5",
    }
    summaries = []
    with local_server(study_file, url, tmp / "server.log", settings=settings) as base:
        for wave in range(3):
            bots = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "server.cli",
                    "bots",
                    "--url",
                    base,
                    "--n",
                    "20",
                    "--population",
                    population,
                    "--platform",
                    "bot",
                    "--concurrency",
                    "6",
                    "--seed",
                    str(7 + wave),
                ],
                cwd=ROOT,
                capture_output=True,
                text=True,
                timeout=600,
                check=False,
            )
            assert bots.returncode == 0, bots.stdout + bots.stderr
            summaries.append(json.loads(bots.stdout))
            _wait_for_trainer(url, study, utcnow(), time.monotonic() + 120, 0.2)
    assert sum(s["completed"] for s in summaries) == 60
    assert sum(s["lost_steps"] for s in summaries) == 0
    return {"url": url, "summaries": summaries}


def _per_version(
    url: str,
) -> tuple[dict[int, dict[str, float]], list[ModelVersion], list[TrainerRun]]:
    engine = make_engine(url)
    try:
        with session_factory(engine)() as s:
            rows = s.execute(
                sa.select(
                    Episode.model_version,
                    sa.func.count(),
                    sa.func.avg(Episode.n_fights),
                    sa.func.avg(Episode.user_cost),
                )
                .where(Episode.condition == "learned", Episode.outcome == "reached")
                .group_by(Episode.model_version)
            ).all()
            versions = list(s.scalars(sa.select(ModelVersion).order_by(ModelVersion.version)))
            runs = list(s.scalars(sa.select(TrainerRun).order_by(TrainerRun.id)))
            for obj in (*versions, *runs):
                s.expunge(obj)
    finally:
        engine.dispose()
    stats = {int(v): {"n": n, "fights": float(f), "cost": float(c)} for v, n, f, c in rows}
    return stats, versions, runs


def test_stubborn_users_teach_the_live_assistant_to_stop_fighting(tmp_path: Path) -> None:
    played = _play(tmp_path, "stubborn")
    stats, versions, runs = _per_version(played["url"])
    made = [r for r in runs if r.model_version is not None]
    assert len(made) >= 3, [(r.status, r.reason) for r in runs]  # the trainer made 3+ versions
    kind = {mv.version: mv.kind for mv in versions}
    accepted = {mv.version for mv in versions if mv.status == "accepted"}
    served = sorted(v for v in stats if v != 0)
    assert set(served) <= accepted  # only accepted versions ever served
    # Until the first learned version exists, learned episodes use the newest prior (a
    # refit of p_me, e.g. version 1); once one does, no prior serves the learned condition.
    learned_used = [v for v in served if kind[v] == "learned"]
    assert len(learned_used) >= 2, stats  # later episodes record the new versions
    assert all(v < min(learned_used) for v in served if kind[v] == "prior"), (served, kind)
    # "The last version": the newest that played enough episodes to be measured (the
    # very newest may have been activated as the last bots finished: 2 episodes once).
    last = max(v for v in learned_used if stats[v]["n"] >= 5)
    assert stats[0]["n"] >= 10
    assert stats[0]["fights"] > 1.0  # p_me's assistant switches and these users undo it
    assert stats[last]["fights"] < 0.5 * stats[0]["fights"], stats
    assert stats[last]["cost"] < stats[0]["cost"], stats


def _crn_cost(world: World, mv: ModelVersion, study_horizon: int, n: int) -> np.ndarray:
    """Mean user cost of ``n`` simulated Boltzmann participants under ``mv``'s assistant,
    the same participants and dice for every version (common random numbers)."""
    sv = soft_values(world, **{k: float(v) for k, v in mv.prior.items()})
    model = UserModel(
        world,
        sv,
        features=FeatureSet(names=tuple(mv.features), memory=mv.memory),
        theta=np.asarray(mv.theta),
        version=mv.version,
    )
    assistant = Assistant(world, "learned", model=model, horizon=study_horizon)
    user_cls = resolve_population("boltzmann")
    costs = []
    for p in range(n):
        rng = np.random.default_rng([11, p])
        goal = int(rng.integers(world.n_goals))
        log = run_episode(world, user_cls(), goal, assistant, model, rng)
        costs.append(float(log.cost.sum()))
    return np.asarray(costs)


def test_boltzmann_users_change_nothing_that_matters(tmp_path: Path) -> None:
    played = _play(tmp_path, "boltzmann")
    stats, versions, runs = _per_version(played["url"])
    assert any(r.model_version is not None for r in runs)
    served = [mv for mv in versions if mv.kind == "learned" and mv.status == "accepted"]
    assert served, [(r.status, r.reason) for r in runs]
    assert all(s["fights"] == 0.0 for s in stats.values())  # these users never fight
    world = World(load_map("open"))
    # the prior: p_me as refit on the study's direct steps, as simulate's prior condition
    prior = [mv for mv in versions if mv.kind == "prior" and mv.status == "accepted"][-1]
    base = _crn_cost(world, prior, 2, 300)
    last = _crn_cost(world, served[-1], 2, 300)
    change = (last.mean() - base.mean()) / base.mean()
    print(
        f"boltzmann: prior v{prior.version} {base.mean():.2f}, learned v{served[-1].version} "
        f"{last.mean():.2f} ({change:+.2%})"
    )
    assert abs(change) < 0.03, (change, base.mean(), last.mean())
