"""The participant lifecycle (service + repository) on SQLite and PostgreSQL, and tokens.

Tests that take ``session`` run on both backends (``db_url`` in ``conftest.py``).
"""

from __future__ import annotations

import base64
import json
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict
from datetime import UTC, datetime
from itertools import pairwise
from typing import Any

import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.db import make_engine, session_factory, upgrade
from server.study import tokens
from server.study.config import StudyConfig, demo_study
from server.study.models.study import Episode, Event, Participant
from server.study.models.training import ModelVersion
from server.study.repository import Repository
from server.study.service import (
    ALLOWED,
    Allocation,
    AllocationError,
    BadTransition,
    NeedsProof,
    RepeatWorker,
    advance,
    allocate,
    authenticate,
    condition_orders,
    ensure_study,
    trial_plan,
)

SECRET = "test-secret-" + "x" * 32
CONDITIONS = ["direct", "timeopt", "prior", "learned"]


@pytest.fixture
def study() -> StudyConfig:
    return demo_study().model_copy(update={"conditions": CONDITIONS})


def _allocate(
    session: Session,
    study: StudyConfig,
    worker: str,
    assignment: str | None = None,
    keys: Sequence[str | None] = (),
) -> Allocation:
    allocation = allocate(
        session,
        study,
        platform="mturk",
        worker_id=worker,
        assignment_id=assignment or f"A-{worker}",
        hit_id="H1",
        external_session_id=None,
        secret=SECRET,
        resume_keys=[k for k in keys if k],
    )
    session.commit()
    return allocation


# --- tokens ----------------------------------------------------------------------------


def test_token_round_trip() -> None:
    token = tokens.issue("pid-123_x", SECRET)
    assert tokens.verify(token, SECRET) == "pid-123_x"
    assert set(token) <= set("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_.")


def test_tampered_token_is_refused() -> None:
    token = tokens.issue("alice", SECRET)
    payload, signature = token.split(".")
    forged = base64.urlsafe_b64encode(b"mallory:" + str(10**10).encode()).decode().rstrip("=")
    with pytest.raises(tokens.TokenError, match="bad signature"):
        tokens.verify(f"{forged}.{signature}", SECRET)
    flipped = signature[:-2] + ("A" if signature[-2] != "A" else "B") + signature[-1]
    with pytest.raises(tokens.TokenError, match="bad signature"):
        tokens.verify(f"{payload}.{flipped}", SECRET)
    with pytest.raises(tokens.TokenError, match="bad signature"):
        tokens.verify(token, SECRET + "other")


@pytest.mark.parametrize("token", ["", "abc", "a.b.c", "!!!.???", "a" * 600 + ".b", "abcde.f"])
def test_malformed_token_is_refused(token: str) -> None:
    with pytest.raises(tokens.TokenError, match="malformed"):
        tokens.verify(token, SECRET)


def test_expired_token_is_refused() -> None:
    token = tokens.issue("alice", SECRET, now=1_000_000)
    assert tokens.verify(token, SECRET, max_age=60, now=1_000_060) == "alice"
    with pytest.raises(tokens.TokenError, match="expired"):
        tokens.verify(token, SECRET, max_age=60, now=1_000_061)
    with pytest.raises(tokens.TokenError, match="future"):
        tokens.verify(token, SECRET, now=1_000_000 - 3600)


def test_only_the_hash_of_the_newest_token_is_stored(session: Session, study: StudyConfig) -> None:
    first = _allocate(session, study, "W1")
    assert first.participant.token_hash == tokens.token_hash(first.token)
    assert first.token not in (first.participant.token_hash or "")
    assert authenticate(session, first.token, SECRET).id == first.participant.id
    second = _allocate(session, study, "W1", keys=[first.resume_key])
    assert authenticate(session, second.token, SECRET).id == first.participant.id
    with pytest.raises(tokens.TokenError, match="replaced"):
        authenticate(session, first.token, SECRET)


# --- allocation ------------------------------------------------------------------------


def test_participant_ids_are_unguessable(session: Session, study: StudyConfig) -> None:
    ids = [_allocate(session, study, f"W{i}").participant.id for i in range(20)]
    assert len(set(ids)) == len(ids)
    for pid in ids:
        assert len(base64.urlsafe_b64decode(pid + "==")) * 8 >= 128


