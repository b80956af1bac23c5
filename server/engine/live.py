"""One episode as a state machine: apply a key, get the step's full record.

This is the per-keypress work of the study server and of the simulator alike
(``run_episode`` drives it with a simulated user). It is deterministic given its inputs,
so a live episode can be rebuilt anywhere by replaying the keys it has seen: that is how
a reconnect that lands on another app process resumes at the same state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .assist import Assistant, RuleAwareOracle
from .explore import Explorer
from .history import advance_context, encode_step
from .oracle import ResponseOracle
from .predictor import UserModel, uniform_belief, update_belief
from .screen import PAGE, TYPED_AHEAD, KeyTiming, PageTiming, UnseenRate
from .users import Observation
from .world import KEEP, N_INPUTS, ROTATE, SWITCH, World

__all__ = ["EpisodeOver", "LiveEpisode", "StepRecord"]


class EpisodeOver(RuntimeError):
    """A key arrived after the episode ended (at the goal or at the step limit)."""


@dataclass(frozen=True, slots=True)
class StepRecord:
    """What one keypress did. ``state`` before the key, ``state_input`` after its direct
    effect, ``state_after`` after the robot's ``action``; ``belief`` after the key;
    ``q`` = (KEEP, SWITCH) expected costs the assistant compared; ``cost`` and ``time``
    include an automatic switch."""

    t: int
    state: int
    input: int
    effect: int
    state_input: int
    action: int
    state_after: int
    belief: NDArray[np.float64]
    belief_max_before: float
    q: tuple[float, float]
    cost: float
    time: float
    reached: bool
    done: bool


class LiveEpisode:
    """An episode in progress. ``goal`` is the user's true goal (the study knows it, the
    assistant does not); ``predictor`` is the model behind the goal belief."""

    def __init__(
        self,
        world: World,
        goal: int,
        assistant: Assistant | RuleAwareOracle | ResponseOracle,
        predictor: UserModel,
        *,
        max_steps: int | None = None,
        typed_ahead: str = "apply",
        reaction_ms: float = 250.0,
        unseen_rate: UnseenRate | None = None,
        page: PageTiming = PAGE,
        explorer: Explorer | None = None,
    ) -> None:
        """``typed_ahead`` (one of :data:`TYPED_AHEAD`), ``reaction_ms`` and
        ``unseen_rate`` (the participant's, across its trials; a fresh one if None):
        what :meth:`step` does with a key chosen before a switch could be seen; ``page``
        how the page draws a step (when a switch comes into view); ``explorer``: this
        episode's exploration with a price (``explore.py``; the learned condition's),
        which may turn a KEEP into a SWITCH."""
        if typed_ahead not in TYPED_AHEAD:
            raise ValueError(
                f"typed_ahead must be one of {', '.join(TYPED_AHEAD)}, got {typed_ahead!r}"
            )
        if not 0 <= goal < world.n_goals:
            raise ValueError(f"goal must be 0..{world.n_goals - 1}, got {goal}")
        if assistant.model is not None and assistant.memory != predictor.memory:
            raise ValueError(
                f"the assistant's model remembers {assistant.memory} steps and the "
                f"predictor {predictor.memory}: they must agree (one history context)"
            )
        model = assistant.model
        if model is not None and model.features.trial_counters != predictor.features.trial_counters:
            raise ValueError(
                "the assistant's model and the predictor read different trial counters: "
                "they must agree (one history context)"
            )
        self.world = world
        self.goal = goal
        self.assistant = assistant
        self.predictor = predictor
        self.max_steps = world.config.max_steps if max_steps is None else max_steps
        self.state = world.start_state
        self.ctx = 0
        self.belief = uniform_belief(world.n_goals)
        self.t = 0
        self.reached = False
        self.auto_switched = False
        self.last_input = -1
        self._ruled_out = np.zeros(world.n_goals, dtype=bool)
        self._any_ruled_out = False
        self.typed_ahead = typed_ahead
        self.reaction_ms = float(reaction_ms)
        self.unseen_rate = unseen_rate if unseen_rate is not None else UnseenRate()
        self.page = page
        self._last_press: float | None = None
        self._rtt = 0.0  # the latest round trip the page reported
        self.explorer = explorer

    @property
    def done(self) -> bool:
        return self.reached or self.t >= self.max_steps

    def observation(self) -> Observation:
        x, y, m = self.world.coords(self.state)
        return Observation(self.state, x, y, m, self.auto_switched, self.last_input, self.t)

    def step(self, u: int, *, timing: KeyTiming | None = None) -> StepRecord:
        """Apply user input ``u`` (0..4): direct effect, belief update, assistance.

        ``timing``: what the page said of the key (:class:`KeyTiming`), which the
        ``typed_ahead`` policy reads: ``hold`` makes no automatic switch after a key
        with keys waiting behind it; ``price`` also weighs every other switch by the
        chance ``pi`` that the next key is already chosen (then it undoes the switch or
        is wasted along the old axis): ``Q_switch' = (1 - pi) Q_switch + pi (Q_keep +
        c_sw + c(ROTATE))``, the form of :class:`RuleAwareOracle`. The record's ``q``
        is what was compared."""
        if self.done:
            raise EpisodeOver(f"the episode ended after {self.t} inputs")
        if not (isinstance(u, int | np.integer) and 0 <= u < N_INPUTS):
            raise ValueError(f"unknown input {u!r}: valid are 0..{N_INPUTS - 1}")
        u = int(u)
        w = self.world
        s = self.state
        s1, e = int(w.next_state[s, u]), int(w.effect[s, u])
        belief_max: float = max(self.belief.tolist())  # exactly belief.max(), for a few goals
        confident = belief_max >= self.predictor.features.confidence
        loglik = self.predictor.log_probs(s, self.ctx, confident)[:, u]
        g_here = int(w.goal_at[s1])
        reached = g_here == self.goal
        if g_here >= 0 and not reached:
            self._ruled_out[g_here] = True
            self._any_ruled_out = True
        # Every later update too: once one goal is left, the clip would otherwise spread
        # 1 - MAX_BELIEF back onto the goals ruled out (they are the only "others").
        excluded = self._ruled_out if self._any_ruled_out else None
        self.belief = update_belief(self.belief, loglik, excluded=excluded)
        if reached:
            a, q = KEEP, (0.0, 0.0)
        else:
            d = self.assistant.decide(s1, self.ctx, u, e, self.belief)
            a, q = d.action, d.q
            if self.typed_ahead != "apply":
                a, q = self._typed_ahead(a, q, s1, e, timing)
            if self.explorer is not None:
                a = self.explorer.choose(s1, self.t, a, self.belief)
        cost, time = float(w.cost[s, u]), float(w.time[s, u])
        s2 = s1
        if a == SWITCH:
            cost += w.config.switch_cost
            time += w.config.t_auto
            s2 = int(w.switched[s1])
        rec = StepRecord(
            t=self.t,
            state=s,
            input=u,
            effect=e,
            state_input=s1,
            action=a,
            state_after=s2,
            belief=self.belief,
            belief_max_before=belief_max,
            q=q,
            cost=cost,
            time=time,
            reached=reached,
            done=reached or self.t + 1 >= self.max_steps,
        )
        if timing is not None and u != self.last_input:
            gap = None
            if timing.press_ms is not None and self._last_press is not None:
                gap = timing.press_ms - self._last_press
            self.unseen_rate.observe(timing.unseen(self.reaction_ms, self.auto_switched), gap)
        if timing is not None:
            self._last_press = timing.press_ms
            if timing.rtt_prev_ms is not None:
                self._rtt = timing.rtt_prev_ms
        self.ctx = advance_context(
            self.ctx,
            encode_step(u, e, a),
            self.predictor.memory,
            time,
            self.predictor.features.trial_counters,
        )
        self.state, self.auto_switched, self.last_input = s2, a == SWITCH, u
        self.t += 1
        self.reached = reached
        return rec

    def _typed_ahead(
        self, a: int, q: tuple[float, float], s1: int, effect: int, timing: KeyTiming | None
    ) -> tuple[int, tuple[float, float]]:
        """The ``typed_ahead`` policy on the assistant's choice (see :meth:`step`). A key
        whose page said nothing of its timing (an old page, an untimed bot) is applied
        as it comes: there is no evidence that it was typed ahead."""
        if timing is None or (timing.queued is None and timing.shown_prev_ms is None):
            return a, q
        queued = bool(timing.queued)
        if self.typed_ahead == "hold":
            return (KEEP if queued else a), q
        w = self.world
        if queued:
            pi = 1.0
        elif timing.press_ms is None or timing.shown_prev_ms is None:
            pi = self.unseen_rate.p
        else:
            # when a switch made now would come into view, from this key's press: the
            # key waited for the step before to be drawn, went and came back, and the
            # page began the switch's turn (after the key's own move, or with it)
            wait = max(0.0, timing.shown_prev_ms - timing.press_ms)
            turn = self.page.switch_starts_ms(w, s1, effect)
            pi = self.unseen_rate.p_before(wait + self._rtt + turn + self.reaction_ms)
        q_keep, q_switch = q
        undo = w.config.switch_cost + float(w.cost[int(w.switched[s1]), ROTATE])
        q_sw = (1.0 - pi) * q_switch + pi * (q_keep + undo)
        return (SWITCH if q_sw < q_keep - 1e-9 else KEEP), (q_keep, q_sw)
