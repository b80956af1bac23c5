"""The trainer's schedule, lease, fencing and records (server/training/trainer.py), on
SQLite and PostgreSQL."""

from __future__ import annotations

import time
from collections.abc import Iterator
from datetime import timedelta

import pytest
import sqlalchemy as sa

from server.db import Database, session_factory
from server.study.models.base import utcnow
from server.study.models.study import Episode
from server.study.models.training import ModelVersion, TrainerLease, TrainerRun
from server.study.play import model_version_for
from server.study.repository import Repository
from server.study.service import ensure_study
from server.training import trainer as trainer_module
from server.training.runs import active_versions, request_fit
from server.training.synthetic import fill_study
from server.training.trainer import Trainer
from tests.training.conftest import loop_study

_opened: list[Database] = []


@pytest.fixture(autouse=True)
def _close_databases() -> Iterator[None]:
    """Dispose of every Database a test's trainers wrote through (server/db.py)."""
    yield
    while _opened:
        _opened.pop().dispose()


def _trainer(db_url: str, engine: sa.Engine, study: object, **kw: object) -> Trainer:
    """A trainer on the app's Database for ``db_url`` (``engine`` migrated it)."""
    db = Database(db_url)
    _opened.append(db)
    return Trainer(db, study, **kw)  # type: ignore[arg-type]


def _ready(engine: sa.Engine, study: object) -> None:
    with session_factory(engine).begin() as s:
        ensure_study(s, study)  # type: ignore[arg-type]


def test_nothing_is_due_without_new_learned_episodes(db_url: str, engine: sa.Engine) -> None:
    study = loop_study()
    _ready(engine, study)
    trainer = _trainer(db_url, engine, study)
    assert trainer.tick() is None
    with session_factory(engine)() as s:
        assert s.scalar(sa.select(sa.func.count()).select_from(TrainerRun)) == 0


def test_every_episodes_starts_a_fit_that_stores_an_audited_version(
    db_url: str, engine: sa.Engine
) -> None:
    study = loop_study(every_episodes=10)
    sessions = session_factory(engine)
    fill_study(sessions, study, participants=3, population="stubborn")  # 9 learned episodes
    trainer = _trainer(db_url, engine, study)
    assert trainer.tick() is None  # 9 < 10
    fill_study(sessions, study, participants=1, population="stubborn", seed=1)
    run = trainer.tick()
    assert run is not None
    assert (run.trigger, run.status, run.n_episodes) == ("episodes", "accepted", 12)
    assert run.prior_version == 1
    assert run.model_version == 2
    assert run.holder == trainer.holder
    assert run.fit_seconds is not None
    assert run.fit_seconds > 0
    assert "tilt fit on" in (run.log or "")
    with sessions() as s:
        mv = s.get(ModelVersion, ("loop-test", 2))
        assert mv is not None
        assert (mv.kind, mv.status, mv.dagger_round, mv.parent_version) == (
            "learned",
            "accepted",
            1,
            0,  # version 0 served the learned condition when the fit started
        )
        assert mv.n_episodes == 12
        assert mv.n_steps == run.n_steps
        assert mv.heldout_nll is not None
        assert mv.heldout_nll_active is not None
        assert mv.heldout_nll < mv.heldout_nll_active
        assert mv.heldout_steps == mv.n_steps
        assert (mv.code_version or "").startswith("assistlab ")
        assert mv.activated_at is not None
        assert mv.metrics is not None
        assert set(mv.metrics) >= {"cv_nll", "rows", "steps_per_map", "prior_refit"}
        assert mv.prior["beta"] == s.get(ModelVersion, ("loop-test", 1)).prior["beta"]  # type: ignore[union-attr]
        assert active_versions(s, "loop-test") == {"prior": 1, "learned": 2}
        assert model_version_for(Repository(s), "loop-test", "learned") == 2
        lease = s.get(TrainerLease, "loop-test")
        assert lease is not None
        assert lease.holder is None  # freed
    assert trainer.tick() is None  # nothing new since


def test_too_few_steps_wait_but_a_manual_request_fits(db_url: str, engine: sa.Engine) -> None:
    study = loop_study(every_episodes=1, min_steps=10_000, refit_prior=False)
    sessions = session_factory(engine)
    fill_study(sessions, study, participants=2, population="stubborn")
    trainer = _trainer(db_url, engine, study)
    assert trainer.tick() is None  # due by count, but below min_steps
    with sessions.begin() as s:
        request_fit(s, study.id, requested_by="token:test")
    # a researcher asked: the fit runs (min_steps guards the schedule, not a request)
    run = trainer.tick()
    assert run is not None
    assert (run.trigger, run.status, run.requested_by) == ("manual", "accepted", "token:test")