def test_ensure_study_inserts_the_prior_once(session: Session, study: StudyConfig) -> None:
    assert ensure_study(session, study).id == study.id
    prior = Repository(session).get_model_version(study.id, 0)
    assert prior is not None
    assert prior.memory == study.feature_memory
    assert prior.theta == [0.0] * len(prior.features)


def test_same_assignment_resumes(session: Session, study: StudyConfig) -> None:
    first = _allocate(session, study, "W1", "A1")
    session.expunge_all()
    with pytest.raises(NeedsProof, match="started in another browser"):
        _allocate(session, study, "W1", "A1")  # the two ids alone are no proof
    session.rollback()
    again = _allocate(session, study, "W1", "A1", keys=[first.resume_key])
    assert again.resume_key is None
    assert (first.resumed, again.resumed) == (False, True)
    assert again.participant.id == first.participant.id
    assert again.token != first.token
    assert again.participant.condition == first.participant.condition
    count = session.scalar(sa.select(sa.func.count()).select_from(Participant))
    assert count == 1


def test_repeat_worker_in_the_same_study_is_refused(session: Session, study: StudyConfig) -> None:
    first = _allocate(session, study, "W1", "A1")
    with pytest.raises(RepeatWorker, match="already took part in this study") as info:
        _allocate(session, study, "w1 ", "A2", keys=[first.resume_key])
    assert info.value.study_id == "demo"
    session.rollback()
    # without the key: a place of its own, marked as a possible repeat (admit, the default)
    blind = _allocate(session, study, "W1", "A2")
    assert blind.participant.repeat_of == first.participant.id


def test_worker_of_an_excluded_study_is_refused(session: Session, study: StudyConfig) -> None:
    pilot = study.model_copy(update={"id": "pilot"})
    ensure_study(session, pilot)
    key = _allocate(session, pilot, "W1").resume_key
    main = study.model_copy(update={"id": "main", "excluded_studies": ["other", "pilot"]})
    ensure_study(session, main)
    session.commit()
    with pytest.raises(RepeatWorker, match="study 'pilot', which it excludes"):
        _allocate(session, main, "W1", keys=[key])
    session.rollback()
    assert _allocate(session, main, "W2").resumed is False  # others are welcome
    # Excluding is one-way: a worker of main may still take the pilot.
    assert _allocate(session, pilot, "W2").resumed is False


def test_a_worker_who_left_cannot_resume(session: Session, study: StudyConfig) -> None:
    allocation = _allocate(session, study, "W1", "A1")
    advance(session, allocation.participant, "returned")
    session.commit()
    with pytest.raises(RepeatWorker, match="part in study 'demo' has ended \\(returned\\)"):
        _allocate(session, study, "W1", "A1", keys=[allocation.resume_key])


@pytest.mark.parametrize(
    ("worker", "assignment", "message"),
    [
        ("W1", "ASSIGNMENT_ID_NOT_AVAILABLE", "preview"),
        ("", "A1", "worker id is empty"),
        ("W 1", "A1", "printable ASCII"),
        ("W" * 65, "A1", "worker id is longer than 64"),
    ],
)
def test_previews_and_bad_ids_are_refused(
    session: Session, study: StudyConfig, worker: str, assignment: str, message: str
) -> None:
    with pytest.raises(AllocationError, match=message):
        _allocate(session, study, worker, assignment)


def test_least_filled_balances_and_returned_free_their_slot(
    session: Session, study: StudyConfig
) -> None:
    allocations = [_allocate(session, study, f"W{i}") for i in range(12)]
    conditions = [a.participant.condition for a in allocations]
    assert conditions[:4] == CONDITIONS  # ties go in the config's order
    assert Counter(conditions) == dict.fromkeys(CONDITIONS, 3)
    prior = next(a.participant for a in allocations if a.participant.condition == "prior")
    advance(session, prior, "abandoned")
    session.commit()
    assert _allocate(session, study, "W12").participant.condition == "prior"
    assert _allocate(session, study, "W13").participant.condition == "direct"


