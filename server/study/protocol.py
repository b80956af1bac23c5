"""The game socket's protocol (docs/protocol.md): its frames, error codes and close codes.

One module for the server (``server/study/ws.py``), the bots (``server/bots/``), the load
benchmark and the docs test (``tests/test_protocol_docs.py`` checks docs/protocol.md's
tables against these models and enums). No web code: pydantic and the standard library.

Parsing is strict at the edge: a frame is standard JSON (no ``NaN`` or ``Infinity``), at
most :data:`MAX_DEPTH` levels deep, every integer within :data:`MAX_INT`, every field of
its declared type (``true`` is not a number, ``1.0`` is not a sequence number). What
passes can be stored on SQLite and PostgreSQL alike.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from typing import Annotated, Literal

import pydantic_core
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    JsonValue,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)

__all__ = [
    "CLIENT_EVENTS",
    "KEYS",
    "MAX_DEPTH",
    "MAX_INT",
    "MAX_QUEUED",
    "MAX_RTT_MS",
    "PRESS_RESERVE",
    "Ack",
    "ClientFrame",
    "Close",
    "Encoded",
    "ErrorCode",
    "ErrorFrame",
    "EventFrame",
    "FrameError",
    "Hello",
    "Inputs",
    "KeyFrame",
    "Logged",
    "MapInfo",
    "Outgoing",
    "Ping",
    "Pong",
    "Shown",
    "State",
    "StepFrame",
    "TrialEnd",
    "ack_text",
    "encode",
    "parse_client_frame",
    "step_text",
]

# The five inputs, in the engine's order (server/engine INPUT_NAMES).
KEYS = ("left", "right", "up", "down", "rotate")
KeyName = Literal["left", "right", "up", "down", "rotate"]
# The event kinds a client may send (the server adds disconnect, reconnect, restart, ...).
CLIENT_EVENTS = (
    "focus",
    "blur",
    "resize",
    "visibility",
    "reload",
    "error",
    "idle",
)
ClientEvent = Literal["focus", "blur", "resize", "visibility", "reload", "error", "idle"]

MAX_DEPTH = 8  # levels of nesting in a frame (the frame object itself is level 1)
MAX_INT = 2**53  # |integer| anywhere in a frame: what a JavaScript number holds exactly
MAX_SEQ = 1_000_000  # far above any episode's step limit
MAX_ID = 64  # characters of an episode id
MAX_TOKEN = 512  # characters of a session token
MAX_CLIENT_MS = 1e15  # |client_ms|: Date.now() is about 1.8e12
MAX_INPUTS = 32  # keydowns in one ``inputs`` frame (32 of the longest: 3.3 kB)
MAX_KEYDOWNS = 100_000  # keydowns of one episode's input log (n from 0 to this - 1)
# What the worker saw (docs/protocol.md, "What was on the screen"): a key's round trip
# in ms (a page sends none beyond it) and the keys waiting behind a key on the page.
MAX_RTT_MS = 3_600_000.0
MAX_QUEUED = 32
# A page numbers no keydown this far past what the server has confirmed to it (its
# state's ``presses``, a ``logged``); a page that takes an episode over from another
# starts this far past every number handed out or stored, so that what the other page
# still logs (a keydown it had not sent, a key pressed once it stopped) never collides
# (docs/protocol.md, "The input log"; static/game/inputlog.js PRESS_RESERVE)
PRESS_RESERVE = 1000
# What the page did with a keydown, and why (docs/game.md, "Every keydown")
KEYDOWN_OUTCOMES = ("sent", "queued", "ignored")
KeydownOutcome = Literal["sent", "queued", "ignored"]
KEYDOWN_REASONS = (
    "moving",
    "offline",
    "queue_full",
    "repeat",
    "trial_over",
    "not_started",
    "paused",
    "stopped",
)
KeydownReason = Literal[
    "moving", "offline", "queue_full", "repeat", "trial_over", "not_started", "paused", "stopped"
]

Seq = Annotated[int, Field(ge=0, le=MAX_SEQ)]
ClientMs = Annotated[float, Field(ge=-MAX_CLIENT_MS, le=MAX_CLIENT_MS, allow_inf_nan=False)]
Seen = Annotated[int, Field(ge=-1, le=MAX_SEQ)]  # a step's seq, or -1: the trial's start
RttMs = Annotated[float, Field(ge=0, le=MAX_RTT_MS, allow_inf_nan=False)]
EpisodeId = Annotated[str, Field(min_length=1, max_length=MAX_ID)]


class ErrorCode(StrEnum):
    """The ``code`` of an ``error`` frame. Unless a close follows (``Close``), the
    connection stays open and the refused frame changed nothing."""

    BAD_JSON = "bad_json"  # not standard JSON, too deep, or not an object
    UNKNOWN_TYPE = "unknown_type"  # ``type`` missing or not a client frame type
    BAD_FIELD = "bad_field"  # a field missing, of the wrong type or out of range
    BAD_TOKEN = "bad_token"  # invalid, expired or retired session token: close 4401
    HELLO_FIRST = "hello_first"  # a key or event before ``hello``
    SEQ_GAP = "seq_gap"  # ``seq`` beyond the next expected number: re-send from ``expected``
    SEQ_REPEAT = "seq_repeat"  # ``seq`` of an episode that never stored it
    TOO_FAST = "too_fast"  # keys closer than ``min_key_interval_ms``: re-send it later
    EPISODE_OVER = "episode_over"  # a fresh key for an episode that has ended
    UNKNOWN_EPISODE = "unknown_episode"  # ``episode`` is not one of this participant's
    NOT_PLAYING = "not_playing"  # the participant has nothing to play (returned, ...)
    EXCLUDED = "excluded"  # the refresh policy ended the participant's part: close 4403
    TOO_LARGE = "too_large"  # a frame above ``max_frame_bytes``: close 1009
    BINARY = "binary_frame"  # a binary frame: close 1003
    RATE_LIMITED = "rate_limited"  # more frames or events than the socket's budget
    HELLO_TIMEOUT = "hello_timeout"  # no ``hello`` within ``hello_timeout_seconds``: 4408
    TOO_MANY_SOCKETS = "too_many_sockets"  # the participant's sockets are at the cap: 4429
    WRITE_FAILED = "write_failed"  # keys not stored: a ``state`` follows, re-send after acked
    UNREPLAYABLE = "unreplayable"  # the episode's stored keys no longer replay: it was ended


class Close(IntEnum):
    """Websocket close codes the server uses. The page reconnects (with backoff) after
    any of them but ``BAD_TOKEN``, ``EXCLUDED`` and ``SUPERSEDED``."""

    NORMAL = 1000  # the client's own close, or the server shutting down
    UNSUPPORTED = 1003  # a binary frame
    TOO_LARGE = 1009  # a frame above max_frame_bytes (far above: before any error frame)
    SERVER_ERROR = 1011  # a server fault: reconnect, the state is rebuilt from the database
    TRY_AGAIN = 1013  # the server cannot serve now (not ready, or its database is unreachable)
    BAD_TOKEN = 4401  # the token is invalid, expired or retired: do not reconnect
    EXCLUDED = 4403  # the refresh policy ended the participant's part: do not reconnect
    IDLE = 4408  # no hello in time, or no frame for ``idle_timeout_seconds``: reconnect
    SUPERSEDED = 4409  # another socket (tab, window, process) claimed the participant
    TOO_MANY = 4429  # too many sockets of one participant: reconnect later


class FrameError(ValueError):
    """A refused frame: answered with an ``error`` frame of ``code``."""

    def __init__(
        self,
        code: ErrorCode,
        message: str,
        *,
        seq: int | None = None,
        expected: int | None = None,
        episode: str | None = None,
    ) -> None:
        super().__init__(message)
        self.code = code
        self.seq, self.expected, self.episode = seq, expected, episode

    def frame(self) -> ErrorFrame:
        return ErrorFrame(
            code=self.code,
            message=str(self),
            seq=self.seq,
            expected=self.expected,
            episode=self.episode,
        )


class _Frame(BaseModel):
    model_config = ConfigDict(extra="ignore", strict=True, frozen=True)


# --- client to server -------------------------------------------------------------------


class Hello(_Frame):
    """The first frame of every connection: who (``token``), and what the client saw."""

    type: Literal["hello"]
    token: str = Field(min_length=1, max_length=MAX_TOKEN)
    last_ack: int = Field(default=-1, ge=-1, le=MAX_SEQ)
    episode: EpisodeId | None = None
    reload: bool = False
    # an id the page made when it loaded (random): tells the same page's reconnect from
    # another page (a second tab, a reload) taking the game over (``presses``)
    page: Annotated[str, Field(min_length=1, max_length=MAX_ID)] | None = None


class KeyFrame(_Frame):
    """One keypress: key ``seq`` of ``episode``."""

    type: Literal["key"]
    episode: EpisodeId
    seq: Seq
    key: KeyName
    client_ms: ClientMs | None = None  # when the key was pressed (not when it was sent)
    press: Seq | None = None  # the keydown's ``n`` in the page's input log (``inputs``)
    # What was on the screen (all optional: None is unknown): the last step of the
    # episode whose result had finished drawing at the press; when step seq - 1's result
    # finished drawing; key seq - 1's round trip; the keys waiting behind this one.
    seen: Seen | None = None
    shown_ms: ClientMs | None = None
    rtt_ms: RttMs | None = None
    queued: int | None = Field(default=None, ge=0, le=MAX_QUEUED)


class Keydown(_Frame):
    """One keydown of the page's input log: the key, when, and what the page did."""

    key: KeyName
    client_ms: ClientMs | None = None
    repeat: bool = False
    outcome: KeydownOutcome
    reason: KeydownReason | None = None
    seen: Seen | None = None  # the last step drawn when the key went down (-1: the start)

    @model_validator(mode="after")
    def _reason_fits(self) -> Keydown:
        allowed = _REASONS_OF[self.outcome]
        if self.reason not in allowed:
            valid = ", ".join("null" if r is None else r for r in allowed)
            raise ValueError(
                f"reason {self.reason!r} does not fit outcome {self.outcome!r}; valid: {valid}"
            )
        return self


