"""A bot in time: the engine's timed user (server/engine/timing.py) playing over the real
protocol, as a worker's page would (docs/bots.md, "In time").

The offline simulator and the bot share :class:`~server.engine.timing.TimedUser`: when
the next key is pressed and which, from the steps drawn so far; and
:class:`~server.engine.screen.PageClock`: when the page draws each step. Here the page
and the link are real time on the bot's own clock, following the offline loop
(:func:`~server.engine.timing.run_timed_episode`; :class:`_Page`). The page of
issue 25 sends a key when the step before it has been drawn; the predicting page
(``PageTiming.predict``, a study with ``planned_steps``) sends keys as they are pressed,
at most ``in_flight`` unanswered, and draws a key the plan covers from the step it
predicts, at once. Each frame leaves half a round trip after the page sent it (the link
out), and each step counts as on the page half a round trip after the bot read it (the
link back). Every key frame carries what the page would say: when it was pressed
(``client_ms``), the last step drawn then (``seen``), when the step before finished
drawing (``shown_ms``, if it had when the key went out), the round trip of the key
before (``rtt_ms``, if its step was back when the key went out) and the keys waiting
behind it (``queued``), on the page's clock (milliseconds since 1970).

It also keeps the page's input log (docs/protocol.md, "The input log"; :class:`InputLog`):
every key it presses is a keydown, numbered per episode from the ``state``'s
``presses`` and named by its key frame's ``press``, ``sent`` if it went at once or
``queued`` (``moving``) if it waited (for the step before to be drawn; predicting, for
fewer than ``in_flight`` keys unanswered), with the same
``client_ms`` and ``seen`` as its key frame. The log goes in ``inputs`` frames (32
keydowns at most, as soon as that many wait, and the rest at the trial's end) and after
the trial's last step is drawn its ``shown`` goes with them (when that step finished
drawing, and its key's round trip), which the server stores as the episode's
``final_shown_ms`` and ``final_rtt_ms``. Keydowns not ``logged`` are sent again after
every ``state`` of a new connection or a failed write, and the bot waits for the last
``logged`` before it closes its socket at the end.

A bot in time does not drop its connection on purpose (``drop_every`` is refused with
timing): its clock would have to survive a reconnect, which the untimed bots test.

Why one module: the page (:class:`_Page`) is one loop over one clock shared by its
reader, its link and its input log, and it must stay step for step the offline loop
(tests/bots/test_page_loop.py holds them equal); split up, the pieces would share
every field of the trial.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import numpy as np
from websockets.asyncio.client import ClientConnection

from server.bots.config import BotConfig, BotError, BotResult, Resync
from server.engine.screen import PageClock
from server.engine.timing import TimedUser
from server.engine.users import SimulatedUser
from server.engine.world import EFFECT_NAMES, KEEP, SWITCH, World
from server.study.protocol import (
    KEYS,
    MAX_INPUTS,
    MAX_KEYDOWNS,
    PRESS_RESERVE,
    ErrorCode,
    ErrorFrame,
    Inputs,
    Keydown,
    KeyFrame,
    KeyName,
    Plan,
    Shown,
    State,
    StepFrame,
)

# refused keys to slow down for and send again (server/bots/client.py has the same)
RETRY_LATER = frozenset({ErrorCode.TOO_FAST, ErrorCode.RATE_LIMITED})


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
    acked: int
    done: bool
    log: InputLog
    screens: dict[int, dict[str, Any]]

    def pending(self) -> list[int]: ...


class _Player(Protocol):
    """What of a bot (server/bots/client.py ``Bot``) a timed trial uses."""

    cfg: BotConfig
    result: BotResult
    rng: np.random.Generator
    user: SimulatedUser
    world: World | None
    timed: TimedTrial | None
    last_input: int
    pace_s: float
    last_send: float
    stashed_state: State | None

    async def _recv(self, ws: ClientConnection) -> Any: ...

    def _slow_down(self, error: ErrorFrame) -> None: ...


__all__ = ["InputLog", "TimedTrial", "new_timed_user", "play_timed", "send_log"]


@dataclass(frozen=True, slots=True)
class _Drawn:
    """A step as the page draws it: the key's effect, the assistant's action, the robot
    after the key's own effect and after the step, and whether it reached the goal."""

    effect: int
    action: int
    state_input: int
    state_after: int
    reached: bool


