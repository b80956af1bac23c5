"""SQLAlchemy models of the study database: one table per noun, names singular.

Every schema change goes through a migration in ``migrations/versions``; a test
(``tests/study/test_migrations.py``) fails when models and migrations disagree.
Queries do not live here: they belong in the repository module.

Conventions: primary keys ``id``, foreign keys ``<table>_id``, timestamps ``*_at``
(timezone-aware UTC on both backends, see :class:`UTCDateTime`). Random string ids
(participant, episode) are unguessable, because they appear in URLs and tokens.
"""

from __future__ import annotations

import secrets
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    CheckConstraint,
    DateTime,
    Dialect,
    Float,
    ForeignKey,
    ForeignKeyConstraint,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

# Stable constraint names, so migrations can drop and alter them by name (and SQLite's
# batch mode, which rebuilds tables, can find them).
NAMING_CONVENTION = {
    "pk": "pk_%(table_name)s",
    "fk": "fk_%(table_name)s_%(column_0_N_name)s_%(referred_table_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
}

PLATFORMS = ("mturk", "prolific", "local", "bot")
PARTICIPANT_STATUSES = (
    "allocated",
    "consented",
    "started",
    "completed",
    "submitted",
    "returned",
    "abandoned",
    "approved",
    "rejected",
    "bonused",
)
# ``restarted``: replaced by a new attempt after a reload (refresh_policy restart_trial);
# ``excluded``: the participant was excluded by a reload during it (refresh_policy exclude).
EPISODE_OUTCOMES = ("running", "reached", "step_limit", "restarted", "abandoned", "excluded")
# ``prior``: p_me alone (theta = 0), fit on direct teleoperation; ``learned``: p_kl, the
# prior tilted by a fitted theta (the retraining job).
MODEL_KINDS = ("prior", "learned")
# ``accepted``: may serve (the newest accepted version of a kind is the active one);
# ``rejected``: the trainer's acceptance rule refused it (kept, with its reason, to audit).
MODEL_STATUSES = ("accepted", "rejected")
# Why a trainer run started, and how it ended (docs/trainer.md).
TRAINER_TRIGGERS = ("episodes", "minutes", "manual")
TRAINER_RUN_STATUSES = ("requested", "running", "accepted", "rejected", "failed", "skipped")
TOKEN_SCOPES = ("read", "write")
EVENT_KINDS = (
    "focus",
    "blur",
    "reload",
    "resize",
    "disconnect",
    "reconnect",
    "visibility",
    "error",
    "restart",
    "exclude",
    "superseded",
)

# MTurk's WorkerId, AssignmentId and HITId are at most 64 characters, Prolific's ids 24.
# PostgreSQL enforces the length and SQLite does not: validate lengths at the edge.
EXTERNAL_ID = String(64)
# Row ids of the BigInteger tables: SQLite only autoincrements an INTEGER PRIMARY KEY.
BIG_ID = BigInteger().with_variant(Integer(), "sqlite")


def utcnow() -> datetime:
    """The current time, timezone-aware, in UTC."""
    return datetime.now(UTC)


def new_id() -> str:
    """A random, unguessable, URL-safe id (16 bytes, 22 characters)."""
    return secrets.token_urlsafe(16)


def _in(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


class UTCDateTime(TypeDecorator[datetime]):
    """``DateTime(timezone=True)`` that always hands back aware UTC datetimes.

    PostgreSQL stores ``timestamptz``; SQLite has no time zones, so values are stored
    as UTC and tagged UTC on the way out. Naive datetimes are refused: they are bugs.
    """

    impl = DateTime
    cache_ok = True

    def __init__(self) -> None:
        super().__init__(timezone=True)

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"naive datetime {value!r}: use server.study.models.utcnow()")
        return value.astimezone(UTC)

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=UTC)
        return value.astimezone(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)