_REASONS_OF: dict[str, tuple[str | None, ...]] = {
    "sent": (None,),
    "queued": ("moving", "offline"),
    "ignored": ("queue_full", "repeat", "trial_over", "not_started", "paused", "stopped"),
}


class Shown(_Frame):
    """When the result of an episode's last step (``seq``) finished drawing on the page
    and that key's round trip: what no later key of the episode can carry."""

    seq: Seq
    client_ms: ClientMs
    rtt_ms: RttMs | None = None


class Inputs(_Frame):
    """Keydowns ``first``, ``first + 1``, ... of ``episode``'s input log, in order;
    answered by ``logged`` once stored (a repeated one is stored once); ``shown``: the
    display of the episode's last step, once the page has drawn it; ``drawn``: the
    display of other steps whose next key went before they were drawn (planned steps),
    so that no key frame carried it."""

    type: Literal["inputs"]
    episode: EpisodeId
    first: int = Field(ge=0, lt=MAX_KEYDOWNS)
    keys: list[Keydown] = Field(min_length=1, max_length=MAX_INPUTS)
    shown: Shown | None = None
    drawn: list[Shown] | None = Field(default=None, max_length=MAX_INPUTS)

    @model_validator(mode="after")
    def _within_the_log(self) -> Inputs:
        if self.first + len(self.keys) > MAX_KEYDOWNS:
            raise ValueError(f"an episode's input log holds at most {MAX_KEYDOWNS} keydowns")
        return self