@dataclass
class TimedTrial:
    """One trial of a timed bot: its user on the clock, the clock's origin (the trial's
    start drawn) as ``time.perf_counter()`` and as the page's ``Date.now()``, and what
    its page knows, kept across a ``state`` that resumes the trial.

    Times are ms on the trial's clock. ``sent_ms``: when the page sent each key (before
    the link); ``steps`` and ``arrived_ms``: each key's ``step`` frame and when it was on
    the page (read, plus half a round trip); ``plans``: the plan for each key and when it
    was on the page; ``before``: the robot before each key, where a frame said it;
    ``predicted``: the steps drawn from a plan; ``final``: the key whose step ended the
    trial (``done``)."""

    user: TimedUser
    origin: float
    origin_wall_ms: float
    clock: PageClock
    sent_ms: dict[int, float] = field(default_factory=dict)
    steps: dict[int, StepFrame] = field(default_factory=dict)
    arrived_ms: dict[int, float] = field(default_factory=dict)
    plans: dict[int, tuple[Plan, float]] = field(default_factory=dict)
    before: dict[int, int] = field(default_factory=dict)
    predicted: dict[int, _Drawn] = field(default_factory=dict)
    predicted_end: int | None = None  # the first key predicted to reach the goal
    final: int | None = None
    first_write: dict[int, float] = field(default_factory=dict)  # perf_counter s
    resent: set[int] = field(default_factory=set)  # keys sent again after a state

    def now_ms(self) -> float:
        return (time.perf_counter() - self.origin) * 1000.0

    def wall(self, t_ms: float) -> float:
        """A time of the trial's clock as the page's ``Date.now()``."""
        return round(self.origin_wall_ms + t_ms, 3)


def new_timed_user(bot: _Player, world: World, goal: int) -> TimedTrial:
    assert bot.cfg.timing is not None
    base = int(bot.rng.integers(2**63))
    tu = TimedUser(bot.user, world, goal, bot.cfg.timing, base)
    return TimedTrial(
        tu,
        time.perf_counter(),
        time.time() * 1000.0,
        PageClock(bot.cfg.timing.page, tu.start_drawn),
    )


def on_state(bot: _Player, state: State) -> None:
    """A ``state`` of the timed trial being played: the robot before key ``t``, and the
    plan for it. A bot told to predict refuses a study whose episodes carry no plans."""
    trial, world, timing = bot.timed, bot.world, bot.cfg.timing
    assert trial is not None
    assert world is not None
    assert timing is not None
    t = cast(int, state.t)
    if state.done:
        return
    if timing.page.predict and state.plan is None:
        raise BotError(
            "the bots were told to predict (--predict) but the study's episodes carry no "
            "plans: the predicting page needs a study with planned_steps = true "
            "(docs/protocol.md, 'Planned steps')",
            reason="play: --predict needs planned_steps = true",
        )
    mode = "HV".index(cast(str, state.mode))
    trial.before.setdefault(t, world.state(cast(int, state.x), cast(int, state.y), mode))
    if state.plan is not None and t not in trial.plans:
        at = trial.user.start_drawn if t == 0 else trial.now_ms() + timing.rtt_ms / 2.0
        trial.plans[t] = (state.plan, at)


def _from_step(world: World, step: StepFrame) -> _Drawn:
    switched = step.action == "switch"
    mode = "HV".index(step.mode)
    s_after = world.state(step.x, step.y, mode)
    # the robot after the key's own effect, before an automatic switch
    s_input = world.state(step.x, step.y, 1 - mode if switched else mode)
    action = SWITCH if switched else KEEP
    return _Drawn(EFFECT_NAMES.index(step.effect), action, s_input, s_after, step.reached)


def _same(world: World, a: _Drawn, step: StepFrame) -> bool:
    return a == _from_step(world, step)