def test_within_design_rotates_a_latin_square(session: Session, study: StudyConfig) -> None:
    within = study.model_copy(update={"design": "within", "trials_per_participant": 8})
    orders = [_allocate(session, within, f"W{i}").participant.condition or "" for i in range(8)]
    rows = [order.split(",") for order in orders[:4]]
    assert orders[4:] == orders[:4]  # the square repeats
    assert len(set(orders[:4])) == 4
    for position in range(4):  # every condition once in every position
        assert sorted(row[position] for row in rows) == sorted(CONDITIONS)
    participant = session.scalars(sa.select(Participant).where(Participant.worker_id == "W1")).one()
    scored = [t.condition for t in trial_plan(within, participant) if not t.practice]
    order = (participant.condition or "").split(",")
    assert scored == [c for c in order for _ in range(2)]  # blocks of two per condition


@pytest.mark.parametrize("n", [2, 3, 4, 5])
def test_condition_orders_are_williams_squares(n: int) -> None:
    names = [f"c{i}" for i in range(n)]
    rows = condition_orders(names)
    assert len(rows) == (n if n % 2 == 0 else 2 * n)
    for position in range(n):
        column = Counter(row[position] for row in rows)
        assert set(column.values()) == {len(rows) // n}
    follows = Counter(pair for row in rows for pair in pairwise(row))
    assert len(follows) == n * (n - 1)  # every ordered pair, equally often
    assert len(set(follows.values())) == 1


# --- status lifecycle ------------------------------------------------------------------


def test_the_happy_path_sets_each_timestamp(session: Session, study: StudyConfig) -> None:
    participant = _allocate(session, study, "W1").participant
    assert participant.status == "allocated"
    for status in ("consented", "started", "completed", "submitted", "approved", "bonused"):
        advance(session, participant, status)
    session.commit()
    session.expunge_all()
    stored = session.get_one(Participant, participant.id)
    assert stored.status == "bonused"
    times = [stored.consented_at, stored.started_at, stored.completed_at, stored.submitted_at]
    assert all(t is not None and t.tzinfo == UTC for t in times)
    assert times == sorted(times)  # type: ignore[type-var]


def test_refused_transitions_name_the_allowed_ones(session: Session, study: StudyConfig) -> None:
    participant = _allocate(session, study, "W1").participant
    with pytest.raises(
        BadTransition,
        match=r"from 'allocated' to 'started' \(allowed: consented, returned, abandoned\)",
    ):
        advance(session, participant, "started")
    advance(session, participant, "consented", now=datetime(2030, 1, 1, tzinfo=UTC))
    advance(session, participant, "abandoned")
    with pytest.raises(BadTransition, match="none: the status is final"):
        advance(session, participant, "consented")
    session.commit()
    assert participant.consented_at == datetime(2030, 1, 1, tzinfo=UTC)
    assert participant.status == "abandoned"


def test_submitted_workers_cannot_leave() -> None:
    assert "returned" not in ALLOWED["submitted"]
    live = ("allocated", "consented", "started", "completed")
    assert all({"returned", "abandoned"} <= set(ALLOWED[s]) for s in live)


def test_a_concurrent_move_is_refused(engine: sa.Engine, study: StudyConfig) -> None:
    factory = session_factory(engine)
    with factory() as one:
        ensure_study(one, study)
        participant = _allocate(one, study, "W1").participant
    with factory() as two:
        advance(two, two.get_one(Participant, participant.id), "returned")
        two.commit()
    with factory() as one:
        one.add(participant)  # still says "allocated": stale
        with pytest.raises(BadTransition, match="from 'returned' to 'consented'"):
            advance(one, participant, "consented")


# --- episodes, steps, events, survey ---------------------------------------------------


def _episode(session: Session, participant: Participant, trial_index: int = 0) -> Episode:
    return Repository(session).insert_episode(
        Episode(
            participant_id=participant.id,
            study_id=participant.study_id,
            trial_index=trial_index,
            condition="direct",
            map_name="open",
            map_digest="0" * 64,
            goal=0,
            model_version=0,
        )
    )


def _step(seq: int) -> dict[str, object]:
    return {
        "seq": seq,
        "t": seq,
        "state_before": 0,
        "key": 1,
        "effect": 1,
        "state_input": 1,
        "action": 0,
        "state_after": 1,
        "belief": [0.5, 0.5],
        "q_keep": None,
        "q_switch": None,
        "cost": 1.0,
        "time": 1.0,
        "decision_us": 50.0,
    }


def test_a_duplicate_step_is_ignored_and_reported(session: Session, study: StudyConfig) -> None:
    repo = Repository(session)
    episode = _episode(session, _allocate(session, study, "W1").participant)
    first = repo.insert_steps(episode.id, [_step(2), _step(1)])
    assert (first.inserted, first.duplicates) == ((2, 1), ())
    session.commit()
    again = repo.insert_steps(episode.id, [_step(2), _step(3), _step(3)])
    assert (again.inserted, again.duplicates) == ((3,), (2, 3))
    assert repo.insert_steps(episode.id, [_step(1)]).duplicates == (1,)
    session.commit()
    assert repo.count_steps(episode.id) == 3
    steps = repo.list_steps(episode.id)
    assert [s.seq for s in steps] == [1, 2, 3]
    assert all(s.received_at.tzinfo == UTC for s in steps)


def test_open_episode_events_and_survey(session: Session, study: StudyConfig) -> None:
    repo = Repository(session)
    participant = _allocate(session, study, "W1").participant
    assert repo.open_episode(participant.id) is None
    done = _episode(session, participant, 0)
    done.outcome = "reached"
    running = _episode(session, participant, 1)
    assert repo.open_episode(participant.id) == running
    assert [e.id for e in repo.list_episodes(participant.id)] == [done.id, running.id]
    repo.insert_event(Event(participant_id=participant.id, episode_id=running.id, kind="blur"))
    repo.upsert_survey_answers(participant.id, {"control": "5", "comments": "fine"})
    repo.upsert_survey_answers(participant.id, {"control": "6"})
    session.commit()
    assert repo.survey_answers(participant.id) == {"control": "6", "comments": "fine"}


# --- the trial plan --------------------------------------------------------------------


def _participant(study: StudyConfig, pid: str = "p-abc", condition: str = "learned") -> Participant:
    return Participant(id=pid, study_id=study.id, condition=condition)


def test_trial_plan_puts_practice_first(study: StudyConfig) -> None:
    plan = trial_plan(study, _participant(study))
    grids = study.grid_maps()
    n_practice = study.practice_trials
    assert len(plan) == n_practice + study.trials_per_participant
    assert [t.index for t in plan] == list(range(len(plan)))
    assert all(t.practice and t.condition == "direct" for t in plan[:n_practice])
    assert all(not t.practice and t.condition == "learned" for t in plan[n_practice:])
    scored_maps = [t.map_name for t in plan[n_practice:]]
    assert scored_maps == [study.maps[i % len(study.maps)] for i in range(len(scored_maps))]
    assert all(0 <= t.goal < grids[t.map_name].n_goals for t in plan)


def test_trial_plan_is_the_same_in_another_process(study: StudyConfig) -> None:
    long = study.model_copy(update={"trials_per_participant": 40})
    plan = [asdict(t) for t in trial_plan(long, _participant(long))]
    assert plan == [asdict(t) for t in trial_plan(long, _participant(long))]
    other = [asdict(t) for t in trial_plan(long, _participant(long, "p-abd"))]
    assert [t["goal"] for t in other] != [t["goal"] for t in plan]
    code = (
        "import json; from dataclasses import asdict\n"
        "from server.study.config import demo_study\n"
        "from server.study.models.study import Participant\n"
        "from server.study.service import trial_plan\n"
        "s = demo_study().model_copy(update={'trials_per_participant': 40})\n"
        "p = Participant(id='p-abc', study_id=s.id, condition='learned')\n"
        "print(json.dumps([asdict(t) for t in trial_plan(s, p)]))\n"
    )
    env = {"PYTHONHASHSEED": "12345", "PATH": ""}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
    )
    assert json.loads(out.stdout) == plan


