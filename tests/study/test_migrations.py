"""The migrations build exactly the schema the models describe, on SQLite and PostgreSQL.

The ``db_url`` and ``engine`` fixtures (``conftest.py``) run each test on both backends.
"""

from __future__ import annotations

import json
import subprocess
import sys
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.db import (
    MIGRATIONS_DIR,
    SQLITE_BUSY_TIMEOUT_MS,
    current_revision,
    downgrade,
    make_engine,
    normalize_url,
    session_factory,
    upgrade,
)
from server.study.models.base import Base
from server.study.models.payment import Payment, Posting
from server.study.models.study import (
    EPISODE_OUTCOMES,
    EVENT_KINDS,
    Episode,
    Event,
    Keydown,
    Participant,
    Step,
    Study,
    SurveyAnswer,
)
from server.study.models.training import ModelVersion, TrainerRun

HEAD = "0013"
TABLES_0001 = {"study", "participant", "model_version", "episode", "step", "event", "survey_answer"}
TABLES = TABLES_0001 | {
    "trainer_run",
    "trainer_lease",
    "api_token",
    "researcher",
    "admin_session",
    "login_attempt",
    "keydown",
    "payment",
    "posting",
}


def _schema_diff(engine: sa.Engine) -> list[object]:
    with engine.connect() as conn:
        context = MigrationContext.configure(conn, opts={"compare_type": True})
        return list(compare_metadata(context, Base.metadata))


def test_migrations_agree_with_models(engine: sa.Engine, db_url: str) -> None:
    assert _schema_diff(engine) == []
    assert set(sa.inspect(engine).get_table_names()) == TABLES | {"alembic_version"}
    assert current_revision(db_url) == HEAD


# The tables in the order of server/study/models/__init__.py's imports (study, training,
# admin, payment): the codebook's default order and docs/data.md's.
TABLE_ORDER = [
    "study",
    "participant",
    "episode",
    "step",
    "keydown",
    "event",
    "survey_answer",
    "model_version",
    "trainer_run",
    "trainer_lease",
    "api_token",
    "researcher",
    "admin_session",
    "login_attempt",
    "payment",
    "posting",
]


