"""One game socket's state, :class:`Conn`, and the reasons it must close (:class:`Closing`).

The game (``server/study/game.py``) owns a Conn's rules; the keypress writer
(``server/study/writer.py``) and the claim registry (``server/study/claims.py``) only
read a few of its fields and post signals to it. It lives here, below all three, so that
neither the writer nor the claims need the game to be imported.

A Conn is only touched from its socket's event loop, but for the two flags the writer
sets from its thread (``broken``, read by the game's key path).
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from server.engine import LiveEpisode, StepRecord
from server.study.models.base import new_id
from server.study.models.study import Episode
from server.study.protocol import Close, ErrorCode, ErrorFrame, TrialEnd
from server.study.service import TrialSpec

__all__ = ["BadToken", "Closing", "Conn", "Excluded", "Opening", "Superseded"]


@dataclass(frozen=True, slots=True)
class Opening:
    """The next trial's episode, made in memory when a key ends the current one; the
    writer inserts ``episode`` with that key."""

    episode: Episode  # transient (never in a session), id and columns set
    live: LiveEpisode


@dataclass(eq=False)
class Conn:
    """One game socket's state. ``deliver`` hands a writer or registry signal to the
    socket's own task on ``loop``'s thread; ws.py sets both (a socket without a loop
    gets no signals)."""

    socket_id: str = field(default_factory=new_id)
    loop: asyncio.AbstractEventLoop | None = None
    deliver: Callable[[object], None] = field(default=lambda _signal: None)
    participant_id: str | None = None
    token_hash: str = ""
    greeted: bool = False  # a hello arrived (its unit of work may still be running)
    claim: int = 0  # the participant's socket_claims when this socket claimed it
    episode: Episode | None = None  # detached copy of the episode being played
    # its id and condition as plain strings: read for every key, without the ORM's
    # attribute machinery (set with the episode, by Game._begin)
    episode_id: str = ""
    condition: str = ""
    live: LiveEpisode | None = None
    expected: int = 0  # the next seq of the episode
    stored: int = -1  # the highest seq of the episode known to be stored
    records: dict[int, StepRecord] = field(default_factory=dict)  # applied this episode
    epoch: int = 0  # bumped by every rebuild: the writer drops rows of older epochs
    broken: bool = False  # a write of its rows failed: no key until a resync
    ending: bool = False  # the key that ends the episode is applied, not yet stored
    upcoming: list[TrialSpec] = field(default_factory=list)  # the plan's trials still to play
    opening: Opening | None = None  # the next trial, stored with the key that ends this one
    last_key_at: float = -1e9
    presses: int = 0  # the next keydown number of the episode known here (input log)
    page: str | None = None  # the hello's page id (its episodes' press_page)
    known: set[str] = field(default_factory=set)  # episodes of the participant seen here
    ended: TrialEnd | None = None  # the trial whose last key was applied last
    scored_cost: float = 0.0  # the user cost of the participant's ended scored trials
    closed: bool = False  # superseded, excluded or gone: nothing more is answered
    events: list[float] = field(default_factory=list)  # monotonic times of recent events
    budget: float = -1.0  # frames it may still send now (a token bucket; -1: full)
    budget_at: float = 0.0
    # the ack latency metric (server/observability.py): the frame being answered arrived
    # at ``arrived`` (perf_counter; ws.py sets it), applied keys wait in ``unacked`` as
    # (seq, arrival) for their ack, and ``acking`` holds the arrivals of keys whose ack
    # is about to be sent
    arrived: float = 0.0
    unacked: deque[tuple[int, float]] = field(default_factory=deque)
    acking: list[float] = field(default_factory=list)

    def post(self, signal: object) -> None:
        """Deliver ``signal`` to the socket's task, from any thread (the writer's batch
        of acks uses one callback for all its sockets instead: writer._tell)."""
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self.deliver, signal)


# --- why a socket must close ---------------------------------------------------------

EXCLUDED_MESSAGE = (
    "You reloaded the page during a trial. This study's rules do not allow that (the "
    "trial could not be used), so your part in the study has ended. Please return the "
    "task; it cannot be submitted."
)


class Closing(Exception):
    """The socket must close with ``code``, after sending ``error`` if any (and logging
    the event ``event`` for the participant, if any)."""

    code = Close.SERVER_ERROR
    event: str | None = None

    def __init__(
        self, error: ErrorCode | None = None, message: str = "", code: Close | None = None
    ):
        super().__init__(message or self.__class__.__name__)
        self.code = code if code is not None else self.code
        self.error = None if error is None else ErrorFrame(code=error, message=message)


class BadToken(Closing):
    """The hello's token is invalid, expired or retired: close 4401."""

    code = Close.BAD_TOKEN

    def __init__(self, message: str) -> None:
        super().__init__(ErrorCode.BAD_TOKEN, message)


class Superseded(Closing):
    """A newer socket of the same participant holds the claim: close 4409."""

    code = Close.SUPERSEDED
    event = "superseded"

    def __init__(self) -> None:
        super().__init__(None, "superseded by a newer connection")


class Excluded(Closing):
    """The refresh policy ``exclude`` ended the participant's part: close 4403."""

    code = Close.EXCLUDED

    def __init__(self) -> None:
        super().__init__(ErrorCode.EXCLUDED, EXCLUDED_MESSAGE)
