"""What a run of bots is told and what each bot reports: :class:`BotConfig`,
:class:`BotResult`, :class:`BotError`, the limits every bot keeps (the outage it rides
out, the backoff, the waits on ``Retry-After``) and the checks made before one starts
(:func:`check_loopback`). The bot itself is server/bots/client.py; a run of many,
server/bots/runner.py.
"""

from __future__ import annotations

import email.utils
import ipaddress
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

from server.engine.timing import TimingModel
from server.study.protocol import Close, State

__all__ = [
    "BACKOFF_FIRST_S",
    "BACKOFF_MAX_S",
    "OUTAGE_S",
    "PREVIEW_ASSIGNMENT",
    "THROTTLE_S",
    "BotConfig",
    "BotError",
    "BotResult",
    "Resync",
    "check_loopback",
    "close_name",
    "retry_after_s",
]

PREVIEW_ASSIGNMENT = "ASSIGNMENT_ID_NOT_AVAILABLE"
SANDBOX = "https://workersandbox.mturk.com"
SANDBOX_ACTION = f"{SANDBOX}/mturk/externalSubmit"
# How long a bot rides out a server that cannot answer (refused or lost connections,
# HTTP 5xx, failed writes) before it gives up: counted from the first failure after the
# last sign of progress (an ack, an HTTP answer), BotConfig.outage_s.
OUTAGE_S = 30.0
MAX_INCIDENTS = 20  # transient failures kept, as text, per bot (all are counted)
# Closes after which the page does not reconnect (docs/protocol.md, close codes), and
# those that say the client itself is broken.
FINAL_CLOSES = frozenset({Close.BAD_TOKEN, Close.EXCLUDED, Close.SUPERSEDED})
CLIENT_FAULT_CLOSES = frozenset({Close.UNSUPPORTED, Close.TOO_LARGE})
BACKOFF_FIRST_S = 0.25  # the page's reconnect backoff: 0.25 s doubling to 8 s, jittered
BACKOFF_MAX_S = 8.0  # the default cap, BotConfig.backoff_max_s
# How long one HTTP call waits, in all, on answers that say "not now" (429, or 503 with a
# Retry-After), and how many such answers it takes, before the bot gives up:
# BotConfig.throttle_s. 60 bots joining from one address against the default
# join_rate_limit (30 a minute) wait about a minute for the second 30 places.
THROTTLE_S = 120.0
MAX_THROTTLED = 60


class BotError(RuntimeError):
    """The flow cannot go on (a refused request, a bad answer, a budget spent).

    ``reason`` is the short form counted in the run's summary (``failures``): the step
    and what went wrong, without the ids and numbers that differ from bot to bot."""

    def __init__(self, message: str, *, reason: str) -> None:
        super().__init__(message)
        self.reason = reason


class Resync(Exception):
    """A ``state`` arrived while the bot waited for a key's answer (a failed write, an
    unreplayable episode): start over from it (the untimed client and the timed page
    both raise it; server/bots/client.py catches it)."""

    def __init__(self, state: State) -> None:
        super().__init__("state")
        self.state = state


def retry_after_s(value: str | None, now: float) -> float | None:
    """The seconds a ``Retry-After`` header asks to wait: delay-seconds (``"120"``) or an
    HTTP date (``"Wed, 21 Oct 2026 07:28:00 GMT"``, counted from ``now``, Unix seconds;
    a date in the past is 0). None without the header or for a value that is neither
    (RFC 9110, section 10.2.3)."""
    if value is None:
        return None
    text = value.strip()
    if text.isdigit():
        return float(text)
    try:
        when = email.utils.parsedate_to_datetime(text)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:  # an HTTP date is GMT; a date without a zone is taken so
        return None
    return max(0.0, when.timestamp() - now)


def check_loopback(url: str) -> str:
    """``url`` with no trailing slash, if it is http(s) on this machine; else ValueError.

    Allowed hosts: ``localhost``, 127.0.0.0/8 and ``::1``. Bots must never load a server
    anywhere else.
    """
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https"):
        raise ValueError(f"bots need an http:// or https:// URL, got {url!r}")
    host = parts.hostname or ""
    ok = host == "localhost"
    if not ok:
        try:
            ok = ipaddress.ip_address(host).is_loopback
        except ValueError:
            ok = False
    if not ok:
        raise ValueError(
            f"bots only play against a server on this machine (localhost, 127.0.0.0/8, ::1); "
            f"refusing {host or url!r}"
        )
    return url.rstrip("/")


