"""SQLAlchemy models of the study database: one table per noun, names singular.

Every schema change goes through a migration in ``migrations/versions``; a test
(``tests/study/test_migrations.py``) fails when models and migrations disagree.
Queries do not live here: they belong in the repository module.

Every column says what it means in ``doc`` and, where it has one, its unit in
``info["unit"]`` (Python-side only: neither reaches the DDL). They are the one source of
the data dictionary: the export's codebook (``server/admin/codebook.py``) and the column
tables of ``docs/data.md`` are generated from them (a test keeps the two equal).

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
    "screened_out",
)
# ``restarted``: replaced by a new attempt after a reload (refresh_policy restart_trial);
# ``excluded``: the participant was excluded by a reload during it (refresh_policy exclude).
EPISODE_OUTCOMES = (
    "running",
    "reached",
    "step_limit",
    "restarted",
    "abandoned",
    "excluded",
    "unreplayable",
)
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
    "unreplayable",
    "comprehension",
    "idle",
)
# What the page did with a keydown (the ``keydown`` table, docs/game.md "Every keydown").
KEYDOWN_OUTCOMES = ("sent", "queued", "ignored")
KEYDOWN_REASONS = (
    "moving",  # queued: the robot is moving or the last key's answer is on its way
    "offline",  # queued: the connection is down or not answered (the key is kept)
    "queue_full",  # ignored: as many keys wait as the page queues
    "repeat",  # ignored: the keyboard's auto-repeat while a key is in flight
    "trial_over",  # ignored: the trial on screen is over (its end screen shows)
    "not_started",  # ignored: no trial on screen yet
    "paused",  # ignored: a message waits for the worker (are you still there?)
    "stopped",  # ignored: the game stopped (finished, or an error it cannot recover from)
)

# The requester side (docs/requester.md): where money is spent, and in which
# environment of the platform (MTurk's sandbox spends nothing; Prolific has only ``live``).
PAY_PLATFORMS = ("mturk", "prolific")
ENVIRONMENTS = ("sandbox", "live")
# A ledger row is written ``pending`` before the platform is asked to pay, and becomes
# ``paid`` from its answer; ``cancelled`` only by a researcher, for a row that never paid.
PAYMENT_KINDS = ("bonus",)
PAYMENT_STATUSES = ("pending", "paid", "cancelled")
# What a study posted on a platform: an MTurk HIT, the MTurk qualification that marks the
# study's workers, or a Prolific study.
POSTING_KINDS = ("hit", "qualification", "study")
POSTING_STATUSES = ("pending", "created", "expired")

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

    id: Mapped[str] = mapped_column(
        String(64), primary_key=True, doc="the study's slug (`id` in the study file)"
    )
    name: Mapped[str] = mapped_column(String(255), doc="the study's display name")
    config: Mapped[dict[str, Any]] = mapped_column(
        JSON,
        doc="the validated study file as the server loaded it, an object (docs/study-config.md)",
    )
    created_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when the study was first started"
    )


class Participant(Base):
    """One worker in one study, through the status lifecycle.

    ``allocated -> consented -> started -> completed -> submitted``, or ``returned`` /
    ``abandoned`` on the way; then ``approved`` / ``rejected`` / ``bonused`` by the
    researcher. ``condition`` stays NULL until counterbalancing assigns one.
    """

    __tablename__ = "participant"
    __table_args__ = (
        # One row per attempt: a worker who joins again under a new assignment without
        # the first attempt's resume key gets a row of its own, marked ``repeat_of``.
        UniqueConstraint("study_id", "worker_id", "assignment_id"),
        CheckConstraint(_in("status", PARTICIPANT_STATUSES), name="status"),
        CheckConstraint(_in("platform", PLATFORMS), name="platform"),
        # Repeat-worker checks look a worker up across studies.
        Index(None, "worker_id"),
    )

    id: Mapped[str] = mapped_column(
        String(32),
        primary_key=True,
        default=new_id,
        doc="random participant id (appears in the session token)",
    )
    study_id: Mapped[str] = mapped_column(ForeignKey("study.id"), doc="the study")
    platform: Mapped[str] = mapped_column(String(16), doc="`mturk`, `prolific`, `local` or `bot`")
    worker_id: Mapped[str] = mapped_column(
        EXTERNAL_ID,
        doc="MTurk `workerId` / Prolific `PROLIFIC_PID` (at most 64 characters); "
        "pseudonymised in exports",
    )
    assignment_id: Mapped[str] = mapped_column(
        EXTERNAL_ID,
        doc="MTurk `assignmentId` / Prolific `SESSION_ID`; pseudonymised in exports",
    )
    hit_id: Mapped[str | None] = mapped_column(
        EXTERNAL_ID, doc="MTurk `hitId` / Prolific `STUDY_ID`; pseudonymised in exports"
    )
    external_session_id: Mapped[str | None] = mapped_column(  # Prolific SESSION_ID
        EXTERNAL_ID, doc="Prolific `SESSION_ID`; pseudonymised in exports"
    )
    condition: Mapped[str | None] = mapped_column(
        String(64),
        doc="between-subject: the condition (`direct`, `timeopt`, `prior`, `learned`); "
        "within-subject: the order, comma-joined (`direct,timeopt,learned,prior`)",
    )
    status: Mapped[str] = mapped_column(
        String(16),
        default="allocated",
        doc="`allocated`, `consented`, `started`, `completed`, `submitted`, `returned`, "
        "`abandoned`, `approved`, `rejected`, `bonused`, `screened_out` (failed the "
        "comprehension check)",
    )
    token_hash: Mapped[str | None] = mapped_column(
        String(128),
        doc="SHA-256 of the current session token (the token itself is never stored); a "
        "newer token retires the older one; never exported",
    )
    resume_hash: Mapped[str | None] = mapped_column(
        String(64),
        doc="SHA-256 of the participant's resume key (the page keeps the key; a join again "
        "must present it, docs/participants.md); never exported",
    )
    repeat_of: Mapped[str | None] = mapped_column(
        String(32),
        doc="id of an earlier participant with the same worker id, in this study or one it "
        "excludes, that this join could not prove to be its own (a repeat worker in a new "
        "browser, or someone who typed the worker's id first); NULL for a first attempt",
    )
    completion_code: Mapped[str | None] = mapped_column(
        String(32),
        doc="the participant's own completion code, shown at the end (platforms other than "
        "MTurk and Prolific); NULL until submitted",
    )
    # The id of the participant's live game socket: keys from any other are refused (4409).
    live_socket: Mapped[str | None] = mapped_column(
        String(32),
        doc="id of the participant's live game socket; keys from any other socket are "
        "refused (close 4409, docs/protocol.md); never exported",
    )
    # How many times a game socket claimed the participant (each hello): numbers claims.
    socket_claims: Mapped[int] = mapped_column(
        Integer,
        default=0,
        server_default="0",
        doc="how many game connections claimed the participant (one per `hello` of the "
        "page: first connection, reconnects, reloads, other tabs)",
        info={"unit": "connections"},
    )
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow, doc="allocation")
    updated_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, onupdate=utcnow, doc="last change of the row"
    )
    consented_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), doc="consent given")
    started_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="first `hello` of the game"
    )
    completed_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), doc="last trial finished")
    submitted_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="survey submitted (the form went to MTurk / the code was shown)"
    )
    survey_items: Mapped[list[str] | None] = mapped_column(
        JSON,
        doc="a list: the ids of the survey items the participant was asked, in order (an "
        "item may be asked only under some conditions, docs/study-config.md); an item "
        "asked and not answered (free text is optional) has no `survey_answer` row; NULL "
        "until the survey is answered",
    )


class ModelVersion(Base):
    """A fitted user model of one study; version 0 is the prior.

    The key is (study_id, version): each study numbers its own versions from 0.
    """

    __tablename__ = "model_version"
    __table_args__ = (
        CheckConstraint(_in("kind", MODEL_KINDS), name="kind"),
        CheckConstraint(_in("status", MODEL_STATUSES), name="status"),
    )

    study_id: Mapped[str] = mapped_column(ForeignKey("study.id"), primary_key=True, doc="the study")
    version: Mapped[int] = mapped_column(
        Integer, primary_key=True, autoincrement=False, doc="0, 1, 2, ... per study"
    )
    kind: Mapped[str] = mapped_column(
        String(16),
        default="prior",
        server_default="prior",
        doc="`prior`: p_me alone (theta = 0), version 0 or a refit on direct data "
        "(`assistlab models fit-prior`); `learned`: p_kl, the prior tilted by a fitted theta",
    )
    created_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when the version was stored"
    )
    features: Mapped[list[str]] = mapped_column(  # feature names, in theta's order
        JSON,
        doc="a list: the feature names, in the order of `theta` (docs/engine.md): the "
        "study file's `features`, expanded, as version 0 recorded them when the study first "
        "started; every later version has version 0's (docs/study-config.md)",
    )
    memory: Mapped[int] = mapped_column(
        Integer, doc="how many past steps the features see (k)", info={"unit": "steps"}
    )
    theta: Mapped[list[float]] = mapped_column(  # theta[k] weights features[k]
        JSON, doc="a list: the learned weights; `theta[k]` weights `features[k]`"
    )
    lambda_: Mapped[float] = mapped_column(
        "lambda_reg", Float, doc="the regularisation the fit chose (ALGORITHMS.md section 5)"
    )
    prior: Mapped[dict[str, float]] = mapped_column(  # beta, w_time, w_input
        JSON, doc="an object: the prior's `beta`, `w_time`, `w_input`"
    )
    n_steps: Mapped[int] = mapped_column(  # training steps the fit saw
        Integer, doc="training steps the fit saw (0 for version 0)", info={"unit": "steps"}
    )
    heldout_nll: Mapped[float | None] = mapped_column(
        Float,
        doc="held-out negative log-likelihood per step of the fit",
        info={"unit": "nats per step"},
    )
    note: Mapped[str | None] = mapped_column(Text, doc="free text (how the version was made)")
    # --- the trainer's audit trail (migration 0003; NULL for versions made before it) ---
    status: Mapped[str] = mapped_column(
        String(16),
        default="accepted",
        server_default="accepted",
        doc="`accepted` (may serve: the newest accepted version of a kind is the active "
        "one) or `rejected` (the trainer's acceptance rule refused it; kept to audit)",
    )
    reason: Mapped[str | None] = mapped_column(  # why accepted or rejected
        Text, doc="why the trainer accepted or rejected it (the rule and the two NLLs)"
    )
    parent_version: Mapped[int | None] = mapped_column(  # the active one at the fit
        Integer, doc="the version that was active for the condition when this one was fit"
    )
    dagger_round: Mapped[int | None] = mapped_column(  # the round it starts
        Integer,
        doc="the DAgger round this version starts (1, 2, ... for accepted learned "
        "versions; 0 for priors, version 0 included; NULL when rejected)",
    )
    n_episodes: Mapped[int] = mapped_column(
        Integer,
        default=0,
        server_default="0",
        doc="training episodes the fit saw",
        info={"unit": "episodes"},
    )
    train_nll: Mapped[float | None] = mapped_column(
        Float,
        doc="mean negative log-likelihood per step on the training steps",
        info={"unit": "nats per step"},
    )
    heldout_nll_active: Mapped[float | None] = mapped_column(
        Float,
        doc="NLL per step of the newest round's steps under the version active at the "
        "fit; `heldout_nll` is the same steps under this version, held out by "
        "participant folds. The newest round: the learned episodes that ended after the "
        "active version's fit began to read (`trainer_run.data_read_at`), which it never "
        "saw; before the first learned version, all of them",
        info={"unit": "nats per step"},
    )
    heldout_steps: Mapped[int | None] = mapped_column(
        Integer,
        doc="steps of the newest round both NLLs were computed on",
        info={"unit": "steps"},
    )
    fit_seconds: Mapped[float | None] = mapped_column(
        Float,
        doc="wall-clock time of the fit (reading the data excluded)",
        info={"unit": "seconds"},
    )
    code_version: Mapped[str | None] = mapped_column(
        String(64), doc="the assistlab version (and git commit, when known) that made it"
    )
    metrics: Mapped[dict[str, Any] | None] = mapped_column(
        JSON,
        doc="an object: the fit's details (held-out NLL per lambda, rows, steps per map, "
        "the prior refit)",
    )
    activated_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(),
        doc="when it was stored as accepted, the same instant as `created_at` (the "
        "hot-swap delay starts here); NULL when rejected",
    )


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

    id: Mapped[str] = mapped_column(
        String(32), primary_key=True, default=new_id, doc="random episode id"
    )
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participant.id", ondelete="CASCADE"), doc="the participant"
    )
    study_id: Mapped[str] = mapped_column(ForeignKey("study.id"), doc="the study")
    trial_index: Mapped[int] = mapped_column(  # 0-based, practice rounds included
        Integer, doc="0-based position in the participant's plan, practice rounds included"
    )
    # 0, then 1, 2, ... for each restart of the trial after a reload (restart_trial)
    attempt: Mapped[int] = mapped_column(
        Integer,
        default=0,
        server_default="0",
        doc='0; 1, 2, ... for each restart after a reload (`refresh_policy = "restart_trial"`)',
    )
    practice: Mapped[bool] = mapped_column(
        Boolean, default=False, doc="a practice round (always in `direct`)"
    )
    condition: Mapped[str] = mapped_column(
        String(64), doc="`direct`, `timeopt`, `prior` or `learned`"
    )
    map_name: Mapped[str] = mapped_column(String(128), doc="the map (docs/maps.md)")
    map_digest: Mapped[str] = mapped_column(
        String(64),
        doc="SHA-256 of the map's layout (cells, start, mode, goals), so a changed map "
        "file is detectable",
    )
    goal: Mapped[int] = mapped_column(  # index of the true goal
        Integer, doc="the participant's true goal (index into the map's goals)"
    )
    model_version: Mapped[int | None] = mapped_column(  # NULL: no model consulted
        Integer,
        doc="the `model_version.version` the assistant and the goal belief used",
    )
    started_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="the episode was created (the trial was shown)"
    )
    ended_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="the trial ended (NULL while `running`)"
    )
    outcome: Mapped[str] = mapped_column(
        String(16),
        default="running",
        doc="`running`; `reached` (the goal); `step_limit` (`max_steps` keys without "
        "reaching it); `restarted` (replaced by a newer attempt after a reload); "
        "`excluded` (the participant was excluded by a reload during it); `abandoned` "
        "(left unfinished); `unreplayable` (its stored keys no longer replayed after a "
        "change to the engine or a map, so it was ended)",
    )
    n_steps: Mapped[int] = mapped_column(
        Integer, default=0, doc="stored steps (keys) of the episode", info={"unit": "keys"}
    )
    user_cost: Mapped[float] = mapped_column(
        Float,
        default=0.0,
        doc="the sum of `step.cost`: the cost the paper's figures compare",
        info={"unit": "cost units"},
    )
    total_time: Mapped[float] = mapped_column(
        Float, default=0.0, doc="the sum of `step.time`", info={"unit": "time units"}
    )
    n_inputs: Mapped[int] = mapped_column(
        Integer, default=0, doc="the user's keys (equal to `n_steps`)", info={"unit": "keys"}
    )
    n_switches: Mapped[int] = mapped_column(
        Integer,
        default=0,
        doc="automatic switches (`action = switch`)",
        info={"unit": "switches"},
    )
    n_fights: Mapped[int] = mapped_column(
        Integer,
        default=0,
        doc="keys that undid an automatic switch right after it (docs/engine.md)",
        info={"unit": "keys"},
    )


class Step(Base):
    """One applied keypress. (episode_id, seq) is unique, so a re-sent key is a no-op."""

    __tablename__ = "step"
    __table_args__ = (UniqueConstraint("episode_id", "seq"),)

    id: Mapped[int] = mapped_column(
        BIG_ID, primary_key=True, autoincrement=True, doc="row id (insertion order)"
    )
    episode_id: Mapped[str] = mapped_column(
        ForeignKey("episode.id", ondelete="CASCADE"), doc="the episode"
    )
    seq: Mapped[int] = mapped_column(  # the client's sequence number
        Integer, doc="the client's sequence number of the key, 0, 1, 2, ... per episode"
    )
    t: Mapped[int] = mapped_column(  # engine time step
        Integer, doc="the engine's time step (equal to `seq`)", info={"unit": "steps"}
    )
    state_before: Mapped[int] = mapped_column(Integer, doc="the state before the key")
    key: Mapped[int] = mapped_column(
        Integer, doc="the key (0 left, 1 right, 2 up, 3 down, 4 rotate)"
    )
    effect: Mapped[int] = mapped_column(  # the key's direct effect
        Integer, doc="the key's direct effect (0 moved, 1 wrong_axis, 2 blocked, 3 rotated)"
    )
    state_input: Mapped[int] = mapped_column(  # state after the user's input alone
        Integer, doc="the state after the key alone"
    )
    action: Mapped[int] = mapped_column(  # the robot's action
        Integer, doc="the assistant's action after the key (0 keep, 1 switch)"
    )
    state_after: Mapped[int] = mapped_column(
        Integer, doc="the state after the action: the next step's `state_before`"
    )
    belief: Mapped[list[float]] = mapped_column(  # belief[g] over the candidate goals
        JSON,
        doc="a list: the belief over the goals after this key, `belief[g]`, summing to 1 "
        "(stored clipped at 0.99)",
        info={"unit": "probability"},
    )
    # Expected costs the assistant compared; NULL when the condition consults no model.
    q_keep: Mapped[float | None] = mapped_column(
        Float,
        doc="the belief-weighted expected cost to go of keeping the mode, as the assistant "
        "compared it; NULL under `direct` and on the key that reached the goal",
        info={"unit": "cost units"},
    )
    q_switch: Mapped[float | None] = mapped_column(
        Float, doc="the same for switching", info={"unit": "cost units"}
    )
    cost: Mapped[float] = mapped_column(
        Float,
        doc="the key's cost, including an automatic switch's",
        info={"unit": "cost units"},
    )
    time: Mapped[float] = mapped_column(
        Float,
        doc="the key's duration, including an automatic switch's",
        info={"unit": "time units"},
    )
    decision_us: Mapped[float] = mapped_column(  # server decision time, microseconds
        Float,
        doc="server time for the engine to apply the key and decide",
        info={"unit": "microseconds"},
    )
    client_time_ms: Mapped[float | None] = mapped_column(  # the client's clock
        Float,
        doc="the page's clock when the key was pressed (`Date.now()`)",
        info={"unit": "milliseconds since 1970, worker's clock"},
    )
    press: Mapped[int | None] = mapped_column(
        Integer,
        doc="the `n` of the keydown (table `keydown`, same episode) that this key is: "
        "NULL from a client that keeps no input log (the bundled bots)",
    )
    received_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when the server stored the key"
    )


class Keydown(Base):
    """Every game key the worker pressed, as the page saw it: sent, queued or ignored."""

    __tablename__ = "keydown"
    __table_args__ = (
        UniqueConstraint("episode_id", "n"),
        CheckConstraint(_in("outcome", KEYDOWN_OUTCOMES), name="outcome"),
        CheckConstraint(f"reason IS NULL OR {_in('reason', KEYDOWN_REASONS)}", name="reason"),
    )

    id: Mapped[int] = mapped_column(
        BIG_ID, primary_key=True, autoincrement=True, doc="row id (insertion order)"
    )
    episode_id: Mapped[str] = mapped_column(
        ForeignKey("episode.id", ondelete="CASCADE"),
        doc="the episode on screen when the key went down",
    )
    n: Mapped[int] = mapped_column(
        Integer,
        doc="the keydown's number in its episode, 0, 1, 2, ... (a step's `press` names it)",
    )
    key: Mapped[int] = mapped_column(
        Integer, doc="the key (0 left, 1 right, 2 up, 3 down, 4 rotate), as in `step.key`"
    )
    repeat: Mapped[bool] = mapped_column(
        Boolean, doc="the keyboard's auto-repeat of a held key (`KeyboardEvent.repeat`)"
    )
    outcome: Mapped[str] = mapped_column(
        String(8),
        doc="`sent` (went to the server at once), `queued` (waited for the robot or the "
        "connection, then went out unless the trial ended first) or `ignored` (never sent)",
    )
    reason: Mapped[str | None] = mapped_column(
        String(16),
        doc="why it was queued or ignored: `moving`, `offline` (queued); `queue_full`, "
        "`repeat`, `trial_over`, `not_started`, `paused`, `stopped` (ignored); NULL when sent",
    )
    client_time_ms: Mapped[float | None] = mapped_column(
        Float,
        doc="the page's clock when the key went down (`Date.now()`)",
        info={"unit": "milliseconds since 1970, worker's clock"},
    )
    received_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when the server stored it"
    )


class Event(Base):
    """Something the page reported or the server saw: focus, reload, disconnect, ..."""

    __tablename__ = "event"
    __table_args__ = (
        CheckConstraint(_in("kind", EVENT_KINDS), name="kind"),
        Index(None, "participant_id"),
        Index(None, "episode_id"),
    )

    id: Mapped[int] = mapped_column(
        BIG_ID, primary_key=True, autoincrement=True, doc="row id (insertion order)"
    )
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participant.id", ondelete="CASCADE"), doc="the participant"
    )
    episode_id: Mapped[str | None] = mapped_column(
        ForeignKey("episode.id", ondelete="CASCADE"), doc="the episode being played, if any"
    )
    kind: Mapped[str] = mapped_column(
        String(16),
        doc="from the page: `focus`, `blur`, `visibility`, `resize`, `reload`, `error`; from "
        "the server: `disconnect`, `reconnect`, `restart`, `exclude`, `superseded`, "
        "`unreplayable`; `comprehension`, `idle` (from the page, with the study's "
        "attention options) "
        "(docs/data.md says what each means and what its payload holds)",
    )
    payload: Mapped[dict[str, Any]] = mapped_column(
        JSON, default=dict, doc="an object: details, by kind"
    )
    client_time_ms: Mapped[float | None] = mapped_column(
        Float,
        doc="the page's clock (page events only)",
        info={"unit": "milliseconds since 1970, worker's clock"},
    )
    created_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when the server stored it"
    )


class SurveyAnswer(Base):
    """One answer to one survey item; a participant answers each item once."""

    __tablename__ = "survey_answer"
    __table_args__ = (UniqueConstraint("participant_id", "item"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True, doc="row id")
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participant.id", ondelete="CASCADE"), doc="the participant"
    )
    item: Mapped[str] = mapped_column(
        String(64), doc="the survey item's `id` (docs/study-config.md)"
    )
    value: Mapped[str] = mapped_column(  # Likert answers as their number, free text as is
        Text, doc='a Likert answer as its number (`"1"` .. `"7"`), free text as written'
    )
    created_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when it was stored"
    )


class TrainerRun(Base):
    """One attempt of the trainer at a DAgger iteration (docs/trainer.md): requested,
    running, then accepted / rejected (a version was stored), failed or skipped."""

    __tablename__ = "trainer_run"
    __table_args__ = (
        CheckConstraint(_in("trigger", TRAINER_TRIGGERS), name="trigger"),
        CheckConstraint(_in("status", TRAINER_RUN_STATUSES), name="status"),
        Index(None, "study_id", "status"),
    )

    id: Mapped[int] = mapped_column(BIG_ID, primary_key=True, autoincrement=True, doc="row id")
    study_id: Mapped[str] = mapped_column(ForeignKey("study.id"), doc="the study")
    trigger: Mapped[str] = mapped_column(
        String(16),
        doc="`episodes` (`every_episodes` were reached), `minutes` (`every_minutes` "
        "passed), `manual` (`POST /admin/api/train` or the console)",
    )
    status: Mapped[str] = mapped_column(
        String(16),
        default="requested",
        doc="`requested` (a manual request waiting), `running`, `accepted`, `rejected` (a "
        "version was stored either way), `failed` (an error or a trainer that died: see "
        "`reason`), `skipped` (too little data)",
    )
    requested_by: Mapped[str | None] = mapped_column(
        String(128), doc="the token or researcher that asked (manual runs)"
    )
    holder: Mapped[str | None] = mapped_column(  # host:pid of the trainer
        String(128), doc="`host:pid` of the trainer process that ran it"
    )
    requested_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when it was asked for (or became due)"
    )
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), doc="when the fit started")
    data_read_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(),
        doc="when the fit began to read its snapshot of the study: episodes that ended "
        "later are not in its data (the next fit counts and scores them as new)",
    )
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), doc="when it ended")
    model_version: Mapped[int | None] = mapped_column(  # the learned version stored
        Integer, doc="the learned version it stored"
    )
    prior_version: Mapped[int | None] = mapped_column(  # the prior version stored
        Integer, doc="the prior version it stored (when the prior was refit)"
    )
    n_steps: Mapped[int | None] = mapped_column(
        Integer, doc="learned training steps", info={"unit": "steps"}
    )
    n_episodes: Mapped[int | None] = mapped_column(
        Integer, doc="learned training episodes", info={"unit": "episodes"}
    )
    fit_seconds: Mapped[float | None] = mapped_column(
        Float, doc="wall-clock time of the fit", info={"unit": "seconds"}
    )
    reason: Mapped[str | None] = mapped_column(
        Text, doc="why it was accepted, rejected, skipped or failed"
    )
    log: Mapped[str | None] = mapped_column(Text, doc="the trainer's log lines of this run")


class TrainerLease(Base):
    """Who may fit now: one row per study. A trainer takes it when it is free or expired
    and renews it while it fits; a killed trainer's lease frees itself at ``expires_at``."""

    __tablename__ = "trainer_lease"

    study_id: Mapped[str] = mapped_column(ForeignKey("study.id"), primary_key=True, doc="the study")
    holder: Mapped[str | None] = mapped_column(
        String(128), doc="`host:pid` of the trainer holding it (NULL: free)"
    )
    run_id: Mapped[int | None] = mapped_column(
        BigInteger().with_variant(Integer(), "sqlite"), doc="the `trainer_run` it is fitting"
    )
    acquired_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), doc="when it was taken")
    expires_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="when it frees itself unless renewed"
    )


