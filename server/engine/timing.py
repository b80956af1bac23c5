"""Simulated users in time: when keys are pressed, what the user had seen, and the link.

The idealised simulator (:func:`~server.engine.episode.run_episode`) lets a user choose
every key after it has seen the result of the key before. A worker in a browser does not:
it taps 4 to 8 times a second along a corridor, needs about a quarter of a second to take
in a change on the screen, and its keys travel to the server and back while the page
animates each step. This module plays an episode on a clock (docs/users.md, "Timing"):

* **The page** (:class:`PageTiming`, the constants of static/game/animation.js and
  keys.js; tests/test_js_limits.py checks that they agree) sends one key at a time: a key
  pressed while a key is in flight or a step is drawing waits in its queue. A step is
  drawn when it arrives: the move (140 ms, a slow cell 420 ms) or the rotation (160 ms),
  then an automatic switch's turn (550 ms). The next key goes when the drawing ends.
* **The link** (``rtt_ms``): a key reaches the server half a round trip after it is sent
  and its step is back on the page a whole round trip after (with ``rtt_spread`` of
  log-normal jitter per key).
* **The user** (:class:`TimingModel`) presses its next key ``key_ms`` after the last one
  along a straight run (log-normal with ``spread``), and ``decide_ms`` later where it
  decides: where the key it means to press is not the one before, or where an automatic
  switch has just come into view. It chooses each key from what it had seen
  ``reaction_ms`` before the press: the last step whose drawing had ended by then, with
  its own keys pressed since applied as it expects them to act (direct control, no
  switch); an automatic switch is in view from the moment its turn begins (the halo and
  the robot turning by itself), not only once the turn has ended. So whether a key was
  typed ahead of a switch *emerges* from the user's speed
  and the latency. It presses no key while ``ahead`` of its keys are unseen (then it
  waits for the oldest to be drawn and taken in), so the page's queue never overflows.

Pure and deterministic: the same ``rng`` gives the same episode. The user's key choices
use the same per-press random streams as the idealised runner, and the timing draws a
stream of its own, so conditions keep common random numbers.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from .assist import Assistant, RuleAwareOracle
from .episode import EpisodeLog
from .live import LiveEpisode
from .oracle import ResponseOracle
from .predictor import UserModel
from .screen import PAGE, KeyTiming, PageClock, PageTiming, UnseenRate
from .users import Observation
from .values import soft_values
from .world import SWITCH, World

__all__ = ["TimedUser", "TimingModel", "in_view_ms", "run_timed_episode", "unseen_keys"]


def _ms(name: str, value: object, low: float, high: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number of milliseconds, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and low <= v <= high):
        raise ValueError(f"{name} must be in [{low:g}, {high:g}], got {value!r}")
    return v


@dataclass(frozen=True)
class TimingModel:
    """A simulated user's pace and the link it plays over (docs/users.md, "Timing").

    The defaults are human figures (docs/users.md, "Timing", gives the sources): 200 ms
    between keys along a straight run (a keystroke of an average typist in the
    keystroke-level model; 4 to 8 keys a second along a corridor), a simple reaction time
    of 250 ms, and 750 ms more where the user decides (between a choice reaction, about
    300 ms more than a simple one for two to four alternatives, and the keystroke-level
    model's 1.35 s of mental preparation). How often a key after a switch is typed ahead
    depends steeply on ``decide_ms`` (docs/results.md has the table): measure it on your
    own workers (docs/data.md, "What the worker saw"). ``rtt_ms`` is 0 by default: set it
    to the link's round trip (MTurk workers are 50 to 300 ms from a server)."""

    key_ms: float = 200.0
    decide_ms: float = 750.0
    reaction_ms: float = 250.0
    spread: float = 0.25
    rtt_ms: float = 0.0
    rtt_spread: float = 0.1
    ahead: int = 4
    page: PageTiming = field(default_factory=PageTiming)

    def __post_init__(self) -> None:
        _ms("key_ms", self.key_ms, 1.0, 60_000.0)
        _ms("decide_ms", self.decide_ms, 0.0, 60_000.0)
        _ms("reaction_ms", self.reaction_ms, 0.0, 10_000.0)
        _ms("rtt_ms", self.rtt_ms, 0.0, 10_000.0)
        _ms("spread", self.spread, 0.0, 2.0)
        _ms("rtt_spread", self.rtt_spread, 0.0, 2.0)
        cap = self.page.queue + 1
        if isinstance(self.ahead, bool) or not isinstance(self.ahead, int):
            raise ValueError(f"ahead must be an integer, got {self.ahead!r}")
        if not 1 <= self.ahead <= cap:
            raise ValueError(
                f"ahead must be 1..{cap} (one key in flight and {self.page.queue} waiting "
                f"on the page), got {self.ahead}"
            )

    def scaled(self, factor: float) -> TimingModel:
        """The same user ``factor`` times as slow: every interval between its keys (along
        a run and where it decides) multiplied. Its reaction time, the link and the page
        stay: a faster typist does not see faster."""
        return TimingModel(
            key_ms=self.key_ms * factor,
            decide_ms=self.decide_ms * factor,
            reaction_ms=self.reaction_ms,
            spread=self.spread,
            rtt_ms=self.rtt_ms,
            rtt_spread=self.rtt_spread,
            ahead=self.ahead,
            page=self.page,
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class _Clock:
    """The timing's own random stream: one generator per press (and per key's link), so a
    recomputed interval draws the same numbers."""

    def __init__(self, base: int) -> None:
        self.base = base

    def lognormal(self, what: int, index: int, sigma: float) -> float:
        if sigma == 0.0:
            return 1.0
        g = np.random.Generator(np.random.PCG64([self.base, what, index]))
        return float(math.exp(sigma * g.standard_normal()))


class TimedUser:
    """A simulated user on a clock: when it presses its next key and which, from the
    steps it has seen drawn (see the module's docstring). The offline runner
    (:func:`run_timed_episode`) and the bots (server/bots/timed.py, in real time over
    the protocol) both drive it: tell it each step's drawing (:meth:`drawn_step`), ask
    when the next key comes (:meth:`next_press`), and press it (:meth:`press`).

    ``base`` seeds its random streams: the key choices use the same per-press streams
    as the idealised runner (``PCG64([base, m])`` for press ``m``)."""

    def __init__(
        self, user: object, world: World, goal: int, timing: TimingModel, base: int
    ) -> None:
        self.user, self.world, self.goal, self.timing = user, world, goal, timing
        self.base = base
        self._clock = _Clock(base)
        self.presses: list[float] = []  # press time of key m (keys go in press order)
        self.keys: list[int] = []
        self.drawn: list[float] = []  # drawn[k]: when step k's result finished drawing
        self.after: list[int] = [world.start_state]  # after[k + 1]: state after step k
        self.switched: list[bool] = []
        self.seen_at_press: list[int] = []
        self.start_drawn = 0.0
        # where the user decides: the best key for its goal is not the one it just pressed
        self._best = np.argmax(soft_values(world).log_policy[goal], axis=-1)

    def drawn_step(self, at: float, state_after: int, switched: bool) -> None:
        """The page finished drawing the next step at ``at``: the robot in
        ``state_after``, after an automatic switch or not."""
        self.drawn.append(at)
        self.after.append(int(state_after))
        self.switched.append(bool(switched))

    def last_drawn_by(self, t: float) -> int:
        """The last step whose drawing had ended by ``t`` (-1: only the start)."""
        j = len(self.drawn) - 1
        while j >= 0 and self.drawn[j] > t:
            j -= 1
        return j

    def _last_in_view_by(self, t: float) -> int:
        """The last step the user could know by ``t``: a switch once its turn had begun
        (its halo and the robot turning by itself), any other step once drawn."""
        sw = self.timing.page.switch_ms
        j = len(self.drawn) - 1
        while j >= 0 and self.drawn[j] - (sw if self.switched[j] else 0.0) > t:
            j -= 1
        return j

    def _perceived(self, m: int, at: float) -> tuple[int, bool]:
        """(the state the user believes the robot in, a switch just seen) for key ``m``
        chosen at ``at``: the last step in view a reaction time before, then its own
        keys since, applied by direct control."""
        j = self._last_in_view_by(at - self.timing.reaction_ms)
        s = self.after[j + 1]
        for i in range(j + 1, m):
            s = int(self.world.next_state[s, self.keys[i]])
        return s, j >= 0 and self.switched[j] and m == j + 1

    def next_press(self, limit: float = math.inf) -> float | None:
        """When the next key is pressed, or None when that is not before ``limit`` or
        depends on a step not drawn yet (what the user would see by then is unknown)."""
        tm = self.timing
        m = len(self.presses)
        prev = self.presses[m - 1] if m else self.start_drawn + tm.reaction_ms
        t = prev + tm.key_ms * self._clock.lognormal(0, m, tm.spread)
        # no more than `ahead` keys whose result the user has not taken in
        if m >= tm.ahead:
            oldest = m - tm.ahead
            if oldest >= len(self.drawn):
                return None
            t = max(t, self.drawn[oldest] + tm.reaction_ms)
        if t >= limit:
            return None
        s, fresh_switch = self._perceived(m, t)
        last = self.keys[m - 1] if m else -1
        if int(self._best[s]) != last or fresh_switch:
            t += tm.decide_ms * self._clock.lognormal(1, m, tm.spread)
            if t >= limit:
                return None
        return t

    def press(self, t: float) -> int:
        """Press the next key at ``t``: the user's choice from what it had in view."""
        m = len(self.presses)
        s, fresh_switch = self._perceived(m, t)
        last = self.keys[m - 1] if m else -1
        x, y, mode = self.world.coords(s)
        obs = Observation(s, x, y, mode, fresh_switch, last, m)
        step_rng = np.random.Generator(np.random.PCG64([self.base, m]))
        u = int(self.user.act(obs, step_rng))  # type: ignore[attr-defined]
        self.keys.append(u)
        self.presses.append(t)
        self.seen_at_press.append(self.last_drawn_by(t))
        return u


def run_timed_episode(
    world: World,
    user: object,
    goal: int,
    assistant: Assistant | RuleAwareOracle | ResponseOracle,
    predictor: UserModel,
    rng: np.random.Generator,
    timing: TimingModel,
    *,
    max_steps: int | None = None,
    typed_ahead: str = "apply",
    unseen_rate: UnseenRate | None = None,
) -> EpisodeLog:
    """Play one trial on the clock of ``timing`` (see the module's docstring).

    ``typed_ahead`` and ``unseen_rate`` are the live episode's (:class:`LiveEpisode`):
    how assistance treats keys chosen before a switch could be seen, and the
    participant's running estimate of how often that happens (one per participant)."""
    live = LiveEpisode(
        world,
        goal,
        assistant,
        predictor,
        max_steps=max_steps,
        typed_ahead=typed_ahead,
        reaction_ms=timing.reaction_ms,
        unseen_rate=unseen_rate,
        page=timing.page,
        predict=timing.page.predict,
    )
    user.begin_trial(world, goal)  # type: ignore[attr-defined]
    tu = TimedUser(user, world, goal, timing, int(rng.integers(2**63)))
    sent_at: list[float] = []
    rtts: list[float] = []
    queued: list[int] = []
    recs = []
    beliefs = [live.belief]

    page = timing.page
    answered: list[float] = []  # when step k's answer was back on the page
    clock = PageClock(page, tu.start_drawn)
    k = 0
    while not live.done:
        ready = tu.drawn[k - 1] if k else tu.start_drawn  # key k goes once step k-1 is drawn
        while len(tu.presses) <= k:
            t = tu.next_press()
            assert t is not None
            tu.press(t)
        if page.predict:
            # sent as pressed, in order, with at most `in_flight` keys unanswered
            send = max(tu.presses[k], sent_at[-1] if sent_at else 0.0)
            if k >= page.in_flight:
                send = max(send, answered[k - page.in_flight])
        else:
            send = max(tu.presses[k], ready)
        # keys pressed before key k goes out wait behind it
        while (t := tu.next_press(send)) is not None:
            tu.press(t)
        behind = sum(1 for p in tu.presses[k + 1 :] if p <= send)
        rtt = timing.rtt_ms * tu._clock.lognormal(2, k, timing.rtt_spread)
        planned = tu.keys[k] in live.plan
        # what the key frame says: a predicting page sends a key before the step before
        # it is drawn, or back, and then says neither (static/game/keys.js facts())
        rec = live.step(
            tu.keys[k],
            timing=KeyTiming(
                press_ms=tu.presses[k],
                shown_prev_ms=ready if ready <= send else None,
                queued=behind,
                rtt_prev_ms=rtts[-1] if rtts and answered[-1] <= send else None,
            ),
        )
        recs.append(rec)
        beliefs.append(rec.belief)
        sent_at.append(send)
        rtts.append(rtt)
        queued.append(behind)
        answered.append(send + rtt)
        if page.predict:
            # drawn once sent, the step before drawn, and the plan in hand (it came
            # with the step before); a key without a plan entry when its own step is back
            plan_at = (answered[k - 1] if k else tu.start_drawn) if planned else send + rtt
            on_page = max(send, plan_at)  # the game page draws only keys it has sent
        else:
            on_page = send + rtt
        start = clock.begins(rec.effect, rec.action, on_page)
        while (t := tu.next_press(start)) is not None:
            tu.press(t)
        waiting = sum(1 for p in tu.presses[k + 1 :] if p <= start)
        drawn = clock.draws(world, rec.state_input, rec.effect, rec.action, waiting, start)
        tu.drawn_step(drawn, rec.state_after, rec.action == SWITCH)
        k += 1
    user.end_trial(reached=live.reached)  # type: ignore[attr-defined]
    n = len(recs)
    shown_prev = np.array([tu.start_drawn, *tu.drawn[: n - 1]], dtype=np.float64)
    return EpisodeLog.from_records(
        goal,
        assistant.condition,
        predictor.version,
        recs,
        beliefs,
        reached=live.reached,
        press_ms=np.asarray(tu.presses[:n], dtype=np.float64),
        seen=np.asarray(tu.seen_at_press[:n], dtype=np.intp),
        shown_prev_ms=shown_prev,
        queued=np.asarray(queued, dtype=np.intp),
        rtt_prev_ms=np.array([math.nan, *rtts[: n - 1]], dtype=np.float64),
    )


def in_view_ms(log: EpisodeLog, page: PageTiming = PAGE) -> np.ndarray:
    """Per input t of a timed record: when step t-1 came into view (for t = 0 the trial's
    start): when its drawing ended, or for an automatic switch when its turn began
    (``page.switch_ms`` before the end). NaN where the page did not say."""
    if log.shown_prev_ms is None:
        return np.full(log.n_steps, np.nan)
    prev_switch = np.concatenate([[False], log.actions[:-1] == SWITCH])
    return np.asarray(log.shown_prev_ms - np.where(prev_switch, page.switch_ms, 0.0))


def unseen_keys(log: EpisodeLog, reaction_ms: float, page: PageTiming = PAGE) -> np.ndarray:
    """Per input of a timed record: pressed before the previous step (for the first
    input, the trial's start) had been in view for ``reaction_ms``, so chosen without it.
    All False for a record without timing."""
    if log.press_ms is None or log.shown_prev_ms is None:
        return np.zeros(log.n_steps, dtype=bool)
    with np.errstate(invalid="ignore"):
        return np.asarray(log.press_ms < in_view_ms(log, page) + reaction_ms)