class Study(Base):
    """One study: its slug and the validated study file it was started with."""

    __tablename__ = "study"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    name: Mapped[str] = mapped_column(String(255))
    config: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class Participant(Base):
    """One worker in one study, through the status lifecycle.

    ``allocated -> consented -> started -> completed -> submitted``, or ``returned`` /
    ``abandoned`` on the way; then ``approved`` / ``rejected`` / ``bonused`` by the
    researcher. ``condition`` stays NULL until counterbalancing assigns one.
    """

    __tablename__ = "participant"
    __table_args__ = (
        UniqueConstraint("study_id", "worker_id"),
        CheckConstraint(_in("status", PARTICIPANT_STATUSES), name="status"),
        CheckConstraint(_in("platform", PLATFORMS), name="platform"),
        # Repeat-worker checks look a worker up across studies.
        Index(None, "worker_id"),
    )

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    study_id: Mapped[str] = mapped_column(ForeignKey("study.id"))
    platform: Mapped[str] = mapped_column(String(16))
    worker_id: Mapped[str] = mapped_column(EXTERNAL_ID)
    assignment_id: Mapped[str] = mapped_column(EXTERNAL_ID)
    hit_id: Mapped[str | None] = mapped_column(EXTERNAL_ID)
    external_session_id: Mapped[str | None] = mapped_column(EXTERNAL_ID)  # Prolific SESSION_ID
    condition: Mapped[str | None] = mapped_column(String(64))
    status: Mapped[str] = mapped_column(String(16), default="allocated")
    token_hash: Mapped[str | None] = mapped_column(String(128))
    # The id of the participant's live game socket: keys from any other are refused (4409).
    live_socket: Mapped[str | None] = mapped_column(String(32))
    # How many times a game socket claimed the participant (each hello): numbers claims.
    socket_claims: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow, onupdate=utcnow)
    consented_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    completed_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    submitted_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class ModelVersion(Base):
    """A fitted user model of one study; version 0 is the prior.

    The key is (study_id, version): each study numbers its own versions from 0.
    """

    __tablename__ = "model_version"
    __table_args__ = (
        CheckConstraint(_in("kind", MODEL_KINDS), name="kind"),
        CheckConstraint(_in("status", MODEL_STATUSES), name="status"),
    )

    study_id: Mapped[str] = mapped_column(ForeignKey("study.id"), primary_key=True)
    version: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    kind: Mapped[str] = mapped_column(String(16), default="prior", server_default="prior")
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    features: Mapped[list[str]] = mapped_column(JSON)  # feature names, in theta's order
    memory: Mapped[int] = mapped_column(Integer)
    theta: Mapped[list[float]] = mapped_column(JSON)  # theta[k] weights features[k]
    lambda_: Mapped[float] = mapped_column("lambda_reg", Float)
    prior: Mapped[dict[str, float]] = mapped_column(JSON)  # beta, w_time, w_input
    n_steps: Mapped[int] = mapped_column(Integer)  # training steps the fit saw
    heldout_nll: Mapped[float | None] = mapped_column(Float)
    note: Mapped[str | None] = mapped_column(Text)
    # --- the trainer's audit trail (migration 0003; NULL for versions made before it) ---
    status: Mapped[str] = mapped_column(String(16), default="accepted", server_default="accepted")
    reason: Mapped[str | None] = mapped_column(Text)  # why accepted or rejected
    parent_version: Mapped[int | None] = mapped_column(Integer)  # the active one at the fit
    dagger_round: Mapped[int | None] = mapped_column(Integer)  # the round it starts
    n_episodes: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    train_nll: Mapped[float | None] = mapped_column(Float)
    heldout_nll_active: Mapped[float | None] = mapped_column(Float)
    heldout_steps: Mapped[int | None] = mapped_column(Integer)
    fit_seconds: Mapped[float | None] = mapped_column(Float)
    code_version: Mapped[str | None] = mapped_column(String(64))
    metrics: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    activated_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class Episode(Base):
    """One trial (or practice round) of one participant on one map."""

    __tablename__ = "episode"
    __table_args__ = (
        UniqueConstraint("participant_id", "trial_index", "attempt"),
        CheckConstraint(_in("outcome", EPISODE_OUTCOMES), name="outcome"),
        # The model that assisted must be one of this study's versions.
        ForeignKeyConstraint(
            ["study_id", "model_version"], ["model_version.study_id", "model_version.version"]
        ),
        Index(None, "study_id"),
    )

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    participant_id: Mapped[str] = mapped_column(ForeignKey("participant.id", ondelete="CASCADE"))
    study_id: Mapped[str] = mapped_column(ForeignKey("study.id"))
    trial_index: Mapped[int] = mapped_column(Integer)  # 0-based, practice rounds included
    # 0, then 1, 2, ... for each restart of the trial after a reload (restart_trial)
    attempt: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    practice: Mapped[bool] = mapped_column(Boolean, default=False)
    condition: Mapped[str] = mapped_column(String(64))
    map_name: Mapped[str] = mapped_column(String(128))
    map_digest: Mapped[str] = mapped_column(String(64))
    goal: Mapped[int] = mapped_column(Integer)  # index of the true goal
    model_version: Mapped[int | None] = mapped_column(Integer)  # NULL: no model consulted
    started_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    outcome: Mapped[str] = mapped_column(String(16), default="running")
    n_steps: Mapped[int] = mapped_column(Integer, default=0)
    user_cost: Mapped[float] = mapped_column(Float, default=0.0)
    total_time: Mapped[float] = mapped_column(Float, default=0.0)
    n_inputs: Mapped[int] = mapped_column(Integer, default=0)
    n_switches: Mapped[int] = mapped_column(Integer, default=0)
    n_fights: Mapped[int] = mapped_column(Integer, default=0)