class ApiToken(Base):
    """A researcher's bearer token for ``/admin/api``; only its SHA-256 is stored."""

    __tablename__ = "api_token"
    __table_args__ = (CheckConstraint(_in("scope", TOKEN_SCOPES), name="scope"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True, doc="row id")
    name: Mapped[str] = mapped_column(String(100), doc="what the token is for")
    scope: Mapped[str] = mapped_column(String(8), doc="`read` or `write`")
    token_hash: Mapped[str] = mapped_column(String(64), unique=True, doc="SHA-256 of the token")
    prefix: Mapped[str] = mapped_column(  # the token's first characters, to tell it
        String(16), doc="the token's first characters, to tell tokens apart in listings"
    )
    created_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when it was made"
    )
    last_used_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="its last accepted request"
    )
    revoked_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="when it was revoked (NULL: valid)"
    )


class Researcher(Base):
    """An account of the console (``assistlab admin create-user``); argon2 password hash."""

    __tablename__ = "researcher"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True, doc="row id")
    username: Mapped[str] = mapped_column(String(64), unique=True, doc="sign-in name")
    password_hash: Mapped[str] = mapped_column(String(255), doc="argon2id hash of the password")
    scope: Mapped[str] = mapped_column(
        String(8),
        default="write",
        server_default="write",
        doc="`read` or `write`, as for tokens",
    )
    created_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when the account was made"
    )
    last_login_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="last successful sign-in"
    )
    disabled_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="when the account was disabled (NULL: active)"
    )