def test_a_lost_allocation_race_asks_for_a_reload(
    session: Session, study: StudyConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two first joins of one attempt at once (a double click): the loser's insert
    conflicts, and since only the winner was handed the resume key, the loser is told
    to reload (the page then finds the winner's key in its storage)."""
    winner = _allocate(session, study, "W1", "A1")
    lookups = iter([None])  # the first lookup misses the row, as a concurrent request would
    real = Repository.find_attempt

    def racing(self: Repository, study_id: str, worker_id: str, assignment: str) -> Any:
        return next(lookups, real(self, study_id, worker_id, assignment))

    monkeypatch.setattr(Repository, "find_attempt", racing)
    with pytest.raises(NeedsProof, match="reload the page"):
        _allocate(session, study, "W1", "A1")
    session.rollback()
    assert session.scalar(sa.select(sa.func.count()).select_from(Participant)) == 1
    # the page proposes one key per attempt: a loser that holds the winner's resumes it
    lookups = iter([None])
    again = _allocate(session, study, "W1", "A1", keys=[winner.resume_key])
    assert (again.resumed, again.participant.id) == (True, winner.participant.id)


def test_a_burst_of_simultaneous_joins_is_still_balanced(
    engine: sa.Engine, session: Session, study: StudyConfig
) -> None:
    # Each join counts the conditions and inserts in its own transaction; without a
    # per-study lock, joins that overlap all see the same counts and pick the same
    # condition (PostgreSQL without the lock: uneven counts in 3 runs out of 3).
    n = 16
    barrier = threading.Barrier(n)
    factory = session_factory(engine)
    errors: list[BaseException] = []

    def join(i: int) -> None:
        try:
            with factory() as s:
                barrier.wait(timeout=30)
                _allocate(s, study, f"B{i}")
        except BaseException as exc:  # reported below, with the others
            errors.append(exc)

    threads = [threading.Thread(target=join, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert errors == []
    counts = Counter(session.scalars(sa.select(Participant.condition)).all())
    assert counts == dict.fromkeys(CONDITIONS, n // len(CONDITIONS))


def test_a_lost_race_to_insert_the_study_uses_the_winner(
    session: Session, study: StudyConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Two app processes start at once on a new database: both miss the study's row and
    # insert it; the loser must take the winner's row, not fail its start-up.
    lookups = iter([None])  # the first lookup misses the row the other process committed
    real = Repository.get_study

    def racing(self: Repository, study_id: str) -> Any:
        return next(lookups, real(self, study_id))

    monkeypatch.setattr(Repository, "get_study", racing)
    row = ensure_study(session, study)
    session.commit()
    assert row.id == study.id
    assert session.scalar(sa.select(sa.func.count()).select_from(ModelVersion)) == 1


@pytest.mark.postgres
def test_a_rejoin_and_a_hello_of_one_worker_at_once_do_not_deadlock(postgres_url: str) -> None:
    # A second tab's /api/join (study row locked, then the participant's token updated)
    # against the first tab's hello (participant locked, then an episode inserted, whose
    # foreign key takes KEY SHARE on the study row). With FOR UPDATE locks PostgreSQL
    # found a deadlock and aborted one of them.
    from server.study.play import EngineCache, next_episode

    study = demo_study().model_copy(update={"id": "deadlock", "practice_trials": 0})
    upgrade(postgres_url)
    engine = make_engine(postgres_url)
    factory = session_factory(engine)
    try:
        with factory() as s:
            ensure_study(s, study)
            first = _allocate(s, study, "W")
            participant = first.participant
            advance(s, participant, "consented")
            advance(s, participant, "started")
            s.commit()
            pid = participant.id
        joined, locked = threading.Event(), threading.Event()
        outcome: dict[str, str] = {}

        def rejoin() -> None:
            try:
                with factory() as s:
                    Repository(s).lock_study(study.id)
                    joined.set()
                    locked.wait(timeout=10)
                    time.sleep(0.2)  # the hello is now waiting on the study row
                    _allocate(s, study, "W", keys=[first.resume_key])
                outcome["join"] = "ok"
            except Exception as exc:  # reported by the assertion below
                outcome["join"] = f"{type(exc).__name__}: {exc}"

        def hello() -> None:
            try:
                with factory() as s:
                    joined.wait(timeout=10)
                    me = Repository(s).lock_participant(pid)
                    assert me is not None
                    locked.set()
                    next_episode(s, study, me, EngineCache(study))
                    s.commit()
                outcome["hello"] = "ok"
            except Exception as exc:
                outcome["hello"] = f"{type(exc).__name__}: {exc}"

        threads = [threading.Thread(target=rejoin), threading.Thread(target=hello)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
        assert outcome == {"join": "ok", "hello": "ok"}
    finally:
        engine.dispose()