class EventFrame(_Frame):
    """A page event to log (never answered)."""

    type: Literal["event"]
    kind: ClientEvent
    data: dict[str, JsonValue] = Field(default_factory=dict)
    client_ms: ClientMs | None = None

    @field_validator("data", mode="before")
    @classmethod
    def _plain(cls, value: object) -> object:
        if not isinstance(value, dict):
            raise ValueError("must be a JSON object")
        return value


class Ping(_Frame):
    """Answered at once by ``pong`` with the same ``nonce`` (round trips, liveness)."""

    type: Literal["ping"]
    nonce: int | str | None = Field(default=None, union_mode="left_to_right")

    @field_validator("nonce")
    @classmethod
    def _short(cls, value: int | str | None) -> int | str | None:
        if isinstance(value, str) and len(value) > MAX_ID:
            raise ValueError(f"at most {MAX_ID} characters")
        return value


ClientFrame = Annotated[Hello | KeyFrame | Inputs | EventFrame | Ping, Field(discriminator="type")]
_CLIENT = TypeAdapter(ClientFrame)
CLIENT_TYPES = ("hello", "key", "inputs", "event", "ping")


# --- server to client -------------------------------------------------------------------


class MapInfo(_Frame):
    name: str
    rows: list[str]  # the map file's rows (docs/maps.md): # wall, . free, ~ slow, S start
    width: int
    height: int
    goals: list[list[int]]  # [x, y] of each goal, x from the left, y from the top