def test_a_manual_request_runs_even_when_training_is_disabled(
    db_url: str, engine: sa.Engine
) -> None:
    study = loop_study(enabled=False)
    sessions = session_factory(engine)
    fill_study(sessions, study, participants=4, population="stubborn")
    trainer = _trainer(db_url, engine, study)
    assert trainer.tick() is None
    run = trainer.run_now(requested_by="user:alice")
    assert run is not None
    assert run.status == "accepted"
    with sessions.begin() as s:
        second = request_fit(s, study.id, requested_by="user:bob")
        assert request_fit(s, study.id, requested_by="user:carol").id == second.id  # one waits


def test_every_minutes_fits_when_the_clock_says_so(db_url: str, engine: sa.Engine) -> None:
    study = loop_study(every_episodes=None, every_minutes=5)
    sessions = session_factory(engine)
    fill_study(sessions, study, participants=4, population="stubborn")
    trainer = _trainer(db_url, engine, study)
    first = trainer.tick()  # no fit yet: the clock has nothing to wait for
    assert first is not None
    assert first.trigger == "minutes"
    fill_study(sessions, study, participants=1, population="stubborn", seed=2)
    assert trainer.tick() is None  # 5 minutes have not passed
    with sessions.begin() as s:
        s.execute(sa.update(TrainerRun).values(ended_at=utcnow() - timedelta(minutes=6)))
    second = trainer.tick()
    assert second is not None
    assert second.trigger == "minutes"


def test_one_fit_at_a_time_and_a_dead_trainers_run_is_failed(
    db_url: str, engine: sa.Engine
) -> None:
    study = loop_study()
    sessions = session_factory(engine)
    fill_study(sessions, study, participants=4, population="stubborn")
    dead = _trainer(db_url, engine, study, holder="host:1", lease_seconds=0.5)
    run_id = dead._begin()  # it took the lease and opened its run, then "died"
    assert run_id is not None
    other = _trainer(db_url, engine, study, holder="host:2", lease_seconds=30)
    assert other.tick() is None  # the lease is held
    time.sleep(0.7)  # ... and expires unrenewed
    run = other.tick()
    assert run is not None
    assert run.status == "accepted"
    with sessions() as s:
        old = s.get(TrainerRun, run_id)
        assert old is not None
        assert old.status == "failed"
        assert "host:1 stopped mid-fit" in (old.reason or "")
    # the dead trainer wakes up and tries to store: the fencing check refuses
    late = dead._finish(run_id, None, None)
    assert late.status == "failed"
    assert "lease expired" in (late.reason or "")
    with sessions() as s:
        learned = s.scalar(sa.select(sa.func.count()).where(ModelVersion.kind == "learned"))
        assert learned == 1  # only the live trainer's


def test_a_failed_fit_is_recorded_and_the_active_version_keeps_serving(
    db_url: str, engine: sa.Engine, monkeypatch: pytest.MonkeyPatch
) -> None:
    study = loop_study()
    sessions = session_factory(engine)
    fill_study(sessions, study, participants=4, population="stubborn")

    def broken(*args: object) -> object:
        raise FloatingPointError("the fit diverged")

    monkeypatch.setattr(trainer_module, "fit_iteration", broken)
    run = _trainer(db_url, engine, study).tick()
    assert run is not None
    assert run.status == "failed"
    assert run.reason == "FloatingPointError: the fit diverged"
    assert "Traceback" in (run.log or "")
    with sessions() as s:
        assert active_versions(s, study.id) == {"prior": 0, "learned": None}
        lease = s.get(TrainerLease, study.id)
        assert lease is not None
        assert lease.holder is None