class _Page:
    """The page of a timed bot playing one trial over one socket (docs/bots.md, "In
    time"), following the offline loop (:func:`~server.engine.timing.run_timed_episode`)
    on the trial's clock:

    * the user presses keys on its clock (:class:`TimedUser`): a key at ``t`` once every
      step whose drawing ended by ``t`` is known, which holds for any ``t`` up to now
      (a step not drawn yet waits for a frame still on its way);
    * the page sends key ``k`` (``PageTiming.predict`` False) once step ``k - 1`` is
      drawn, or (True) as pressed, in order, with at most ``in_flight`` keys unanswered;
    * the link (a writer task) writes each frame half a round trip after the page sent
      it, in order, keeping the bot's pacing; a reader task notes each ``step`` on the
      page half a round trip after it is read;
    * the page draws each step through a :class:`PageClock`: when its ``step`` is on the
      page, or (predicting) a key the plan for it covers from the step it predicts, when
      pressed and the plan is in hand; a ``step`` that differs from its prediction is a
      :class:`BotError`.

    A predicting page does not send a key while a key before it may have ended the trial
    (a key whose result it cannot yet tell that could reach the goal): the offline loop
    never sends one, and a key past the end would not be stored. A trial ended by the
    study's step limit, which the bot does not know, can still leave keys sent past its
    end: they are taken back (never applied, not lost). The loop's figures are those of
    the offline loop for the same arrival times of the steps."""

    def __init__(self, bot: _Player, ws: ClientConnection, ep: _Book) -> None:
        assert bot.timed is not None
        assert bot.cfg.timing is not None
        assert bot.world is not None
        self.bot, self.ws, self.ep = bot, ws, ep
        self.trial, self.timing, self.world = bot.timed, bot.cfg.timing, bot.world
        self.page = self.timing.page
        self.half_ms = self.timing.rtt_ms / 2.0
        self.changed = asyncio.Event()  # a frame was read
        self.writes: deque[tuple[float, int | None, str]] = deque()  # (due ms, seq, text)
        self.wake_writer = asyncio.Event()
        self.writing = False  # the writer is in a send
        self.state: State | None = None  # a state read mid-trial: resync
        self.past_end: set[int] = set()  # keys written after the trial ended, unanswered
        self.held = False  # the next key waits: a key before it may have ended the trial

    # -- the loop ------------------------------------------------------------------------
    async def play(self) -> None:
        trial, tu = self.trial, self.trial.user
        reader = asyncio.create_task(self._reader())
        writer = asyncio.create_task(self._writer())
        try:
            # the keys a state left unacknowledged go again first, in order
            for q in self.ep.pending():
                self.bot.result.resent += 1
                trial.resent.add(q)
                self._write_key(q, trial.now_ms())
            while not self._over():
                self.changed.clear()  # a frame read from now on wakes the loop
                for task in (reader, writer):
                    if task.done():
                        task.result()  # raises what ended it
                if self.state is not None:
                    raise Resync(self.state)
                now = trial.now_ms()
                self._advance(now)
                if self._over():
                    break
                wake = self._send(now)
                timeout = 1.0 if wake is None else max(0.0, (wake - trial.now_ms()) / 1000.0)
                try:
                    await asyncio.wait_for(self.changed.wait(), timeout)
                except TimeoutError:
                    pass
            final = trial.final
            assert final is not None
            # the page draws the last step; what no key carries goes in the log
            await _until(trial, tu.drawn[final])
            rtt = None
            if final in trial.sent_ms and final in trial.arrived_ms:
                rtt = round(trial.arrived_ms[final] - trial.sent_ms[final], 3)
            self.ep.log.shown = Shown(seq=final, client_ms=trial.wall(tu.drawn[final]), rtt_ms=rtt)
            await self._drain(writer)
            await reader  # it ends once every key of the trial is answered
        finally:
            for task in (reader, writer):
                if not task.done():
                    task.cancel()
            await asyncio.gather(reader, writer, return_exceptions=True)

    def _over(self) -> bool:
        """The trial's last step is known, drawn, and every key before it answered."""
        final = self.trial.final
        if final is None or len(self.trial.user.drawn) <= final:
            return False
        return all(q in self.trial.steps for q in self.ep.sent if q <= final)

    def _advance(self, now: float) -> None:
        """Draw every step that can be drawn, and press every key pressed by ``now``."""
        trial, tu, world = self.trial, self.trial.user, self.world
        while True:
            d = len(tu.drawn)
            if trial.final is not None and d > trial.final:
                break
            if d == len(tu.presses):  # every step before key d is drawn: press it
                t = tu.next_press()
                assert t is not None
                tu.press(t)
            drawing = self._drawing(d)
            if drawing is None:
                break
            on_page, step = drawing
            start = trial.clock.begins(step.effect, step.action, on_page)
            while (t := tu.next_press(start)) is not None:
                tu.press(t)  # pressed before it is drawn: it waits behind it
            waiting = sum(1 for p in tu.presses[d + 1 :] if p <= start)
            drawn = trial.clock.draws(
                world, step.state_input, step.effect, step.action, waiting, start
            )
            tu.drawn_step(drawn, step.state_after, step.action == SWITCH)
        if trial.final is not None:
            return  # the trial is over: the user presses nothing more in it
        while (t := tu.next_press()) is not None and t <= now:
            tu.press(t)

    def _drawing(self, d: int) -> tuple[float, _Drawn] | None:
        """(when step ``d`` is on the page, the step) or None while that is unknown."""
        trial, tu, world = self.trial, self.trial.user, self.world
        key = tu.keys[d]
        plan = trial.plans.get(d) if self.page.predict else None
        name = KEYS[key]
        if plan is not None and name in plan[0]:
            if d not in trial.sent_ms:
                return None  # the game page draws only keys it has sent (keys.js predictNext)
            s = trial.before[d]
            s1 = int(world.next_state[s, key])
            reached = bool(world.goal_mask[tu.goal, s1])
            action = SWITCH if plan[0][name] == "switch" and not reached else KEEP
            s2 = int(world.switched[s1]) if action == SWITCH else s1
            step = _Drawn(int(world.effect[s, key]), action, s1, s2, reached)
            trial.predicted[d] = step
            if reached and trial.predicted_end is None:
                trial.predicted_end = d
            self.bot.result.predicted.setdefault(self.ep.id, {})[d] = [action, s2]
            self._check(d)
            return max(trial.sent_ms[d], plan[1]), step
        if self.page.predict and plan is None and d not in trial.steps:
            return None  # the plan for it comes with step d - 1
        if d not in trial.steps:
            return None
        return trial.arrived_ms[d], _from_step(world, trial.steps[d])

    def _check(self, seq: int) -> None:
        """A step drawn from the plan is the step the server sent for it."""
        guess, step = self.trial.predicted.get(seq), self.trial.steps.get(seq)
        if guess is None or step is None or _same(self.world, guess, step):
            return
        raise BotError(
            f"key {seq} of episode {self.ep.id}: the plan said {guess}, the server's step "
            f"is {step.model_dump_json(exclude_none=True)}",
            reason="play: a planned step differs from the server's",
        )

    def _ended_before(self, k: int) -> bool:
        """A key before ``k`` ended the trial, as far as the page can tell."""
        trial = self.trial
        ends = [q for q in (trial.final, trial.predicted_end) if q is not None]
        return any(q < k for q in ends)

    def _may_end_before(self, k: int) -> bool:
        """A key before ``k`` whose result the page cannot tell yet could reach the goal
        (whatever the assistant did after each)."""
        trial, tu, world = self.trial, self.trial.user, self.world
        b = max((q for q in trial.before if q <= k), default=None)
        if b is None:
            return True
        states = {trial.before[b]}
        for i in range(b, k):
            if i in trial.predicted:
                states = {trial.predicted[i].state_after}
                continue
            nxt: set[int] = set()
            for s in states:
                s1 = int(world.next_state[s, tu.keys[i]])
                if world.goal_mask[tu.goal, s1]:
                    return True
                nxt.update((s1, int(world.switched[s1])))
            states = nxt
        return False

    def _send(self, now: float) -> float | None:
        """Send every key whose time has come; when the next one is due (None: once a
        frame is read)."""
        trial, tu, page, bot = self.trial, self.trial.user, self.page, self.bot
        while True:
            k = max(self.ep.sent, default=-1) + 1
            if self._ended_before(k):
                return None
            if k >= len(tu.presses):
                return tu.next_press()  # when it is pressed, as far as is known now
            if bot.result.keys_sent >= bot.cfg.max_keys:
                raise BotError(
                    f"key budget of {bot.cfg.max_keys} spent", reason="play: key budget spent"
                )
            press = tu.presses[k]
            if page.predict:
                # sent as pressed, in order, with at most `in_flight` keys unanswered
                send = max(press, trial.sent_ms.get(k - 1, 0.0))
                if k >= page.in_flight:
                    oldest = k - page.in_flight
                    if oldest not in trial.arrived_ms:
                        return None
                    send = max(send, trial.arrived_ms[oldest])
                if self._may_end_before(k):
                    self.held = True
                    return None
                if self.held:  # it waited to know whether the trial goes on
                    send = max(send, now)
                    self.held = False
            else:
                # sent once the step before is drawn
                if len(tu.drawn) < k:
                    return None
                send = max(press, tu.drawn[k - 1] if k else tu.start_drawn)
            if send > now:
                return send
            self._send_key(k, send)

    def _send_key(self, k: int, send: float) -> None:
        """The page sends key ``k`` at ``send`` with what it says of its screen."""
        trial, tu, bot, ep = self.trial, self.trial.user, self.bot, self.ep
        key = KEYS[tu.keys[k]]
        trial.sent_ms[k] = send
        ep.sent[k] = key
        bot.last_input = tu.keys[k]
        bot.result.keys_sent += 1
        screen: dict[str, Any] = {
            "client_ms": trial.wall(tu.presses[k]),
            "seen": tu.seen_at_press[k],
            "queued": sum(1 for p in tu.presses[k + 1 :] if p <= send),
        }
        # what had finished drawing, and the round trip known, when it went out
        prev = tu.start_drawn if k == 0 else (tu.drawn[k - 1] if len(tu.drawn) >= k else None)
        if prev is not None and prev <= send:
            screen["shown_ms"] = trial.wall(prev)
        back = trial.arrived_ms.get(k - 1)
        if back is not None and back <= send:
            screen["rtt_ms"] = round(back - trial.sent_ms[k - 1], 3)
        # its keydown: pressed while the page could not send it (a step on its way or
        # drawing; predicting: `in_flight` keys unanswered), it waited in the queue
        waited = tu.presses[k] < send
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
        ep.screens[k] = screen  # a re-sent key carries what its first sending did
        self._write_key(k, send)
        if sum(1 for q in ep.log.downs if q not in ep.log.sent) >= MAX_INPUTS:
            for frame in ep.log.frames(ep.id):
                self._write(send, None, frame.model_dump_json(exclude_none=True))

    # -- the link ------------------------------------------------------------------------
    def _write_key(self, seq: int, at: float) -> None:
        frame = KeyFrame(
            type="key",
            episode=self.ep.id,
            seq=seq,
            key=cast(KeyName, self.ep.sent[seq]),
            **self.ep.screens.get(seq, {}),
        )
        self._write(at, seq, frame.model_dump_json(exclude_none=True))

    def _write(self, at: float, seq: int | None, text: str) -> None:
        """The page sends ``text`` at ``at``: the link writes it half a round trip later."""
        self.writes.append((at + self.half_ms, seq, text))
        self.wake_writer.set()

    def _resend_from(self, seq: int) -> None:
        """Send every unanswered key from ``seq`` on again, in order (after the server
        refused ``seq``: the later ones were refused as out of order)."""
        self.writes = deque(w for w in self.writes if w[1] is None or w[1] < seq)
        now = self.trial.now_ms()
        for q in sorted(self.ep.sent):
            if q >= seq and q not in self.trial.steps:
                self._write_key(q, now)

    async def _writer(self) -> None:
        try:
            await self._write_all()
        finally:
            self.changed.set()  # the loop sees why it ended

    async def _write_all(self) -> None:
        trial, bot = self.trial, self.bot
        while True:
            if not self.writes:
                self.wake_writer.clear()
                await self.wake_writer.wait()
                continue
            due, seq, text = self.writes[0]
            if seq is not None:  # keys keep the bot's pace (and slow down after too_fast)
                due = max(due, (bot.last_send + bot.pace_s - trial.origin) * 1000.0)
            wait = (due - trial.now_ms()) / 1000.0
            if wait > 0:
                self.wake_writer.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self.wake_writer.wait(), wait)
                continue  # the queue may have changed
            self.writes.popleft()
            if seq is not None:
                if seq not in self.ep.sent:  # taken back meanwhile
                    continue
                bot.last_send = time.perf_counter()
                trial.first_write.setdefault(seq, bot.last_send)
                bot.result.key_frames += 1
            self.writing = True
            try:
                await self.ws.send(text)
            finally:
                self.writing = False

    async def _drain(self, writer: asyncio.Task[None]) -> None:
        while (self.writes or self.writing) and not writer.done():
            await asyncio.sleep(0.005)
        if writer.done():
            writer.result()

    async def _reader(self) -> None:
        """Read frames until the trial's last key is answered (and every key sent past
        its end), or a ``state`` says to start over."""
        try:
            await self._read_all()
        finally:
            self.changed.set()  # the loop sees why it ended

    async def _read_all(self) -> None:
        trial, bot = self.trial, self.bot
        while True:
            frame = await bot._recv(self.ws)
            if isinstance(frame, State):
                if trial.final is not None:
                    bot.stashed_state = frame  # the next trial's: after this one
                else:
                    self.state = frame
                    self.changed.set()
                    return
            elif isinstance(frame, StepFrame) and frame.episode == self.ep.id:
                self._on_step(frame, time.perf_counter())
            elif isinstance(frame, ErrorFrame):
                self._on_error(frame)
            self.changed.set()
            final = trial.final
            if final is not None and not self.past_end:
                if all(q in trial.steps for q in self.ep.sent if q <= final):
                    return

    def _on_step(self, step: StepFrame, read: float) -> None:
        """The ``step`` of a key, read at ``read`` (``time.perf_counter()``)."""
        trial, bot = self.trial, self.bot
        seq = step.seq
        if seq in trial.steps:  # a key sent again: the engine is deterministic
            if _from_step(self.world, step) != _from_step(self.world, trial.steps[seq]):
                raise BotError(
                    f"key {seq} of episode {self.ep.id} sent again gave another step",
                    reason="play: a key sent again gave another step",
                )
            return
        trial.steps[seq] = step
        trial.arrived_ms[seq] = (read - trial.origin) * 1000.0 + self.half_ms
        mode = "HV".index(step.mode)
        trial.before[seq + 1] = self.world.state(step.x, step.y, mode)
        if step.plan is not None:
            trial.plans.setdefault(seq + 1, (step.plan, trial.arrived_ms[seq]))
        if seq in trial.first_write and seq not in trial.resent:
            bot.result.rtts.append((read - trial.first_write[seq]) * 1000.0)
        self._check(seq)
        if step.done:
            trial.final = seq
            # keys sent past the end (the step limit): never applied, taken back
            for q in [q for q in self.ep.sent if q > seq]:
                del self.ep.sent[q]
                self.ep.screens.pop(q, None)
                bot.result.keys_sent -= 1
                if q in trial.first_write:
                    self.past_end.add(q)
                bot.result.incidents.append(
                    f"episode {self.ep.id}: key {q} sent after the trial ended, taken back"
                )
            self.writes = deque(w for w in self.writes if w[1] is None or w[1] <= seq)

    def _on_error(self, error: ErrorFrame) -> None:
        """An error about a key: slow down and send again from a refused key; others
        are expected (a state follows) or end the bot."""
        ep, trial = self.ep, self.trial
        if error.episode not in (None, ep.id):
            return
        unanswered = [q for q in sorted(ep.sent) if q not in trial.steps]
        head = unanswered[0] if unanswered else None
        seq = error.seq
        if error.code in RETRY_LATER:
            seq = head if seq is None else seq
            if seq is not None and seq == head:
                self.bot._slow_down(error)
                self._resend_from(seq)
            return  # else: an answer to a key written before that re-send
        if seq is None:
            return  # about the connection: _recv's books have it
        if error.code is ErrorCode.SEQ_GAP:
            if seq == head:
                self._resend_from(seq)
            return
        if error.code in (ErrorCode.WRITE_FAILED, ErrorCode.UNREPLAYABLE):
            return  # a state follows
        if error.code is ErrorCode.EPISODE_OVER and seq in self.past_end:
            self.past_end.discard(seq)
            return
        if error.code is ErrorCode.SEQ_REPEAT and seq in trial.steps:
            return
        raise BotError(
            f"key {seq} of episode {ep.id} refused: {error.code.value}: {error.message}",
            reason=f"play: key refused {error.code.value}",
        )


async def _until(trial: TimedTrial, t_ms: float) -> None:
    wait = (t_ms - trial.now_ms()) / 1000.0
    if wait > 0:
        await asyncio.sleep(wait)


async def play_timed(bot: _Player, ws: ClientConnection, ep: _Book) -> None:
    """Play ``ep`` to its end on the timed user's clock, the keys a ``state`` left
    unacknowledged sent again first (docs/bots.md, "In time")."""
    if not ep.done:
        await _Page(bot, ws, ep).play()
    await send_log(ws, ep)


async def send_log(ws: ClientConnection, ep: _Book, *, again: bool = False) -> int:
    """Send ``ep``'s input log that is due (:meth:`InputLog.frames`); the frames sent."""
    frames = ep.log.frames(ep.id, again=again)
    for frame in frames:
        await ws.send(frame.model_dump_json(exclude_none=True))
    return len(frames)
