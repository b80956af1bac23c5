"""The hot-swap watcher of one process (server/training/hotswap.py), on both backends."""

from __future__ import annotations

import time

import sqlalchemy as sa

from server.db import Database, session_factory
from server.study.models.study import Participant
from server.study.models.training import ModelVersion
from server.study.play import EngineCache, next_episode
from server.study.service import ensure_study
from server.training.hotswap import ActiveModels
from server.training.synthetic import fill_study
from server.training.trainer import Trainer
from tests.training.conftest import loop_study


def _participant(session: sa.orm.Session, study_id: str, n: int) -> Participant:
    p = Participant(
        study_id=study_id,
        platform="local",
        worker_id=f"w{n}",
        assignment_id=f"a{n}",
        condition="learned",
        status="started",
    )
    session.add(p)
    session.flush()
    return p


def test_a_new_accepted_version_is_warmed_then_served(db_url: str, engine: sa.Engine) -> None:
    study = loop_study().model_copy(update={"practice_trials": 0})  # every trial learned
    sessions = session_factory(engine)
    with sessions.begin() as s:
        ensure_study(s, study)
    cache = EngineCache(study)
    models = ActiveModels(sessions, study, cache, poll_seconds=0.1)
    assert models.versions() is None  # before the first look
    assert models.refresh() == {"prior": 0, "learned": None}
    assert cache.served() == {"prior": 0, "learned": None}
    with sessions.begin() as s:
        running = next_episode(s, study, _participant(s, study.id, 1), cache)
        assert running is not None
        assert running.model_version == 0
    fill_study(sessions, study, participants=4, population="stubborn")
    db = Database(db_url)
    try:
        run = Trainer(db, study).run_now()
    finally:
        db.dispose()
    assert run is not None
    assert run.status == "accepted"
    # not served until this process looked (and warmed it)
    assert cache.served() == {"prior": 0, "learned": None}
    models.start()
    try:
        deadline = time.monotonic() + 5
        while (models.versions() or {}).get("learned") != run.model_version:
            assert time.monotonic() < deadline, models.versions()
            time.sleep(0.02)
    finally:
        models.stop()
    kinds = [kind for kind, _version, _seconds in models.swaps]
    assert kinds == ["prior", "learned"]  # version 0 at the start, then the fit
    # warmed: the model's tables and the assistant exist before any episode asked
    with sessions() as s:
        mv = s.get(ModelVersion, (study.id, run.model_version))
        assert mv is not None
        assert ("open", mv.version) in cache._models
        assert ("open", "learned", mv.version) in cache._assistants
    with sessions.begin() as s:
        new = next_episode(s, study, _participant(s, study.id, 2), cache)
        assert new is not None
        assert new.model_version == run.model_version
        # the episode that was running keeps its version
        still = next_episode(s, study, s.get(Participant, running.participant_id), cache)  # type: ignore[arg-type]
        assert still is not None
        assert (still.id, still.model_version) == (running.id, 0)


def test_a_rejected_version_is_never_served(db_url: str, engine: sa.Engine) -> None:
    study = loop_study()
    sessions = session_factory(engine)
    with sessions.begin() as s:
        ensure_study(s, study)
        s.add(
            ModelVersion(
                study_id=study.id,
                version=1,
                kind="learned",
                status="rejected",
                features=["rotate"],
                memory=2,
                theta=[0.5],
                lambda_=0.1,
                prior={"beta": 1.0, "w_time": 1.0, "w_input": 1.0},
                n_steps=10,
            )
        )
    models = ActiveModels(sessions, study, EngineCache(study))
    assert models.refresh() == {"prior": 0, "learned": None}


def test_old_versions_are_dropped_from_the_process(db_url: str, engine: sa.Engine) -> None:
    study = loop_study().model_copy(update={"practice_trials": 0})
    sessions = session_factory(engine)
    with sessions.begin() as s:
        ensure_study(s, study)
    cache = EngineCache(study)
    models = ActiveModels(sessions, study, cache)
    models.refresh()
    db = Database(db_url)
    trainer = Trainer(db, study)
    made = []
    try:
        for seed in range(3):
            fill_study(sessions, study, participants=4, population="stubborn", seed=seed)
            run = trainer.run_now()
            assert run is not None
            assert run.status == "accepted"
            made.append(run.model_version)
            models.refresh()
    finally:
        db.dispose()
    # served: the newest; kept: the one before it (its episodes may still run)
    assert models.versions() == {"prior": 0, "learned": made[-1]}
    assert cache.versions() == {0, made[-2], made[-1]}
    # a straggler on a dropped version gets it rebuilt on demand
    with sessions() as s:
        old = s.get(ModelVersion, (study.id, made[0]))
        assert old is not None
        assert cache.model("open", old).version == made[0]