class AdminSession(Base):
    """A signed-in console session: the cookie holds a random token, the row its SHA-256
    and the CSRF token its forms must carry."""

    __tablename__ = "admin_session"

    token_hash: Mapped[str] = mapped_column(
        String(64), primary_key=True, doc="SHA-256 of the session cookie's value"
    )
    researcher_id: Mapped[int] = mapped_column(
        ForeignKey("researcher.id", ondelete="CASCADE"), doc="the researcher"
    )
    csrf_token: Mapped[str] = mapped_column(
        String(64),
        doc="the token every form and write request of the session must carry",
    )
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow, doc="sign-in")
    expires_at: Mapped[datetime] = mapped_column(UTCDateTime(), doc="when the session ends")


class LoginAttempt(Base):
    """A console sign-in attempt: failed ones are counted per username and address to
    rate-limit guessing across every app process."""

    __tablename__ = "login_attempt"
    __table_args__ = (Index(None, "username", "created_at"), Index(None, "address", "created_at"))

    id: Mapped[int] = mapped_column(BIG_ID, primary_key=True, autoincrement=True, doc="row id")
    username: Mapped[str] = mapped_column(String(64), doc="the name tried")
    address: Mapped[str] = mapped_column(String(64), doc="the client's address")
    succeeded: Mapped[bool] = mapped_column(Boolean, doc="whether it signed in")
    created_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when it was tried"
    )