class TrialEnd(_Frame):
    """How the trial that just ended went (the figures the bonus rule counts)."""

    trial: int  # its 0-based index in the plan
    practice: bool
    reached: bool  # the goal was reached (else the step limit ended it)
    keys: int  # keys applied
    time: float  # the moves' time (a fast cell 1, a slow cell 3, a rotation 1)
    cost: float  # the user cost: what the bonus counts


class State(_Frame):
    """The whole state: after ``hello``, after a trial's last key was stored (the next
    trial, or ``finished``), and after a failed write (what is stored)."""

    type: Literal["state"] = "state"
    finished: bool
    trials: int  # practice and scored trials together
    episode: str | None = None
    trial: int | None = None  # 0-based index in the plan (practice first)
    practice: bool | None = None
    assisted: bool | None = None  # the trial's condition may switch the mode (not direct)
    map: MapInfo | None = None
    goal: int | None = None  # 0-based index into map.goals: the participant's own goal
    t: int | None = None  # keys applied so far in this episode (= acked + 1 after hello)
    x: int | None = None
    y: int | None = None
    mode: Literal["H", "V"] | None = None
    done: bool | None = None
    acked: int = -1  # the highest stored seq of ``episode`` (-1: none); re-send the rest
    presses: int | None = None  # the next keydown number of ``episode`` the server knows
    ended: TrialEnd | None = None  # the trial that just ended (not after a hello)
    scored_cost: float | None = None  # the user cost of the scored trials played so far
    plan: Plan | None = None  # planned steps only: for key ``t``, the next one


#: A plan (docs/protocol.md, "Planned steps"): the assistant's action after each next key
#: that moves or rotates the robot, by key name, in the order of ``KEYS``.
Plan = dict[Literal["left", "right", "up", "down", "rotate"], Literal["keep", "switch"]]


class StepFrame(_Frame):
    """The result of key ``seq``, sent as soon as it is applied (before it is stored)."""

    type: Literal["step"] = "step"
    episode: str
    seq: int
    effect: Literal["moved", "wrong_axis", "blocked", "rotated"]
    action: Literal["keep", "switch"]
    x: int
    y: int
    mode: Literal["H", "V"]
    done: bool
    reached: bool
    plan: Plan | None = None  # planned steps only: for the key after this one


class Ack(_Frame):
    """Key ``seq`` of ``episode`` and every key of it before are stored."""

    type: Literal["ack"] = "ack"
    episode: str
    seq: int


class Logged(_Frame):
    """Keydowns ``first`` to ``last`` of ``episode``'s input log are stored."""

    type: Literal["logged"] = "logged"
    episode: str
    first: int
    last: int


class ErrorFrame(_Frame):
    type: Literal["error"] = "error"
    code: ErrorCode
    message: str
    seq: int | None = None
    expected: int | None = None
    episode: str | None = None


class Pong(_Frame):
    type: Literal["pong"] = "pong"
    nonce: int | str | None = None


ServerFrame = State | StepFrame | Ack | Logged | ErrorFrame | Pong


@dataclass(frozen=True, slots=True)
class Encoded:
    """A ``step`` or an ``ack`` already in its wire text: the two frames sent for every
    key, made by :func:`step_text` and :func:`ack_text` without building a model (a
    model costs microseconds the keypress path does not have). The text is exactly
    that of the :class:`StepFrame` or :class:`Ack` with the same fields, which a test checks."""

    text: str


# What the game hands the socket to send: a model, or a step or ack already encoded.
Outgoing = ServerFrame | Encoded


def encode(frame: Outgoing) -> str:
    """A server frame as the JSON text sent (``None`` fields left out)."""
    if isinstance(frame, Encoded):
        return frame.text
    return frame.model_dump_json(exclude_none=True)


@functools.lru_cache(maxsize=4096)
def _quoted(text: str) -> str:
    """A string as pydantic writes it: JSON, UTF-8 kept (an episode id, once per
    episode and socket rather than once per key)."""
    return json.dumps(text, ensure_ascii=False)


def step_text(
    episode: str,
    seq: int,
    effect: str,
    action: str,
    x: int,
    y: int,
    mode: str,
    done: bool,
    reached: bool,
    plan: Mapping[str, str] | None = None,
) -> Encoded:
    """The text of ``StepFrame(...)`` with these fields. ``effect``, ``action``, ``mode``
    and the plan's keys and actions are one of their literals (the engine's names): plain
    ASCII, never escaped."""
    tail = ""
    if plan is not None:
        tail = ',"plan":{' + ",".join(f'"{k}":"{a}"' for k, a in plan.items()) + "}"
    return Encoded(
        f'{{"type":"step","episode":{_quoted(episode)},"seq":{seq:d},'
        f'"effect":"{effect}","action":"{action}","x":{x:d},"y":{y:d},"mode":"{mode}",'
        f'"done":{"true" if done else "false"},"reached":{"true" if reached else "false"}'
        f"{tail}}}"
    )