@pytest.mark.parametrize("module", ["base", "study", "training", "admin", "payment"])
def test_importing_any_model_module_registers_every_table_in_order(module: str) -> None:
    # In a fresh interpreter, importing one domain module (or the base alone) must give
    # Alembic and the codebook the whole metadata, always in the same order.
    code = (
        f"import json, server.study.models.{module}; "
        "from server.study.models.base import Base; "
        "print(json.dumps(list(Base.metadata.tables)))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert json.loads(result.stdout.strip().splitlines()[-1]) == TABLE_ORDER
    assert set(TABLE_ORDER) == TABLES
    assert list(Base.metadata.tables) == TABLE_ORDER


def test_check_constraints_agree_with_models(engine: sa.Engine) -> None:
    # compare_metadata ignores CHECK constraints: compare their names and columns here.
    inspector = sa.inspect(engine)
    for table in Base.metadata.sorted_tables:
        expected = {str(c.name) for c in table.constraints if isinstance(c, sa.CheckConstraint)}
        found = {str(c["name"]) for c in inspector.get_check_constraints(table.name)}
        assert found == expected, table.name


def test_upgrade_twice_is_a_no_op(engine: sa.Engine, db_url: str) -> None:
    with Session(engine) as session, session.begin():
        session.add(Study(id="s", name="S", config={"a": 1}))
    upgrade(db_url)
    assert current_revision(db_url) == HEAD
    with Session(engine) as session:
        assert session.get(Study, "s") is not None


def test_downgrade_to_base_drops_every_table(engine: sa.Engine, db_url: str) -> None:
    downgrade(db_url, "base")
    assert current_revision(db_url) is None
    assert set(sa.inspect(engine).get_table_names()) <= {"alembic_version"}
    upgrade(db_url)
    assert _schema_diff(engine) == []


def test_fresh_database_has_no_revision(db_url: str) -> None:
    assert current_revision(db_url) is None


def test_sqlite_connections_use_wal_and_foreign_keys(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'p.db'}")
    try:
        with engine.connect() as conn:
            pragma = conn.exec_driver_sql
            assert pragma("PRAGMA journal_mode").scalar() == "wal"
            assert pragma("PRAGMA foreign_keys").scalar() == 1
            assert pragma("PRAGMA synchronous").scalar() == 1  # NORMAL
            assert pragma("PRAGMA busy_timeout").scalar() == SQLITE_BUSY_TIMEOUT_MS
    finally:
        engine.dispose()


@pytest.mark.parametrize(
    "url", ["postgres://u:p@h:5432/d", "postgresql://u:p@h:5432/d", "postgresql+psycopg://u:p@h/d"]
)
def test_postgres_urls_use_psycopg(url: str) -> None:
    assert normalize_url(url).drivername == "postgresql+psycopg"
    assert make_engine(url).dialect.driver == "psycopg"


def test_migrations_dir_is_the_top_level_one() -> None:
    assert (MIGRATIONS_DIR / "env.py").is_file()
    assert MIGRATIONS_DIR.parent == Path(__file__).resolve().parents[2]


# --- constraints and types, on both backends ------------------------------------------


def _add_episode(session: Session) -> Episode:
    # No relationship() links the models, so the unit of work does not order inserts by
    # foreign key: flush parents first.
    session.add(Study(id="s", name="S", config={}))
    session.flush()
    session.add(
        ModelVersion(
            study_id="s",
            version=0,
            features=["f"],
            memory=1,
            theta=[0.5],
            lambda_=0.1,
            prior={"beta": 1.0, "w_time": 1.0, "w_input": 1.0},
            n_steps=0,
        )
    )
    participant = Participant(study_id="s", platform="mturk", worker_id="W1", assignment_id="A1")
    session.add(participant)
    session.flush()
    episode = Episode(
        participant_id=participant.id,
        study_id="s",
        trial_index=0,
        condition="direct",
        map_name="maze",
        map_digest="0" * 64,
        goal=1,
        model_version=0,
    )
    session.add(episode)
    session.flush()
    return episode


def _step(episode: Episode, seq: int) -> Step:
    return Step(
        episode_id=episode.id,
        seq=seq,
        t=seq,
        state_before=0,
        key=1,
        effect=1,
        state_input=1,
        action=0,
        state_after=1,
        belief=[0.5, 0.5],
        q_keep=1.0,
        q_switch=2.0,
        cost=1.0,
        time=1.0,
        decision_us=120.0,
    )


def test_a_resent_step_is_rejected(engine: sa.Engine) -> None:
    with session_factory(engine)() as session:
        episode = _add_episode(session)
        session.add(_step(episode, 1))
        session.commit()
        session.add(_step(episode, 1))
        with pytest.raises(IntegrityError):
            session.commit()
        session.rollback()
        session.add(_step(episode, 2))
        session.commit()
        assert session.scalars(sa.select(Step.seq).order_by(Step.seq)).all() == [1, 2]


@pytest.mark.parametrize(
    ("table", "column", "value"),
    [
        (Participant, "status", "paid"),
        (Participant, "platform", "mechanical-turk"),
        (Episode, "outcome", "won"),
    ],
)
def test_check_constraints_reject_unknown_values(
    engine: sa.Engine, table: type[Base], column: str, value: str
) -> None:
    with session_factory(engine)() as session:
        _add_episode(session)
        session.commit()
        with pytest.raises(IntegrityError):
            session.execute(sa.update(table).values({column: value}))


def test_unknown_event_kind_and_duplicate_answer_are_rejected(engine: sa.Engine) -> None:
    with session_factory(engine)() as session:
        episode = _add_episode(session)
        session.commit()
        session.add(Event(participant_id=episode.participant_id, kind="click"))
        with pytest.raises(IntegrityError):
            session.commit()
        session.rollback()
        for _ in range(2):
            session.add(SurveyAnswer(participant_id=episode.participant_id, item="q1", value="3"))
        with pytest.raises(IntegrityError):
            session.commit()


def test_foreign_keys_are_enforced(engine: sa.Engine) -> None:
    with session_factory(engine)() as session:
        session.add(Participant(study_id="nope", platform="bot", worker_id="W", assignment_id="A"))
        with pytest.raises(IntegrityError):
            session.commit()
        session.rollback()
        _add_episode(session)
        session.commit()
        # The model version must be one of the study's own.
        with pytest.raises(IntegrityError):
            session.execute(sa.update(Episode).values(model_version=7))


def test_deleting_a_participant_deletes_their_data(engine: sa.Engine) -> None:
    with session_factory(engine)() as session:
        episode = _add_episode(session)
        session.add(_step(episode, 1))
        session.add(
            Event(participant_id=episode.participant_id, episode_id=episode.id, kind="blur")
        )
        session.add(SurveyAnswer(participant_id=episode.participant_id, item="q1", value="3"))
        session.commit()
        session.execute(sa.delete(Participant))
        session.commit()
        for model in (Episode, Step, Event, SurveyAnswer):
            assert session.scalar(sa.select(sa.func.count()).select_from(model)) == 0


def test_defaults_and_utc_datetimes(engine: sa.Engine) -> None:
    factory = session_factory(engine)
    with factory() as session:
        episode = _add_episode(session)
        participant = session.get_one(Participant, episode.participant_id)
        plus_two = timezone(timedelta(hours=2))
        participant.consented_at = datetime(2030, 1, 1, 14, 0, tzinfo=plus_two)
        session.commit()
        ids = {participant.id, episode.id}
    with factory() as session:
        participant = session.get_one(Participant, participant.id)
        assert participant.status == "allocated"
        assert len(participant.id) >= 22
        assert len(ids) == 2
        assert participant.consented_at == datetime(2030, 1, 1, 12, 0, tzinfo=UTC)
        assert participant.consented_at.tzinfo == UTC
        assert participant.created_at.tzinfo == UTC
        assert abs(datetime.now(UTC) - participant.created_at) < timedelta(minutes=1)
        episode = session.get_one(Episode, episode.id)
        assert (episode.outcome, episode.n_steps, episode.n_fights) == ("running", 0, 0)
        assert episode.practice is False
        participant.started_at = datetime(2030, 1, 1)  # naive: refused
        with pytest.raises(sa.exc.StatementError, match="naive datetime"):
            session.commit()


def test_every_value_the_models_list_passes_the_migrated_checks(engine: sa.Engine) -> None:
    # The CHECK texts are written out in the migrations: each value the models allow
    # must get through them, and each trial can have several attempts.
    with session_factory(engine)() as session:
        episode = _add_episode(session)
        session.commit()
        for outcome in EPISODE_OUTCOMES:
            session.execute(sa.update(Episode).values(outcome=outcome))
        for kind in EVENT_KINDS:
            session.add(Event(participant_id=episode.participant_id, kind=kind))
        session.flush()

        def attempt(n: int) -> Episode:
            return Episode(
                participant_id=episode.participant_id,
                study_id="s",
                trial_index=0,
                attempt=n,
                condition="direct",
                map_name="maze",
                map_digest="0" * 64,
                goal=1,
            )

        session.add(attempt(1))
        session.commit()  # a second attempt of the same trial
        session.add(attempt(1))  # but not the same attempt twice
        with pytest.raises(IntegrityError):
            session.commit()


_ROWS_0001 = [
    "INSERT INTO study (id, name, config, created_at) VALUES ('s', 'S', '{}', CURRENT_TIMESTAMP)",
    "INSERT INTO model_version (study_id, version, created_at, features, memory, theta, "
    "lambda_reg, prior, n_steps) VALUES ('s', 0, CURRENT_TIMESTAMP, '[]', 2, '[]', 0, '{}', 0)",
    "INSERT INTO participant (id, study_id, platform, worker_id, assignment_id, status, "
    "created_at, updated_at) VALUES ('p', 's', 'mturk', 'W', 'A', 'started', "
    "CURRENT_TIMESTAMP, CURRENT_TIMESTAMP)",
    "INSERT INTO episode (id, participant_id, study_id, trial_index, practice, condition, "
    "map_name, map_digest, goal, model_version, started_at, outcome, n_steps, user_cost, "
    "total_time, n_inputs, n_switches, n_fights) VALUES ('e', 'p', 's', 0, false, 'direct', "
    "'maze', 'd', 0, 0, CURRENT_TIMESTAMP, 'reached', 2, 2.0, 2.0, 2, 0, 0)",
    "INSERT INTO episode (id, participant_id, study_id, trial_index, practice, condition, "
    "map_name, map_digest, goal, model_version, started_at, outcome, n_steps, user_cost, "
    "total_time, n_inputs, n_switches, n_fights) VALUES ('f', 'p', 's', 1, false, 'direct', "
    "'maze', 'd', 0, NULL, CURRENT_TIMESTAMP, 'running', 0, 0, 0, 0, 0, 0)",
    *(
        "INSERT INTO step (episode_id, seq, t, state_before, key, effect, state_input, "
        f"action, state_after, belief, cost, time, decision_us, received_at) VALUES ('e', {i}, "
        f"{i}, 0, 0, 0, 0, 0, 0, '[1.0]', 1, 1, 1, CURRENT_TIMESTAMP)"
        for i in range(2)
    ),
    "INSERT INTO event (participant_id, episode_id, kind, payload, created_at) "
    "VALUES ('p', 'e', 'focus', '{}', CURRENT_TIMESTAMP)",
    "INSERT INTO event (participant_id, episode_id, kind, payload, created_at) "
    "VALUES ('p', 'f', 'reload', '{}', CURRENT_TIMESTAMP)",
    "INSERT INTO survey_answer (participant_id, item, value, created_at) "
    "VALUES ('p', 'control', '5', CURRENT_TIMESTAMP)",
]


def _counts(engine: sa.Engine) -> dict[str, int]:
    with engine.connect() as conn:
        return {
            t: int(conn.execute(sa.text(f"SELECT count(*) FROM {t}")).scalar() or 0)
            for t in sorted(TABLES_0001)
        }


def test_0002_keeps_every_row_of_a_0001_database_up_down_and_up(
    engine: sa.Engine, db_url: str
) -> None:
    # A study database as 0001 left it: a model version every episode points at, steps,
    # events, answers. SQLite's batch mode rebuilds tables; with foreign keys on, its DROP
    # TABLE would refuse (model_version) or cascade-delete children (steps, events).
    downgrade(db_url, "0001")
    with engine.begin() as conn:
        for statement in _ROWS_0001:
            conn.execute(sa.text(statement))
    before = _counts(engine)
    assert before["step"] == 2
    assert before["event"] == 2
    upgrade(db_url)
    assert _counts(engine) == before
    downgrade(db_url, "0001")  # nothing only 0002 can hold: allowed, and keeps every row
    assert _counts(engine) == before
    upgrade(db_url)
    assert _counts(engine) == before
    with session_factory(engine)() as session:
        old = session.get(Episode, "e")
        assert old is not None
        assert (old.attempt, old.outcome, old.n_steps, old.model_version) == (0, "reached", 2, 0)
        assert session.get(ModelVersion, ("s", 0)).kind == "prior"  # type: ignore[union-attr]


def test_0002_refuses_a_downgrade_that_would_lose_rows(engine: sa.Engine, db_url: str) -> None:
    downgrade(db_url, "0001")
    with engine.begin() as conn:
        for statement in _ROWS_0001:
            conn.execute(sa.text(statement))
    upgrade(db_url)
    with session_factory(engine)() as session:
        session.add(
            Episode(
                participant_id="p",
                study_id="s",
                trial_index=0,
                attempt=1,
                outcome="restarted",
                condition="direct",
                map_name="maze",
                map_digest="d",
                goal=0,
            )
        )
        session.commit()
    with pytest.raises(RuntimeError, match="cannot downgrade below 0002: 1 restarted"):
        downgrade(db_url, "0001")
    # PostgreSQL rolls the whole downgrade back (transactional DDL); on SQLite 0003's
    # step has come down before 0002's refused.
    stopped_at = HEAD if db_url.startswith("postgresql") else "0002"
    assert current_revision(db_url) == stopped_at
    assert _counts(engine)["episode"] == 3
    with engine.begin() as conn:
        conn.execute(sa.text("DELETE FROM episode WHERE attempt = 1"))
        conn.execute(
            sa.text(
                "INSERT INTO model_version (study_id, version, kind, created_at, features, "
                "memory, theta, lambda_reg, prior, n_steps) VALUES ('s', 1, 'prior', "
                "CURRENT_TIMESTAMP, '[]', 2, '[]', 0, '{}', 10)"
            )
        )
    with pytest.raises(RuntimeError, match="1 refit prior model versions"):
        downgrade(db_url, "0001")
    assert current_revision(db_url) == stopped_at


def test_0003_refuses_a_downgrade_that_would_lose_the_trainer_log(
    engine: sa.Engine, db_url: str
) -> None:
    with session_factory(engine)() as session:
        session.add(Study(id="s", name="s", config={}))
        session.flush()
        session.add(TrainerRun(study_id="s", trigger="manual", status="failed", reason="x"))
        session.commit()
    with pytest.raises(RuntimeError, match="cannot downgrade below 0003: 1 trainer_run"):
        downgrade(db_url, "0002")
    # PostgreSQL rolls the whole downgrade back; on SQLite 0004's step came down first.
    assert current_revision(db_url) == (HEAD if db_url.startswith("postgresql") else "0003")
    with engine.begin() as conn:
        conn.execute(sa.text("DELETE FROM trainer_run"))
    downgrade(db_url, "0002")
    assert current_revision(db_url) == "0002"


def _study_with_participant(engine: sa.Engine, **participant: Any) -> None:
    """Study ``s`` with participant ``p`` (``participant``: more of its columns)."""
    with session_factory(engine)() as session:
        session.add(Study(id="s", name="s", config={}))
        session.flush()
        session.add(
            Participant(
                id="p",
                study_id="s",
                platform="local",
                worker_id="w",
                assignment_id="a",
                condition="direct",
                **participant,
            )
        )
        session.commit()


def test_0004_refuses_a_downgrade_that_would_lose_unreplayable_episodes(
    engine: sa.Engine, db_url: str
) -> None:
    _study_with_participant(engine)
    with session_factory(engine)() as session:
        session.add(Event(participant_id="p", kind="unreplayable", payload={}))
        session.commit()
    with pytest.raises(
        RuntimeError,
        match="cannot downgrade below 0004: 0 unreplayable episodes and 1 unreplayable events",
    ):
        downgrade(db_url, "0003")
    # PostgreSQL rolls the whole downgrade back; on SQLite 0006's and 0005's came down.
    assert current_revision(db_url) == (HEAD if db_url.startswith("postgresql") else "0004")
    with engine.begin() as conn:
        conn.execute(sa.text("DELETE FROM event"))
    downgrade(db_url, "0003")
    assert current_revision(db_url) == "0003"


def test_0005_refuses_a_downgrade_that_would_lose_which_survey_items_were_asked(
    engine: sa.Engine, db_url: str
) -> None:
    _study_with_participant(engine, survey_items=["control", "comments"])
    with pytest.raises(RuntimeError, match="cannot downgrade below 0005: 1 participants"):
        downgrade(db_url, "0004")
    # PostgreSQL rolls the whole downgrade back; on SQLite 0006's step came down first.
    assert current_revision(db_url) == (HEAD if db_url.startswith("postgresql") else "0005")
    with engine.begin() as conn:
        conn.execute(sa.text("UPDATE participant SET survey_items = NULL"))
    downgrade(db_url, "0004")
    assert current_revision(db_url) == "0004"
    upgrade_again = sa.inspect(engine).get_columns("participant")
    assert "survey_items" not in {c["name"] for c in upgrade_again}


def test_0006_refuses_a_downgrade_that_would_lose_the_input_log(
    engine: sa.Engine, db_url: str
) -> None:
    _study_with_participant(engine, status="screened_out")
    with session_factory(engine)() as session:
        session.add(
            Episode(
                id="e",
                participant_id="p",
                study_id="s",
                trial_index=0,
                map_name="tiny",
                goal=0,
                condition="direct",
                practice=False,
                map_digest="d",
            )
        )
        session.flush()
        session.add(Keydown(episode_id="e", n=0, key=1, repeat=False, outcome="sent"))
        session.add(Event(participant_id="p", kind="idle", payload={"phase": "prompt"}))
        session.commit()
    with pytest.raises(
        RuntimeError,
        match="cannot downgrade below 0006: 1 keydown rows, 0 steps with a press, 1 "
        "comprehension or idle events and 1 screened-out participants",
    ):
        downgrade(db_url, "0005")
    # PostgreSQL rolls the whole downgrade back; on SQLite 0007's came down.
    assert current_revision(db_url) == (HEAD if db_url.startswith("postgresql") else "0006")
    with engine.begin() as conn:
        conn.execute(sa.text("DELETE FROM keydown"))
        conn.execute(sa.text("DELETE FROM event"))
        conn.execute(sa.text("UPDATE participant SET status = 'abandoned'"))
    downgrade(db_url, "0005")
    assert current_revision(db_url) == "0005"
    assert "keydown" not in sa.inspect(engine).get_table_names()
    assert "press" not in {c["name"] for c in sa.inspect(engine).get_columns("step")}


def _sql(url: str, statement: str, params: dict[str, Any] | None = None) -> list[Any]:
    """One statement in a transaction of its own, on an engine disposed afterwards."""
    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            result = conn.execute(sa.text(statement), params or {})
            return [tuple(r) for r in result] if result.returns_rows else []
    finally:
        engine.dispose()


def _insert_0006_participant(
    url: str, pid: str, platform: str, worker: str, assignment: str
) -> None:
    _sql(
        url,
        "INSERT INTO participant (id, study_id, platform, worker_id, assignment_id, hit_id,"
        " status, socket_claims, created_at, updated_at) VALUES (:id, 's', :platform, :w, :a,"
        " ' hit1 ', 'allocated', 0, :t, :t)",
        {"id": pid, "platform": platform, "w": worker, "a": assignment, "t": datetime.now(UTC)},
    )


def test_0007_normalises_the_stored_ids_and_refuses_collisions(db_url: str) -> None:
    upgrade(db_url, "0006")
    _sql(
        db_url,
        "INSERT INTO study (id, name, config, created_at) VALUES ('s', 's', '{}', :t)",
        {"t": datetime.now(UTC)},
    )
    _insert_0006_participant(db_url, "p1", "mturk", " a1b2 ", "asg1")
    _insert_0006_participant(db_url, "p2", "prolific", "ABCDEF", "SESS")
    _insert_0006_participant(db_url, "p3", "local", " Local ", "A")
    upgrade(db_url)
    rows = _sql(db_url, "SELECT id, worker_id, assignment_id, hit_id FROM participant ORDER BY id")
    assert rows == [
        ("p1", "A1B2", "ASG1", "HIT1"),
        ("p2", "abcdef", "sess", "hit1"),
        ("p3", "Local", "A", "hit1"),
    ]
    downgrade(db_url, "0006")
    # the same worker in two spellings: the later row becomes its second attempt
    _insert_0006_participant(db_url, "p4", "mturk", "A1b2", "other")
    upgrade(db_url)
    assert _sql(db_url, "SELECT repeat_of FROM participant WHERE id = 'p4'") == [("p1",)]
    # two attempts of one worker cannot be taken below 0007
    with pytest.raises(RuntimeError, match="cannot downgrade below 0007: 1 workers"):
        downgrade(db_url, "0006")
    _sql(db_url, "DELETE FROM participant WHERE id = 'p4'")
    downgrade(db_url, "0006")
    # the same attempt in two spellings: the upgrade stops and names them
    _insert_0006_participant(db_url, "p5", "mturk", "a1b2", "ASG1")
    with pytest.raises(RuntimeError, match="participants p1 and p5 of study 's' are the same"):
        upgrade(db_url)
    assert current_revision(db_url) == "0006"


def test_0008_refuses_a_downgrade_that_would_lose_the_payment_ledger(
    engine: sa.Engine, db_url: str
) -> None:
    _study_with_participant(engine, status="approved")
    with session_factory(engine)() as session:
        session.add(
            Payment(
                study_id="s",
                participant_id="p",
                platform="mturk",
                environment="sandbox",
                worker_id="W",
                assignment_id="A",
                amount_cents=100,
                fee_cents=20,
                token="assistlab-t",
                reason="r",
                rule={},
            )
        )
        session.add(
            Posting(
                study_id="s",
                platform="mturk",
                environment="sandbox",
                kind="hit",
                external_id="H",
                status="created",
                committed_cents=1620,
                details={},
            )
        )
        session.commit()
    downgrade(db_url, "0008")  # 0009 holds nothing here
    with pytest.raises(
        RuntimeError, match="cannot downgrade below 0008: 1 payment rows and 1 postings"
    ):
        downgrade(db_url, "0007")
    assert current_revision(db_url) == "0008"
    with engine.begin() as conn:
        conn.execute(sa.text("DELETE FROM payment"))
        conn.execute(sa.text("DELETE FROM posting"))
    downgrade(db_url, "0007")
    assert current_revision(db_url) == "0007"
    assert {"payment", "posting"}.isdisjoint(sa.inspect(engine).get_table_names())


def test_0009_keeps_the_display_facts_and_refuses_a_downgrade_that_would_lose_them(
    engine: sa.Engine, db_url: str
) -> None:
    _study_with_participant(engine, status="started")
    with session_factory(engine)() as session:
        session.add(
            Episode(
                id="e",
                participant_id="p",
                study_id="s",
                trial_index=0,
                map_name="tiny",
                goal=0,
                condition="direct",
                practice=False,
                map_digest="d",
                final_shown_ms=1_734_000_000_500.25,
                final_rtt_ms=150.5,
            )
        )
        session.flush()
        session.add(
            Step(
                episode_id="e",
                seq=1,
                t=1,
                state_before=0,
                key=1,
                effect=0,
                state_input=1,
                action=1,
                state_after=2,
                belief=[1.0],
                cost=1.0,
                time=1.0,
                decision_us=3.0,
                seen=-1,
                queued=2,
                prev_shown_ms=1_734_000_000_123.5,
                prev_rtt_ms=151.25,
            )
        )
        session.add(Keydown(episode_id="e", n=0, key=1, repeat=False, outcome="sent", seen=-1))
        session.commit()
    with engine.connect() as conn:
        row = conn.execute(
            sa.text("SELECT seen, queued, prev_shown_ms, prev_rtt_ms FROM step")
        ).one()
        assert tuple(row) == (-1, 2, 1_734_000_000_123.5, 151.25)
        assert conn.execute(sa.text("SELECT seen FROM keydown")).scalar() == -1
        final = conn.execute(sa.text("SELECT final_shown_ms, final_rtt_ms FROM episode")).one()
        assert tuple(final) == (1_734_000_000_500.25, 150.5)
    with pytest.raises(
        RuntimeError,
        match="cannot downgrade below 0009: 1 steps, 1 keydowns and 1 episodes hold display",
    ):
        downgrade(db_url, "0008")
    # 0010 (nothing to keep here) may have gone down before 0009 refused (SQLite)
    assert current_revision(db_url) in ("0009", HEAD)
    with engine.begin() as conn:
        conn.execute(sa.text("UPDATE step SET seen = NULL, queued = NULL"))
        conn.execute(sa.text("UPDATE step SET prev_shown_ms = NULL, prev_rtt_ms = NULL"))
        conn.execute(sa.text("UPDATE keydown SET seen = NULL"))
        conn.execute(sa.text("UPDATE episode SET final_shown_ms = NULL, final_rtt_ms = NULL"))
    downgrade(db_url, "0008")
    assert current_revision(db_url) == "0008"
    columns = {c["name"] for c in sa.inspect(engine).get_columns("step")}
    assert columns.isdisjoint({"seen", "queued", "prev_shown_ms", "prev_rtt_ms"})
    assert "seen" not in {c["name"] for c in sa.inspect(engine).get_columns("keydown")}
    # the rows themselves stay
    with engine.connect() as conn:
        assert conn.execute(sa.text("SELECT count(*) FROM step")).scalar() == 1
    upgrade(db_url)
    assert current_revision(db_url) == HEAD


def test_0010_records_the_typed_ahead_policy_and_refuses_to_lose_it(
    engine: sa.Engine, db_url: str
) -> None:
    _study_with_participant(engine, status="started")
    with session_factory(engine)() as session:
        for i, policy in enumerate(("price", "apply", None)):
            session.add(
                Episode(
                    id=f"e{i}",
                    participant_id="p",
                    study_id="s",
                    trial_index=i,
                    map_name="tiny",
                    goal=0,
                    condition="timeopt",
                    practice=False,
                    map_digest="d",
                    typed_ahead=policy,
                    reaction_ms=None if policy is None else 250.0,
                )
            )
        session.commit()
    with engine.connect() as conn:
        rows = conn.execute(
            sa.text("SELECT typed_ahead, reaction_ms FROM episode ORDER BY id")
        ).all()
        assert [tuple(r) for r in rows] == [("price", 250.0), ("apply", 250.0), (None, None)]
    with pytest.raises(RuntimeError, match="cannot downgrade below 0010: 1 episodes"):
        downgrade(db_url, "0009")
    # PostgreSQL rolls the whole downgrade back; on SQLite 0011's step came down first.
    assert current_revision(db_url) == (HEAD if db_url.startswith("postgresql") else "0010")
    with engine.begin() as conn:
        conn.execute(sa.text("UPDATE episode SET typed_ahead = 'apply' WHERE id = 'e0'"))
    downgrade(db_url, "0009")
    assert current_revision(db_url) == "0009"
    cols = {c["name"] for c in sa.inspect(engine).get_columns("episode")}
    assert {"typed_ahead", "reaction_ms"}.isdisjoint(cols)


def test_0012_records_planned_steps_and_refuses_to_lose_them(
    engine: sa.Engine, db_url: str
) -> None:
    _study_with_participant(engine, status="started")
    with session_factory(engine)() as session:
        for i, planned in enumerate((True, False, None)):
            session.add(
                Episode(
                    id=f"e{i}",
                    participant_id="p",
                    study_id="s",
                    trial_index=i,
                    map_name="tiny",
                    goal=0,
                    condition="timeopt",
                    practice=False,
                    map_digest="d",
                    planned_steps=planned,
                )
            )
        session.commit()
    with engine.connect() as conn:
        rows = conn.execute(sa.text("SELECT planned_steps FROM episode ORDER BY id")).all()
        assert [r[0] for r in rows] in ([True, False, None], [1, 0, None])
    with pytest.raises(RuntimeError, match="cannot downgrade below 0012: 1 episodes"):
        downgrade(db_url, "0011")
    # 0013 (nothing to keep here) may have gone down before 0012 refused (SQLite)
    assert current_revision(db_url) in ("0012", HEAD)
    with engine.begin() as conn:
        conn.execute(sa.text("UPDATE episode SET planned_steps = NULL WHERE id = 'e0'"))
    downgrade(db_url, "0011")
    assert current_revision(db_url) == "0011"
    assert "planned_steps" not in {c["name"] for c in sa.inspect(engine).get_columns("episode")}
    upgrade(db_url)
    assert current_revision(db_url) == HEAD


def test_0013_keeps_a_display_told_late_and_refuses_to_lose_it(
    engine: sa.Engine, db_url: str
) -> None:
    with session_factory(engine)() as session:
        episode = _add_episode(session)
        late = _step(episode, 1)
        late.prev_shown_late_ms = 1_734_000_000_321.5
        late.prev_rtt_late_ms = 152.0
        session.add(late)
        session.commit()
    with engine.connect() as conn:
        row = conn.execute(sa.text("SELECT prev_shown_late_ms, prev_rtt_late_ms FROM step")).one()
        assert tuple(row) == (1_734_000_000_321.5, 152.0)
    with pytest.raises(RuntimeError, match="cannot downgrade below 0013: 1 steps"):
        downgrade(db_url, "0012")
    assert current_revision(db_url) == HEAD
    with engine.begin() as conn:
        conn.execute(sa.text("UPDATE step SET prev_shown_late_ms = NULL"))
    downgrade(db_url, "0012")
    assert current_revision(db_url) == "0012"
    columns = {c["name"] for c in sa.inspect(engine).get_columns("step")}
    assert columns.isdisjoint({"prev_shown_late_ms", "prev_rtt_late_ms"})
    with engine.connect() as conn:
        assert conn.execute(sa.text("SELECT count(*) FROM step")).scalar() == 1
    upgrade(db_url)
    assert current_revision(db_url) == HEAD
