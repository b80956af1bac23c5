"""A bot in time: the engine's timed user (server/engine/timing.py) playing over the real
protocol, as a worker's page would (docs/bots.md, "In time").

The offline simulator and the bot share :class:`~server.engine.timing.TimedUser`: when
the next key is pressed and which, from the steps drawn so far. Here the page and the
link are real time on the bot's own clock: a key goes when the step before it has been
drawn (the bot waits out the page's drawing time, :class:`~server.engine.screen.PageTiming`),
its frame leaves half a round trip after that (the link out), and its step counts as
arrived half a round trip after the server's answer (the link back). Every key frame
carries what the page would say: when it was pressed (``client_ms``), the last step drawn
then (``seen``), when the step before finished drawing (``shown_ms``), the last round
trip (``rtt_ms``) and the keys waiting behind it (``queued``), on the page's clock
(milliseconds since 1970).

It also keeps the page's input log (docs/protocol.md, "The input log"; :class:`InputLog`):
every key it presses is a keydown, numbered per episode from the ``state``'s
``presses`` and named by its key frame's ``press``, ``sent`` if it went at once or
``queued`` (``moving``) if it waited for the step before to be drawn, with the same
``client_ms`` and ``seen`` as its key frame. The log goes in ``inputs`` frames (32
keydowns at most, as soon as that many wait, and the rest at the trial's end) and after
the trial's last step is drawn its ``shown`` goes with them (when that step finished
drawing, and its key's round trip), which the server stores as the episode's
``final_shown_ms`` and ``final_rtt_ms``. Keydowns not ``logged`` are sent again after
every ``state`` of a new connection or a failed write, and the bot waits for the last
``logged`` before it closes its socket at the end.

A bot in time does not drop its connection on purpose (``drop_every`` is refused with
timing): its clock would have to survive a reconnect, which the untimed bots test.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import numpy as np
from websockets.asyncio.client import ClientConnection

from server.bots.config import BotConfig, BotError, BotResult
from server.engine.timing import TimedUser
from server.engine.users import SimulatedUser
from server.engine.world import EFFECT_NAMES, KEEP, SWITCH, World
from server.study.protocol import (
    KEYS,
    MAX_INPUTS,
    MAX_KEYDOWNS,
    PRESS_RESERVE,
    Inputs,
    Keydown,
    KeyName,
    Shown,
    StepFrame,
)


@dataclass
class InputLog:
    """A timed bot's input log of one episode, as the page keeps it (static/game/
    inputlog.js): its keydowns by number, the next number, the highest number the server
    confirmed (a ``state``'s ``presses``, a ``logged``'s ``last + 1``), what was sent and
    what ``logged`` covered, and the display of the episode's last step (``shown``) with
    the numbers of the frames that carried it."""

    downs: dict[int, Keydown] = field(default_factory=dict)
    next_n: int = 0
    confirmed: int = 0
    sent: set[int] = field(default_factory=set)
    logged: set[int] = field(default_factory=set)
    shown: Shown | None = None
    carried: set[int] = field(default_factory=set)
    shown_logged: bool = False

    def count_from(self, presses: int | None) -> None:
        """A ``state`` of the episode: its numbers go on from ``presses`` at least."""
        if presses is not None:
            self.next_n = max(self.next_n, presses)
            self.confirmed = max(self.confirmed, presses)

    def record(self, down: Keydown) -> int | None:
        """Log a keydown; its number, or None where the page logs none (a thousand past
        what the server confirmed, or past the log's end)."""
        n = self.next_n
        if n >= self.confirmed + PRESS_RESERVE or n >= MAX_KEYDOWNS:
            return None
        self.next_n += 1
        self.downs[n] = down
        return n

    def waiting(self) -> bool:
        """Something the server has not confirmed storing: a keydown, or ``shown``."""
        unlogged = any(n not in self.logged for n in self.downs)
        return unlogged or (self.shown is not None and not self.shown_logged)

    def frames(self, episode: str, *, again: bool = False) -> list[Inputs]:
        """The ``inputs`` frames to send now: the keydowns not sent yet (``again``:
        every one not logged, after a ``state``), in runs of consecutive numbers of at
        most :data:`MAX_INPUTS`, each with ``shown`` once known; if none is left to
        carry ``shown``, the last keydown again (the server stores each once)."""
        todo = sorted(
            n for n in self.downs if n not in self.logged and (again or n not in self.sent)
        )
        if not todo and self.shown is not None and not self.shown_logged and self.downs:
            todo = [max(self.downs)]
        out: list[Inputs] = []
        for run in _runs(todo):
            out.append(
                Inputs(
                    type="inputs",
                    episode=episode,
                    first=run[0],
                    keys=[self.downs[n] for n in run],
                    shown=self.shown,
                )
            )
        self.sent.update(todo)
        if self.shown is not None:
            self.carried.update(todo)
        return out

    def on_logged(self, first: int, last: int) -> None:
        """``logged``: keydowns ``first`` to ``last`` are stored."""
        self.logged.update(range(first, last + 1))
        self.confirmed = max(self.confirmed, last + 1)
        if any(first <= n <= last for n in self.carried):
            self.shown_logged = True


def _runs(numbers: Iterable[int]) -> list[list[int]]:
    """Sorted ``numbers`` in runs of consecutive ones, at most :data:`MAX_INPUTS` long."""
    runs: list[list[int]] = []
    for n in numbers:
        if runs and n == runs[-1][-1] + 1 and len(runs[-1]) < MAX_INPUTS:
            runs[-1].append(n)
        else:
            runs.append([n])
    return runs


class _Book(Protocol):
    """What a bot keeps of an episode (server/bots/client.py ``_Episode``)."""

    id: str
    sent: dict[int, str]
    done: bool
    log: InputLog
    screens: dict[int, dict[str, Any]]


class _Player(Protocol):
    """What of a bot (server/bots/client.py ``Bot``) a timed trial uses."""

    cfg: BotConfig
    result: BotResult
    rng: np.random.Generator
    user: SimulatedUser
    world: World | None
    timed: TimedTrial | None
    last_input: int

    @property
    def _key(self) -> Callable[..., Awaitable[StepFrame]]: ...


__all__ = ["InputLog", "TimedTrial", "new_timed_user", "play_timed", "send_log"]


@dataclass
class TimedTrial:
    """One trial of a timed bot: its user on the clock, and the clock's origin (the
    trial's start drawn) as ``time.perf_counter()`` and as the page's ``Date.now()``."""

    user: TimedUser
    origin: float
    origin_wall_ms: float

    def now_ms(self) -> float:
        return (time.perf_counter() - self.origin) * 1000.0

    def wall(self, t_ms: float) -> float:
        """A time of the trial's clock as the page's ``Date.now()``."""
        return round(self.origin_wall_ms + t_ms, 3)


def new_timed_user(bot: _Player, world: World, goal: int) -> TimedTrial:
    assert bot.cfg.timing is not None
    base = int(bot.rng.integers(2**63))
    return TimedTrial(
        TimedUser(bot.user, world, goal, bot.cfg.timing, base),
        time.perf_counter(),
        time.time() * 1000.0,
    )


async def _until(trial: TimedTrial, t_ms: float) -> None:
    wait = (t_ms - trial.now_ms()) / 1000.0
    if wait > 0:
        await asyncio.sleep(wait)


async def play_timed(bot: _Player, ws: ClientConnection, ep: _Book) -> None:
    """Play ``ep`` to its end on the timed user's clock (after the keys a ``state`` left
    unacknowledged were re-sent)."""
    trial = bot.timed
    assert trial is not None
    assert bot.cfg.timing is not None
    assert bot.world is not None
    tu, timing, world = trial.user, bot.cfg.timing, bot.world
    half = timing.rtt_ms / 2000.0
    last_rtt: float | None = None
    last_drawn: float | None = None
    while not ep.done:
        if bot.result.keys_sent >= bot.cfg.max_keys:
            raise BotError(
                f"key budget of {bot.cfg.max_keys} spent", reason="play: key budget spent"
            )
        seq = max(ep.sent, default=-1) + 1
        ready = tu.drawn[seq - 1] if seq else tu.start_drawn
        while len(tu.presses) <= seq:
            t = tu.next_press()
            assert t is not None  # the steps it may depend on are drawn
            tu.press(t)
        send = max(tu.presses[seq], ready)
        while (t := tu.next_press(send)) is not None:
            tu.press(t)  # pressed while key seq waited: it waits behind it
        await _until(trial, send)
        key = KEYS[tu.keys[seq]]
        ep.sent[seq] = key
        bot.last_input = tu.keys[seq]
        bot.result.keys_sent += 1
        screen: dict[str, Any] = {
            "client_ms": trial.wall(tu.presses[seq]),
            "seen": tu.seen_at_press[seq],
            "shown_ms": trial.wall(ready),
            "queued": sum(1 for p in tu.presses[seq + 1 :] if p <= send),
        }
        if last_rtt is not None:
            screen["rtt_ms"] = round(last_rtt, 3)
        # its keydown: pressed while the step before was still on its way or drawing, it
        # waited in the page's queue
        waited = tu.presses[seq] < ready
        n = ep.log.record(
            Keydown(
                key=cast(KeyName, key),
                client_ms=screen["client_ms"],
                outcome="queued" if waited else "sent",
                reason="moving" if waited else None,
                seen=screen["seen"],
            )
        )
        if n is not None:
            screen["press"] = n
        ep.screens[seq] = screen  # a re-sent key carries what its first sending did
        sent_at = trial.now_ms()
        if half:
            await asyncio.sleep(half)  # the link out
        step = await bot._key(ws, ep, seq, fresh=True, screen=screen)
        if half:
            await asyncio.sleep(half)  # the link back
        arrived = trial.now_ms()
        last_rtt = arrived - sent_at
        switched = step.action == "switch"
        mode = "HV".index(step.mode)
        s_after = world.state(step.x, step.y, mode)
        # the robot after the key's own effect, before an automatic switch
        s_input = world.state(step.x, step.y, 1 - mode if switched else mode)
        effect = EFFECT_NAMES.index(step.effect)
        draw = timing.page.draw_ms(world, s_input, effect, SWITCH if switched else KEEP)
        tu.drawn_step(arrived + draw, s_after, switched)
        last_drawn = arrived + draw
        await _until(trial, last_drawn)  # the page draws it before the next key goes
        if not ep.done and sum(1 for n in ep.log.downs if n not in ep.log.sent) >= MAX_INPUTS:
            await send_log(ws, ep)
    if last_drawn is not None and ep.sent:
        # the trial's last step is drawn: no key carries its display, the log does
        rtt = None if last_rtt is None else round(last_rtt, 3)
        ep.log.shown = Shown(seq=max(ep.sent), client_ms=trial.wall(last_drawn), rtt_ms=rtt)
    await send_log(ws, ep)


async def send_log(ws: ClientConnection, ep: _Book, *, again: bool = False) -> int:
    """Send ``ep``'s input log that is due (:meth:`InputLog.frames`); the frames sent."""
    frames = ep.log.frames(ep.id, again=again)
    for frame in frames:
        await ws.send(frame.model_dump_json(exclude_none=True))
    return len(frames)