def ack_text(episode: str, seq: int) -> Encoded:
    """The text of ``Ack(episode=episode, seq=seq)``."""
    return Encoded(f'{{"type":"ack","episode":{_quoted(episode)},"seq":{seq:d}}}')


# --- parsing ----------------------------------------------------------------------------


def _check_plain(value: object, depth: int) -> None:
    """Standard JSON within the bounds: depth, integer size (NaN/Infinity never parse)."""
    items = value.values() if isinstance(value, dict) else value if isinstance(value, list) else ()
    if depth > MAX_DEPTH or (depth == MAX_DEPTH and items):  # its items: one level deeper
        raise FrameError(ErrorCode.BAD_JSON, f"nested deeper than {MAX_DEPTH} levels")
    if isinstance(value, dict):
        for name in value:
            if "\x00" in name:
                raise FrameError(ErrorCode.BAD_JSON, "a field name with a NUL character")
    for item in items:  # a key frame's fields are scalars: checked here, no call each
        kind = type(item)
        if kind is str:
            if "\x00" in item:  # PostgreSQL cannot store it, and no field needs it
                raise FrameError(ErrorCode.BAD_JSON, "text with a NUL character (\\u0000)")
            continue
        if kind is bool or item is None:
            continue
        if kind is int:
            if abs(item) > MAX_INT:
                raise FrameError(
                    ErrorCode.BAD_JSON, f"an integer beyond ±2^53: {str(item)[:24]}..."
                )
        elif kind is float:
            if not math.isfinite(item):  # e.g. 1e999
                raise FrameError(ErrorCode.BAD_JSON, "a number beyond the range of a double")
        else:
            _check_plain(item, depth + 1)


def parse_client_frame(raw: str) -> Hello | KeyFrame | Inputs | EventFrame | Ping:
    """One client frame from its text; :class:`FrameError` says what is wrong and what is
    valid. Never raises anything else (a deep frame is a ``bad_json``, not a crash)."""
    try:
        obj = pydantic_core.from_json(raw, allow_inf_nan=False)
    except ValueError as exc:
        raise FrameError(ErrorCode.BAD_JSON, f"not standard JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise FrameError(ErrorCode.BAD_JSON, "a frame must be a JSON object")
    _check_plain(obj, 1)
    kind = obj.get("type")
    if kind not in CLIENT_TYPES:
        raise FrameError(
            ErrorCode.UNKNOWN_TYPE,
            f"unknown frame type {str(kind)[:40]!r}; valid: {', '.join(CLIENT_TYPES)}",
        )
    try:
        return _CLIENT.validate_python(obj)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        where = ".".join(str(p) for p in err["loc"][1:]) or "frame"
        seq = obj.get("seq")
        seq = seq if isinstance(seq, int) and not isinstance(seq, bool) else None
        raise FrameError(
            ErrorCode.BAD_FIELD,
            f"{kind} field {where!r}: {err['msg']}{_valid(kind, where)}",
            seq=seq if kind == "key" else None,
        ) from None


# the valid range of the fields whose messages name one bound only
_RANGES = {
    "seen": f"an integer from -1 to {MAX_SEQ}",
    "queued": f"an integer from 0 to {MAX_QUEUED}",
    "rtt_ms": f"a number from 0 to {MAX_RTT_MS:.0f}",
    "shown_ms": f"a number from -{MAX_CLIENT_MS:.0e} to {MAX_CLIENT_MS:.0e}",
}


def _valid(kind: str, where: str) -> str:
    field = where.rpartition(".")[2]
    if field in _RANGES:
        return f" (valid: {_RANGES[field]}, or null)"
    if where == "key":
        return f" (valid: {', '.join(KEYS)})"
    if where == "kind":
        return f" (valid: {', '.join(CLIENT_EVENTS)})"
    if where.endswith(".key"):
        return f" (valid: {', '.join(KEYS)})"
    if where.endswith(".outcome"):
        return f" (valid: {', '.join(KEYDOWN_OUTCOMES)})"
    if where.endswith(".reason"):
        return f" (valid: {', '.join(KEYDOWN_REASONS)}, or null)"
    return ""
