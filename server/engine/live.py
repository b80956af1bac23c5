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
from .screen import PAGE, TYPED_AHEAD, KeyTiming, PageTiming, UnseenRate, observe_key
from .users import Observation
from .world import BLOCKED, KEEP, N_INPUTS, ROTATE, SWITCH, WRONG_AXIS, World

__all__ = ["EpisodeOver", "LiveEpisode", "Plan", "StepRecord"]

#: The assistant's choice after each next input the page may draw by itself: input ->
#: (action, (q_keep, q_switch)). Keys that do nothing (along the wrong axis, into a wall)
#: have no entry: the page waits for the server's step for them.
Plan = dict[int, tuple[int, tuple[float, float]]]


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
        predict: bool = False,
    ) -> None:
        """``typed_ahead`` (one of :data:`TYPED_AHEAD`), ``reaction_ms`` and
        ``unseen_rate`` (the participant's, across its trials; a fresh one if None):
        what :meth:`step` does with a key chosen before a switch could be seen; ``page``
        how the page draws a step (when a switch comes into view); ``explorer``: this
        episode's exploration with a price (``explore.py``; the learned condition's),
        which may turn a KEEP into a SWITCH.

        ``predict``: the page draws a step the moment its key is pressed, from a plan
        the server sent ahead (docs/users.md, "Timing"). After every step (and
        at the start) :attr:`plan` holds the assistant's choice after each next input
        that moves or rotates the robot, and :meth:`step` takes that choice for such a
        key, whatever the key frame says: the page has already drawn it. The
        ``typed_ahead`` policy is then applied when the plan is made: ``price`` with the
        chance that the key after it comes within a reaction time of the step's drawing
        (the switch is drawn with the key's own move, at its press or, when the plan
        comes later, a round trip after the key before less the last interval between
        keys), unless the last key came without display facts (as :meth:`step` applies
        such a key as it comes); ``hold``, which reads the page's queue
        at the key, is refused, as is exploration (its draws are the step's own)."""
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
        if predict and typed_ahead == "hold":
            raise ValueError(
                "typed_ahead 'hold' reads the keys waiting on the page when a key is sent, "
                "which a planned step does not wait for: use 'price' or 'apply' with predict"
            )
        if predict and explorer is not None:
            raise ValueError("exploration is not available with planned steps (predict)")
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
        self._last_gap: float | None = None  # the time between the last two presses
        self._facts = False  # the last key came with display facts (KeyTiming)
        self.explorer = explorer
        self.predict = bool(predict)
        self.plan: Plan = self._make_plan() if self.predict else {}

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
        belief_max, belief, reached, ruled_out = self._belief_after(u)
        if ruled_out >= 0:
            self._ruled_out[ruled_out] = True
            self._any_ruled_out = True
        self.belief = belief
        planned = self.plan.get(u)
        if reached:
            a, q = KEEP, (0.0, 0.0)
        elif planned is not None:
            a, q = planned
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
        self._facts = timing is not None and (
            timing.queued is not None or timing.shown_prev_ms is not None
        )
        if timing is not None:
            before = (self.last_input, self.auto_switched, self._last_press) if self.t else None
            observe_key(self.unseen_rate, u, timing, before, self.reaction_ms)
            if timing.press_ms is not None and self._last_press is not None:
                self._last_gap = timing.press_ms - self._last_press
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
        self.plan = self._make_plan() if self.predict and not self.done else {}
        return rec

    def _belief_after(self, u: int) -> tuple[float, NDArray[np.float64], bool, int]:
        """(the belief's max before ``u``, the belief after it, whether ``u`` reaches the
        goal, the goal it rules out or -1), without changing the episode."""
        w = self.world
        s = self.state
        s1 = int(w.next_state[s, u])
        belief_max: float = max(self.belief.tolist())  # exactly belief.max(), for a few goals
        confident = belief_max >= self.predictor.features.confidence
        loglik = self.predictor.log_probs(s, self.ctx, confident)[:, u]
        g_here = int(w.goal_at[s1])
        reached = g_here == self.goal
        ruled_out = g_here if g_here >= 0 and not reached else -1
        excluded = self._ruled_out
        if ruled_out >= 0:
            excluded = excluded.copy()
            excluded[ruled_out] = True
        # Every later update too: once one goal is left, the clip would otherwise spread
        # 1 - MAX_BELIEF back onto the goals ruled out (they are the only "others").
        any_out = self._any_ruled_out or ruled_out >= 0
        belief = update_belief(self.belief, loglik, excluded=excluded if any_out else None)
        return belief_max, belief, reached, ruled_out

    def _make_plan(self) -> Plan:
        """The assistant's choice after each next input that moves or rotates the robot
        (see ``predict`` in the constructor)."""
        w = self.world
        s = self.state
        plan: Plan = {}
        # A planned step is drawn when its key is pressed, or once the step before is
        # back with the plan for it, if that is later: a round trip after the key before
        # was sent, less the interval between the two (taken as the last one).
        lag = max(0.0, self._rtt - (self._last_gap or 0.0))
        for u in range(N_INPUTS):
            e = int(w.effect[s, u])
            if e in (WRONG_AXIS, BLOCKED):
                continue
            _, belief, reached, _ = self._belief_after(u)
            if reached:
                plan[u] = (KEEP, (0.0, 0.0))
                continue
            s1 = int(w.next_state[s, u])
            d = self.assistant.decide(s1, self.ctx, u, e, belief)
            a, q = d.action, d.q
            if self.typed_ahead == "price" and a == SWITCH and self._facts:
                a, q = self._priced(q, s1, self.unseen_rate.p_before(self.reaction_ms + lag))
            plan[u] = (a, q)
        return plan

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
        return self._priced(q, s1, pi)

    def _priced(
        self, q: tuple[float, float], s1: int, pi: float
    ) -> tuple[int, tuple[float, float]]:
        """A switch weighed by the chance ``pi`` that the next key is already chosen (it
        then undoes the switch or is wasted along the old axis)."""
        w = self.world
        q_keep, q_switch = q
        undo = w.config.switch_cost + float(w.cost[int(w.switched[s1]), ROTATE])
        q_sw = (1.0 - pi) * q_switch + pi * (q_keep + undo)
        return (SWITCH if q_sw < q_keep - 1e-9 else KEEP), (q_keep, q_sw)