def close_name(code: int | None) -> str:
    """``4409 SUPERSEDED``-style text for a close code (the protocol's name if it has one)."""
    if code is None:
        return "no close frame"
    try:
        return f"{code} {Close(code).name}"
    except ValueError:
        return str(code)


@dataclass(frozen=True)
class BotConfig:
    """What every bot of a run shares."""

    url: str
    population: str = "boltzmann"
    user_params: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    run_id: str = "run"
    platform: str = "mturk"  # or "bot"
    drop_every: int = 0  # close the socket after every N-th key, before its answer (0: never)
    think_ms: float = 0.0  # least time between two keys (the bot also adapts to too_fast)
    reconnect_delay_ms: float = 50.0  # pause after a drop of ours, as a page reload takes
    timeout_s: float = 120.0  # wall-clock limit of one bot
    max_keys: int = 5000  # key budget of one bot (fresh keys, re-sent ones not counted)
    answer_timeout_s: float = 30.0  # the longest wait for one frame
    outage_s: float = OUTAGE_S  # how long to retry a server that cannot answer
    backoff_max_s: float = BACKOFF_MAX_S  # the cap of the retries' exponential backoff
    throttle_s: float = THROTTLE_S  # the most one HTTP call waits on 429 / Retry-After
    # users in time (server/engine/timing.py): keys on a clock through a page and a link
    # of this round trip, with the key frame's display facts (docs/bots.md, "In time")
    timing: TimingModel | None = None


@dataclass
class BotResult:
    """What one bot did. ``steps``: distinct keys the server acknowledged; ``lost_steps``:
    keys of ended episodes that were sent and never acknowledged; ``acked_mismatch``:
    acks or steps for a key never sent; ``in_flight_at_drop``: keys sent and not yet
    acknowledged when the bot closed its socket on purpose; ``rtts``: ms from sending a
    fresh key to its ``step`` frame.

    Fault accounting (docs/bots.md): ``key_frames`` counts every key frame written
    (first sends, ``resent`` ones, and the same key again after ``too_fast``);
    ``acked_keys`` the distinct keys acknowledged, of every episode; ``sent_seqs`` and
    ``acked_seqs`` list them per episode id; ``reconnects`` the websocket connections
    opened again after the server closed one or refused it, ``http_retries`` the HTTP
    calls sent again, ``close_codes`` the server's closes by code, ``incidents`` the
    first few such transient failures as text and ``longest_outage_s`` the longest time
    from a failure to the next progress. ``throttled`` counts the answers 429 (and 503
    with ``Retry-After``) waited for, ``throttled_s`` the seconds waited on them;
    ``failure`` is why the bot did not complete, in a few words (None if it did)."""

    worker_id: str
    participant: str | None = None  # the participant id the join answered with
    completed: bool = False
    failure: str | None = None
    preview_checked: bool = False
    joined: bool = False
    submitted: bool = False
    episodes: int = 0
    steps: int = 0
    keys_sent: int = 0
    resent: int = 0
    in_flight_at_drop: int = 0
    lost_steps: int = 0
    acked_mismatch: int = 0
    too_fast: int = 0
    rate_limited: int = 0
    write_failed: int = 0
    drops: int = 0
    connections: int = 0
    errors: list[str] = field(default_factory=list)
    rtts: list[float] = field(default_factory=list)
    seconds: float = 0.0
    key_frames: int = 0
    acked_keys: int = 0
    reconnects: int = 0
    http_retries: int = 0
    throttled: int = 0
    throttled_s: float = 0.0
    close_codes: dict[str, int] = field(default_factory=dict)
    incidents: list[str] = field(default_factory=list)
    longest_outage_s: float = 0.0
    sent_seqs: dict[str, list[int]] = field(default_factory=dict)
    acked_seqs: dict[str, list[int]] = field(default_factory=dict)
    # a timed bot's input log (server/bots/timed.py): the keydowns it logged, those a
    # ``logged`` covered, and the episodes whose last step's display (``shown``) was
    keydowns: int = 0
    keydowns_logged: int = 0
    shown_logged: int = 0
    # a predicting bot's steps drawn from a plan before their step came (each checked
    # against it), per episode id: seq -> [action, state_after] (the engine's numbers)
    predicted: dict[str, dict[int, list[int]]] = field(default_factory=dict)