def test_a_stopped_trainer_starts_no_fit(
    db_url: str, engine: sa.Engine, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The app stops between a tick's lease and its fit: a fit started then ran on after
    # stop() had looked for the pool (its child process and the trainer thread outliving
    # the app, the thread using the app's engine after the app disposed of it).
    study = loop_study()
    sessions = session_factory(engine)
    fill_study(sessions, study, participants=4, population="stubborn")
    fits: list[object] = []

    def fit_job(*args: object) -> object:
        fits.append(args)
        raise AssertionError("a fit started after the trainer was stopped")

    monkeypatch.setattr(trainer_module, "fit_job", fit_job)
    trainer = _trainer(db_url, engine, study)
    trainer.stop()
    run = trainer.tick()  # the tick the trainer thread was in as the app stopped
    assert run is not None
    assert run.status == "failed"
    assert run.reason == (
        "RuntimeError: the trainer was stopped before the fit began (the process shut down)"
    )
    assert fits == []
    assert trainer._pool is None  # nothing left running for stop() to end
    with sessions() as s:
        lease = s.get(TrainerLease, study.id)
        assert lease is not None
        assert lease.holder is None


def test_a_rejected_version_is_kept_but_never_served(db_url: str, engine: sa.Engine) -> None:
    # The prior stays version 0 (beta = 1), so a tilt is what makes a model good here.
    study = loop_study(refit_prior=False)
    sessions = session_factory(engine)
    fill_study(sessions, study, participants=4, population="stubborn")
    first = _trainer(db_url, engine, study).tick()
    assert first is not None
    assert (first.status, first.model_version) == ("accepted", 1)
    fill_study(sessions, study, participants=4, population="stubborn", seed=5)  # under v1
    # A fit that can barely move from p_me (lambda huge) predicts the newest round far
    # worse than version 1, which learned these users: the rule must refuse it.
    crippled = loop_study(refit_prior=False, lambdas=[1e6], every_episodes=1, max_nll_increase=0)
    run = _trainer(db_url, engine, crippled).tick()
    assert run is not None
    assert run.status == "rejected"
    assert "the active version 1 never saw" in (run.reason or "")
    assert (run.reason or "").startswith("rejected: held-out NLL on the newest round")
    with sessions() as s:
        mv = s.get(ModelVersion, (study.id, run.model_version))
        assert mv is not None
        assert (mv.status, mv.dagger_round, mv.activated_at) == ("rejected", None, None)
        assert mv.heldout_nll is not None
        assert mv.heldout_nll_active is not None
        assert mv.heldout_nll > mv.heldout_nll_active
        assert model_version_for(Repository(s), study.id, "learned") == 1
        assert active_versions(s, study.id)["learned"] == 1


def test_nothing_new_since_the_active_version_stores_no_learned_version(
    db_url: str, engine: sa.Engine
) -> None:
    study = loop_study()
    sessions = session_factory(engine)
    fill_study(sessions, study, participants=4, population="stubborn")
    trainer = _trainer(db_url, engine, study)
    first = trainer.tick()
    assert first is not None
    assert first.status == "accepted"
    again = trainer.run_now(requested_by="user:alice")  # the same data once more
    assert again is not None
    assert again.status == "skipped"
    assert again.model_version is None
    assert "no learned episode ended since version 2 was stored" in (again.reason or "")
    # episodes that end afterwards are the newest round, whatever version played them
    fill_study(sessions, study, participants=4, population="stubborn", seed=9)
    third = trainer.run_now(requested_by="user:alice")
    assert third is not None
    assert third.model_version is not None
    with sessions() as s:
        mv = s.get(ModelVersion, (study.id, third.model_version))
        assert mv is not None
        assert mv.heldout_steps is not None
        assert 0 < mv.heldout_steps < mv.n_steps


def test_the_count_of_new_episodes_survives_a_change_of_include_bots(
    db_url: str, engine: sa.Engine
) -> None:
    # A rehearsal with bots, then the real study on the same database without them: the
    # humans' first 12 learned episodes are new, whatever the bots' fit counted.
    sessions = session_factory(engine)
    rehearsal = loop_study(include_bots=True)
    fill_study(sessions, rehearsal, participants=4, population="stubborn")
    first = _trainer(db_url, engine, rehearsal).tick()
    assert first is not None
    assert first.n_episodes == 12
    assert first.data_read_at is not None
    real = loop_study(include_bots=False, every_episodes=10, min_steps=50)
    fill_study(sessions, real, participants=4, population="stubborn", seed=3, platform="mturk")
    run = _trainer(db_url, engine, real).tick()
    assert run is not None
    assert run.trigger == "episodes"
    assert run.n_episodes == 12  # the humans' only


def test_the_newest_round_starts_where_the_active_versions_fit_read(
    db_url: str, engine: sa.Engine
) -> None:
    study = loop_study()
    sessions = session_factory(engine)
    fill_study(sessions, study, participants=4, population="stubborn")
    first = _trainer(db_url, engine, study).tick()
    assert first is not None
    assert first.model_version == 2
    with sessions.begin() as s:
        # version 0 and 2 start a round each, at their activation
        v0 = s.get(ModelVersion, (study.id, 0))
        assert v0 is not None
        assert (v0.dagger_round, v0.activated_at) == (0, v0.created_at)
        v2 = s.get(ModelVersion, (study.id, 2))
        assert v2 is not None
        assert v2.activated_at == v2.created_at
        # As if the last 4 episodes had ended after that fit began to read (between its
        # read and its store): the next fit must score them as the newest round.
        last = s.scalars(
            sa.select(Episode).where(Episode.condition == "learned").order_by(Episode.ended_at)
        ).all()[-4:]
        s.execute(
            sa.update(TrainerRun)
            .where(TrainerRun.id == first.id)
            .values(data_read_at=min(e.ended_at for e in last) - timedelta(microseconds=1))  # type: ignore[type-var]
        )
        steps = sum(e.n_steps for e in last)
    again = _trainer(db_url, engine, study).run_now()
    assert again is not None
    assert again.model_version is not None  # not skipped: there is something unseen
    with sessions() as s:
        mv = s.get(ModelVersion, (study.id, again.model_version))
        assert mv is not None
        assert mv.heldout_steps == steps