class Step(Base):
    """One applied keypress. (episode_id, seq) is unique, so a re-sent key is a no-op."""

    __tablename__ = "step"
    __table_args__ = (UniqueConstraint("episode_id", "seq"),)

    id: Mapped[int] = mapped_column(BIG_ID, primary_key=True, autoincrement=True)
    episode_id: Mapped[str] = mapped_column(ForeignKey("episode.id", ondelete="CASCADE"))
    seq: Mapped[int] = mapped_column(Integer)  # the client's sequence number
    t: Mapped[int] = mapped_column(Integer)  # engine time step
    state_before: Mapped[int] = mapped_column(Integer)
    key: Mapped[int] = mapped_column(Integer)
    effect: Mapped[int] = mapped_column(Integer)  # the key's direct effect
    state_input: Mapped[int] = mapped_column(Integer)  # state after the user's input alone
    action: Mapped[int] = mapped_column(Integer)  # the robot's action
    state_after: Mapped[int] = mapped_column(Integer)
    belief: Mapped[list[float]] = mapped_column(JSON)  # belief[g] over the candidate goals
    # Expected costs the assistant compared; NULL when the condition consults no model.
    q_keep: Mapped[float | None] = mapped_column(Float)
    q_switch: Mapped[float | None] = mapped_column(Float)
    cost: Mapped[float] = mapped_column(Float)
    time: Mapped[float] = mapped_column(Float)
    decision_us: Mapped[float] = mapped_column(Float)  # server decision time, microseconds
    client_time_ms: Mapped[float | None] = mapped_column(Float)  # the client's clock
    received_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class Event(Base):
    """Something the page reported or the server saw: focus, reload, disconnect, ..."""

    __tablename__ = "event"
    __table_args__ = (
        CheckConstraint(_in("kind", EVENT_KINDS), name="kind"),
        Index(None, "participant_id"),
        Index(None, "episode_id"),
    )

    id: Mapped[int] = mapped_column(BIG_ID, primary_key=True, autoincrement=True)
    participant_id: Mapped[str] = mapped_column(ForeignKey("participant.id", ondelete="CASCADE"))
    episode_id: Mapped[str | None] = mapped_column(ForeignKey("episode.id", ondelete="CASCADE"))
    kind: Mapped[str] = mapped_column(String(16))
    payload: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    client_time_ms: Mapped[float | None] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class SurveyAnswer(Base):
    """One answer to one survey item; a participant answers each item once."""

    __tablename__ = "survey_answer"
    __table_args__ = (UniqueConstraint("participant_id", "item"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    participant_id: Mapped[str] = mapped_column(ForeignKey("participant.id", ondelete="CASCADE"))
    item: Mapped[str] = mapped_column(String(64))
    value: Mapped[str] = mapped_column(Text)  # Likert answers as their number, free text as is
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class TrainerRun(Base):
    """One attempt of the trainer at a DAgger iteration (docs/trainer.md): requested,
    running, then accepted / rejected (a version was stored), failed or skipped."""

    __tablename__ = "trainer_run"
    __table_args__ = (
        CheckConstraint(_in("trigger", TRAINER_TRIGGERS), name="trigger"),
        CheckConstraint(_in("status", TRAINER_RUN_STATUSES), name="status"),
        Index(None, "study_id", "status"),
    )

    id: Mapped[int] = mapped_column(BIG_ID, primary_key=True, autoincrement=True)
    study_id: Mapped[str] = mapped_column(ForeignKey("study.id"))
    trigger: Mapped[str] = mapped_column(String(16))
    status: Mapped[str] = mapped_column(String(16), default="requested")
    requested_by: Mapped[str | None] = mapped_column(String(128))
    holder: Mapped[str | None] = mapped_column(String(128))  # host:pid of the trainer
    requested_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    model_version: Mapped[int | None] = mapped_column(Integer)  # the learned version stored
    prior_version: Mapped[int | None] = mapped_column(Integer)  # the prior version stored
    n_steps: Mapped[int | None] = mapped_column(Integer)
    n_episodes: Mapped[int | None] = mapped_column(Integer)
    fit_seconds: Mapped[float | None] = mapped_column(Float)
    reason: Mapped[str | None] = mapped_column(Text)
    log: Mapped[str | None] = mapped_column(Text)


class TrainerLease(Base):
    """Who may fit now: one row per study. A trainer takes it when it is free or expired
    and renews it while it fits; a killed trainer's lease frees itself at ``expires_at``."""

    __tablename__ = "trainer_lease"

    study_id: Mapped[str] = mapped_column(ForeignKey("study.id"), primary_key=True)
    holder: Mapped[str | None] = mapped_column(String(128))
    run_id: Mapped[int | None] = mapped_column(BigInteger().with_variant(Integer(), "sqlite"))
    acquired_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class ApiToken(Base):
    """A researcher's bearer token for ``/admin/api``; only its SHA-256 is stored."""

    __tablename__ = "api_token"
    __table_args__ = (CheckConstraint(_in("scope", TOKEN_SCOPES), name="scope"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(100))
    scope: Mapped[str] = mapped_column(String(8))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    prefix: Mapped[str] = mapped_column(String(16))  # the token's first characters, to tell it
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    last_used_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    revoked_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class Researcher(Base):
    """An account of the console (``assistlab admin create-user``); argon2 password hash."""

    __tablename__ = "researcher"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    username: Mapped[str] = mapped_column(String(64), unique=True)
    password_hash: Mapped[str] = mapped_column(String(255))
    scope: Mapped[str] = mapped_column(String(8), default="write", server_default="write")
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    last_login_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    disabled_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class AdminSession(Base):
    """A signed-in console session: the cookie holds a random token, the row its SHA-256
    and the CSRF token its forms must carry."""

    __tablename__ = "admin_session"

    token_hash: Mapped[str] = mapped_column(String(64), primary_key=True)
    researcher_id: Mapped[int] = mapped_column(ForeignKey("researcher.id", ondelete="CASCADE"))
    csrf_token: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    expires_at: Mapped[datetime] = mapped_column(UTCDateTime())


class LoginAttempt(Base):
    """A console sign-in attempt: failed ones are counted per username and address to
    rate-limit guessing across every app process."""

    __tablename__ = "login_attempt"
    __table_args__ = (Index(None, "username", "created_at"), Index(None, "address", "created_at"))

    id: Mapped[int] = mapped_column(BIG_ID, primary_key=True, autoincrement=True)
    username: Mapped[str] = mapped_column(String(64))
    address: Mapped[str] = mapped_column(String(64))
    succeeded: Mapped[bool] = mapped_column(Boolean)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