class Payment(Base):
    """The payment ledger: one row per bonus, written ``pending`` with its request token
    before the platform is asked to pay, and marked ``paid`` from the answer, so a crash
    at any point is retried with the same token and nothing is paid twice
    (docs/requester.md)."""

    __tablename__ = "payment"
    __table_args__ = (
        UniqueConstraint("participant_id", "kind", "environment"),
        CheckConstraint(_in("platform", PAY_PLATFORMS), name="platform"),
        CheckConstraint(_in("environment", ENVIRONMENTS), name="environment"),
        CheckConstraint(_in("kind", PAYMENT_KINDS), name="kind"),
        CheckConstraint(_in("status", PAYMENT_STATUSES), name="status"),
        CheckConstraint("amount_cents > 0 AND fee_cents >= 0", name="amount"),
        Index(None, "study_id", "status"),
    )

    id: Mapped[int] = mapped_column(BIG_ID, primary_key=True, autoincrement=True, doc="row id")
    study_id: Mapped[str] = mapped_column(ForeignKey("study.id"), doc="the study")
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participant.id"), doc="the participant paid"
    )
    platform: Mapped[str] = mapped_column(String(16), doc="`mturk` or `prolific`")
    environment: Mapped[str] = mapped_column(
        String(8), doc="`sandbox` (MTurk's sandbox: no real money) or `live`"
    )
    kind: Mapped[str] = mapped_column(String(16), default="bonus", doc="`bonus`")
    worker_id: Mapped[str] = mapped_column(EXTERNAL_ID, doc="the platform's worker id paid")
    assignment_id: Mapped[str] = mapped_column(
        EXTERNAL_ID, doc="the assignment (MTurk) or submission (Prolific) paid for"
    )
    amount_cents: Mapped[int] = mapped_column(
        Integer, doc="what the worker gets", info={"unit": "US cents"}
    )
    fee_cents: Mapped[int] = mapped_column(
        Integer,
        doc="the platform's fee on it, as estimated when written",
        info={"unit": "US cents"},
    )
    token: Mapped[str] = mapped_column(
        String(64),
        unique=True,
        doc="the request token sent with every attempt (MTurk's UniqueRequestToken): the "
        "platform refuses a second payment under it",
    )
    status: Mapped[str] = mapped_column(
        String(16), default="pending", doc="`pending`, `paid` or `cancelled`"
    )
    attempts: Mapped[int] = mapped_column(
        Integer, default=0, doc="requests sent to the platform for it so far"
    )
    reason: Mapped[str] = mapped_column(Text, doc="the message the worker reads with it")
    rule: Mapped[dict[str, Any]] = mapped_column(
        JSON,
        doc="how the amount was computed: the `[payment]` rule's figures and the "
        "participant's scored cost",
    )
    external_id: Mapped[str | None] = mapped_column(
        EXTERNAL_ID, doc="the platform's id of the payment, where it gives one (Prolific)"
    )
    error: Mapped[str | None] = mapped_column(Text, doc="the last failed attempt's error")
    created_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when the row was written"
    )
    sent_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="when the last request was about to be sent"
    )
    paid_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="when the platform's answer confirmed it"
    )


