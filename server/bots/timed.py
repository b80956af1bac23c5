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

A bot in time does not drop its connection on purpose (``drop_every`` is refused with
timing): its clock would have to survive a reconnect, which the untimed bots test.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from websockets.asyncio.client import ClientConnection

from server.bots.config import BotConfig, BotError, BotResult
from server.engine.timing import TimedUser
from server.engine.users import SimulatedUser
from server.engine.world import EFFECT_NAMES, KEEP, SWITCH, World
from server.study.protocol import KEYS, StepFrame


class _Book(Protocol):
    """What a bot keeps of an episode (server/bots/client.py ``_Episode``)."""

    sent: dict[int, str]
    done: bool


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


__all__ = ["TimedTrial", "new_timed_user", "play_timed"]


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
        await _until(trial, arrived + draw)  # the page draws it before the next key goes
