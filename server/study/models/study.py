"""The study's own tables: the study, its participants, their episodes (trials), steps,
keydowns, events and survey answers (docs/data.md)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    Float,
    ForeignKey,
    ForeignKeyConstraint,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import Mapped, mapped_column

from .base import BIG_ID, EXTERNAL_ID, Base, UTCDateTime, in_values, new_id, utcnow

__all__ = [
    "EPISODE_OUTCOMES",
    "EVENT_KINDS",
    "KEYDOWN_OUTCOMES",
    "KEYDOWN_REASONS",
    "PARTICIPANT_STATUSES",
    "PLATFORMS",
    "Episode",
    "Event",
    "Keydown",
    "Participant",
    "Step",
    "Study",
    "SurveyAnswer",
]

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
        CheckConstraint(in_values("status", PARTICIPANT_STATUSES), name="status"),
        CheckConstraint(in_values("platform", PLATFORMS), name="platform"),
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


class Episode(Base):
    """One trial (or practice round) of one participant on one map."""

    __tablename__ = "episode"
    __table_args__ = (
        UniqueConstraint("participant_id", "trial_index", "attempt"),
        CheckConstraint(in_values("outcome", EPISODE_OUTCOMES), name="outcome"),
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
    press_base: Mapped[int] = mapped_column(
        Integer,
        default=0,
        server_default="0",
        doc="server state: the `presses` the page now playing the episode was given, the "
        "keydown number it starts from (a page that takes the episode over starts 1000 "
        "past this and every stored `keydown.n`); never exported",
    )
    press_page: Mapped[str | None] = mapped_column(
        String(64),
        doc="server state: the id of the page now playing the episode (random, made by the "
        "page when it loads; NULL until a page is given the episode); never exported",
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
    # The last step has no next key to carry its display facts: the input log does.
    final_shown_ms: Mapped[float | None] = mapped_column(
        Float,
        doc="when the result of the episode's last step had finished drawing on the page "
        '(the `step.prev_shown_ms` no later key can carry; docs/data.md, "What the worker '
        'saw"); NULL: unknown (not reached, or a client that does not say)',
        info={"unit": "milliseconds since 1970, worker's clock"},
    )
    final_rtt_ms: Mapped[float | None] = mapped_column(
        Float,
        doc="the round trip of the episode's last key on the page (sent to its step "
        "received); NULL: unknown",
        info={"unit": "milliseconds"},
    )
    typed_ahead: Mapped[str | None] = mapped_column(
        String(8),
        doc="how assistance treated keys typed ahead: `apply`, `hold` or `price` (the "
        "study option `typed_ahead` when the episode began; NULL: before it existed, "
        "which is `apply`)",
    )
    reaction_ms: Mapped[float | None] = mapped_column(
        Float,
        doc="the reaction time `typed_ahead` assumed (the study's `reaction_ms`); NULL "
        "with `typed_ahead`",
        info={"unit": "milliseconds"},
    )
    planned_steps: Mapped[bool | None] = mapped_column(
        Boolean,
        doc="the server sent the assistant's choice after each next key ahead and applied "
        "the keys with it (the study option `planned_steps` when the episode began; "
        "NULL: before it existed, which is false)",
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
        "NULL from a client that keeps no input log (the bundled bots, but for bots in time)",
    )
    # What the worker saw (docs/data.md, "What the worker saw"): NULL is unknown, from a
    # client that does not say (the untimed bots, a page from before these columns).
    seen: Mapped[int | None] = mapped_column(
        Integer,
        doc="the `seq` of the episode's last step whose result had finished drawing on "
        "the page when this key was pressed; -1: only the trial's start was on screen; "
        "below `seq - 1`: the key was typed ahead of the previous step's result",
    )
    queued: Mapped[int | None] = mapped_column(
        Integer,
        doc="keys pressed and waiting on the page behind this one when it was sent",
        info={"unit": "keys"},
    )
    prev_shown_ms: Mapped[float | None] = mapped_column(
        Float,
        doc="when the result of step `seq - 1` had finished drawing on the page (for "
        "`seq` 0: when the trial's start was drawn); the page's clock, as "
        "`client_time_ms`",
        info={"unit": "milliseconds since 1970, worker's clock"},
    )
    prev_rtt_ms: Mapped[float | None] = mapped_column(
        Float,
        doc="the round trip of key `seq - 1` on the page: from its first sending to its "
        "`step` frame received (NULL for `seq` 0)",
        info={"unit": "milliseconds"},
    )
    prev_shown_late_ms: Mapped[float | None] = mapped_column(
        Float,
        doc="when the result of step `seq - 1` had finished drawing, where this key went "
        "before it had (planned steps) so that its `prev_shown_ms` is NULL: said "
        "afterwards by the page's input log; never read by the live assistant",
        info={"unit": "milliseconds since 1970, worker's clock"},
    )
    prev_rtt_late_ms: Mapped[float | None] = mapped_column(
        Float,
        doc="the round trip of key `seq - 1`, said with `prev_shown_late_ms` (NULL with it)",
        info={"unit": "milliseconds"},
    )
    received_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when the server stored the key"
    )


class Keydown(Base):
    """Every game key the worker pressed, as the page saw it: sent, queued or ignored."""

    __tablename__ = "keydown"
    __table_args__ = (
        UniqueConstraint("episode_id", "n"),
        CheckConstraint(in_values("outcome", KEYDOWN_OUTCOMES), name="outcome"),
        CheckConstraint(f"reason IS NULL OR {in_values('reason', KEYDOWN_REASONS)}", name="reason"),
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
    seen: Mapped[int | None] = mapped_column(
        Integer,
        doc="the `seq` of the episode's last step whose result had finished drawing on "
        "the page when the key went down (-1: only the trial's start); NULL: unknown",
    )
    received_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, doc="when the server stored it"
    )


class Event(Base):
    """Something the page reported or the server saw: focus, reload, disconnect, ..."""

    __tablename__ = "event"
    __table_args__ = (
        CheckConstraint(in_values("kind", EVENT_KINDS), name="kind"),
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