class Posting(Base):
    """What a study posted on a platform: an MTurk HIT, the MTurk qualification that marks
    its workers, or a Prolific study. A HIT or Prolific study commits its rewards (and
    fees) against the spend cap; the row is written ``pending`` with its token first."""

    __tablename__ = "posting"
    __table_args__ = (
        UniqueConstraint("platform", "environment", "external_id"),
        CheckConstraint(_in("platform", PAY_PLATFORMS), name="platform"),
        CheckConstraint(_in("environment", ENVIRONMENTS), name="environment"),
        CheckConstraint(_in("kind", POSTING_KINDS), name="kind"),
        CheckConstraint(_in("status", POSTING_STATUSES), name="status"),
        Index(None, "study_id", "platform", "environment"),
    )

    id: Mapped[int] = mapped_column(BIG_ID, primary_key=True, autoincrement=True, doc="row id")
    study_id: Mapped[str] = mapped_column(ForeignKey("study.id"), doc="the study")
    platform: Mapped[str] = mapped_column(String(16), doc="`mturk` or `prolific`")
    environment: Mapped[str] = mapped_column(String(8), doc="`sandbox` or `live`")
    kind: Mapped[str] = mapped_column(
        String(16), doc="`hit`, `qualification` (MTurk) or `study` (Prolific)"
    )
    external_id: Mapped[str | None] = mapped_column(
        EXTERNAL_ID, doc="the platform's id (HITId, QualificationTypeId, Prolific study id)"
    )
    token: Mapped[str | None] = mapped_column(
        String(64), unique=True, doc="the request token of its creation"
    )
    status: Mapped[str] = mapped_column(
        String(16), default="pending", doc="`pending` (asked for), `created` or `expired`"
    )
    committed_cents: Mapped[int] = mapped_column(
        Integer,
        default=0,
        doc="rewards and fees it can cost at most (0 for a qualification)",
        info={"unit": "US cents"},
    )
    details: Mapped[dict[str, Any]] = mapped_column(
        JSON, doc="what was asked for: reward, places, title, lifetime, URL"
    )
    created_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when the row was written"
    )
    expires_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime(), doc="when the platform stops offering it"
    )
