"""Assistance by user-robot cost minimisation under goal uncertainty (QMDP, section 4).

``Q^0_g(xi, a) = C_r(a) + W_g(s_a)`` where ``W`` is the heuristic cost to go when the next
event is a user input; for h >= 1

    Q^h_g(xi, a) = C_r(a) + sum_u p(u | xi.a, g) [C(s_a, u) + min_a' Q^{h-1}_g(xi.a.u, a')]

with ``min_a' Q = 0`` once u reaches g. The chosen action minimises ``sum_g b(g) Q^H_g``.
Within one goal the rollout does not depend on the belief (the belief's confidence is
frozen at the root), so per-node goal vectors are cached.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from .history import ContextInfo, advance_context, context_info, encode_step, push_context
from .maps import SLOW
from .predictor import UserModel
from .trial import TrialCounters
from .values import Takeover, expected_to_go, takeover_values
from .world import KEEP, N_INPUTS, ROTATE, SWITCH, World

__all__ = ["CONDITIONS", "HEURISTICS", "Assistant", "Decision", "RuleAwareOracle"]

CONDITIONS = ("direct", "timeopt", "prior", "learned")
HEURISTICS = ("takeover", "soft")
Condition = Literal["direct", "timeopt", "prior", "learned"]
_CACHE_LIMIT = 500_000


def expected_costs(
    belief: NDArray[np.float64],
    keep: NDArray[np.float64],
    switch: NDArray[np.float64],
    switch_cost: float,
) -> tuple[float, float]:
    """QMDP's two expectations over goals, ``b . Q_keep`` and ``b . (c_sw + Q_switch)``.

    Once per live key, for a few goals, numpy's calls cost more than the sums: below
    eight goals they run on Python floats, products added left to right from 0.0: to the
    bit numpy's ``np.add.reduce(belief * q)``, and BLAS's ``belief @ q`` where BLAS does
    not fuse multiply-adds (OpenBLAS on AVX-512 does: there they differ in the last
    bits; a test checks both). From eight goals on, BLAS's blocked sum is used as it is.
    """
    if belief.size >= _LIST_GOALS:
        return float(belief @ keep), float(belief @ (switch_cost + switch))
    q_keep = q_switch = 0.0
    for p, k, v in zip(belief.tolist(), keep.tolist(), switch.tolist(), strict=True):
        q_keep += p * k
        q_switch += p * (switch_cost + v)
    return q_keep, q_switch


_LIST_GOALS = 8


@dataclass(frozen=True, slots=True)
class Decision:
    """The chosen action and the belief-weighted expected cost of KEEP and SWITCH that
    the assistant compared (``q[a]``; zeros for ``direct``)."""

    action: int
    q: tuple[float, float]


class Assistant:
    """Chooses KEEP or SWITCH after each user input.

    condition: ``direct`` (always KEEP), ``timeopt`` (H = 0 with the takeover heuristic,
    i.e. time-optimal automatic switching), ``prior`` / ``learned`` (QMDP rolling out
    ``model`` for ``horizon`` inputs; prior is learned with theta = 0).
    heuristic: leaf value ``takeover`` (user moves optimally, robot switches) or
    ``soft`` (the user's expected cost to go under p_me, teleoperating alone).
    ``warm`` builds the model's tables up front, so that no keypress pays for them.
    """

    def __init__(
        self,
        world: World,
        condition: str,
        *,
        model: UserModel | None = None,
        horizon: int = 2,
        heuristic: str = "takeover",
        confidence: float | None = None,
        takeover: Takeover | None = None,
        warm: bool = True,
    ) -> None:
        if condition not in CONDITIONS:
            raise ValueError(f"unknown condition {condition!r}; valid: {', '.join(CONDITIONS)}")
        if heuristic not in HEURISTICS:
            raise ValueError(f"unknown heuristic {heuristic!r}; valid: {', '.join(HEURISTICS)}")
        if not 0 <= horizon <= 3:
            raise ValueError(f"horizon must be 0..3, got {horizon}")
        if condition in ("prior", "learned") and model is None:
            raise ValueError(f"condition {condition!r} needs a user model")
        self.world = world
        self.condition = condition
        self.model = model
        self.horizon = 0 if condition == "timeopt" else horizon
        self.heuristic = "takeover" if condition == "timeopt" else heuristic
        tk = takeover if takeover is not None else takeover_values(world)
        self.takeover = tk
        if self.heuristic == "takeover":
            leaf = tk.W
        else:
            if model is None:
                raise ValueError("the soft heuristic needs a user model")
            # the user's expected task cost to go under p_me (no more assistance), in the
            # same units as the rollout; p_me's own soft values are a softmin under the
            # user's fitted weights, not a cost
            leaf = expected_to_go(world, model.prior, world.cost[:, :, None])[:, :, 0]
        self._leaf = np.where(world.goal_mask, 0.0, leaf)
        self.memory = model.memory if model is not None else 2
        if confidence is None:
            confidence = model.features.confidence if model is not None else 0.6
        self.confidence = confidence
        self._c_sw = world.config.switch_cost
        self._cache: dict[tuple[int, int, object, bool], NDArray[np.float64]] = {}
        # p_me ignores the history: one cache entry per state instead of per context.
        self._history_free = model is None or model.is_prior
        # context code -> what decides a rollout from it (BoundFeatures.rollout_key)
        self._rkeys: dict[int, object] = {}
        self._keep_sw_steps = [
            [encode_step(u, e, a) for a in (KEEP, SWITCH)]
            for u in range(N_INPUTS)
            for e in range(4)
        ]
        # One input before the leaf: A1[s, g, u] = c(s, u) + min_a' Q^0_g(s.u, a'), 0 past
        # the goal. It depends on the state only, so the whole height-1 layer of the
        # rollout is one table per visible history: V1[s, g] = sum_u p(u|s, g) A1[s, g, u].
        nxt = world.next_state
        after = np.minimum(self._leaf[:, nxt], self._c_sw + self._leaf[:, world.switched[nxt]])
        after = np.where(world.goal_mask[:, nxt], 0.0, after)  # (G, S, U)
        self._A1 = np.ascontiguousarray(world.cost[:, None, :] + after.transpose(1, 0, 2))
        # one V1 table (S x G) per visible history, as many as the model keeps tables
        self._v1: OrderedDict[object, NDArray[np.float64]] = OrderedDict()
        self._v1_limit = model.max_tables if model is not None else 1
        # per-state rows as lists, for the height-2 loop (cheaper than numpy scalars)
        self._nxt: list[list[int]] = world.next_state.tolist()
        self._eff: list[list[int]] = world.effect.tolist()
        self._sw: list[int] = world.switched.tolist()
        self._mod = 64**self.memory
        # trial counters the model's features read: contexts then carry them, and each
        # push advances them with the step's time (the input's, plus t_auto for a switch)
        self._trial = (
            model.features.trial_counters
            if model is not None and not self._history_free
            else TrialCounters()
        )
        cfg = world.config
        self._t_auto = cfg.t_auto
        #: the time of the input that left the robot in s: per effect, the moved one by cell
        self._t_moved = np.where(world.cell_type == SLOW, cfg.t_slow, cfg.t_fast).tolist()
        self._t_other = (0.0, cfg.t_noop, cfg.t_noop, cfg.t_rot)  # by effect, MOVED unused
        if warm and model is not None and condition in ("prior", "learned"):
            # every table before the first keypress: ~30 ms on the maze
            if model.is_prior:
                self._v1_table(None)
            else:
                model.warm()
                bound = model.bound_features
                for info, conf in bound.histories()[: model.max_tables]:
                    self._v1_table(bound.history_key(info, conf), info, conf)

    # -- public -----------------------------------------------------------------------
    def decide(
        self, s: int, ctx: int, u: int, effect: int, belief: NDArray[np.float64]
    ) -> Decision:
        """Choose the action after input ``u`` (with ``effect``) moved the robot to ``s``.

        ``ctx`` is the history context before ``u`` (the user model's memory); ``belief``
        the goal posterior after ``u``.
        """
        if self.condition == "direct":
            return Decision(KEEP, (0.0, 0.0))
        world = self.world
        # max of a list: exactly np.max for a few goals, without numpy's dispatch
        confident = bool(max(belief.tolist()) >= self.confidence) and not self._history_free
        steps = self._keep_sw_steps[u * 4 + effect]
        if self.horizon == 0:
            vk = self._leaf[:, s]
            vs = self._leaf[:, world.switched[s]]
        elif self._trial.any:
            dt = self._t_moved[s] if effect == 0 else self._t_other[effect]
            ck = advance_context(ctx, steps[KEEP], self.memory, dt, self._trial)
            cs = advance_context(ctx, steps[SWITCH], self.memory, dt + self._t_auto, self._trial)
            vk = self._value(self.horizon, s, ck, confident)
            vs = self._value(self.horizon, int(world.switched[s]), cs, confident)
        else:
            ck = push_context(ctx, steps[KEEP], self.memory)
            cs = push_context(ctx, steps[SWITCH], self.memory)
            vk = self._value(self.horizon, s, ck, confident)
            vs = self._value(self.horizon, int(world.switched[s]), cs, confident)
        q_keep, q_switch = expected_costs(belief, vk, vs, self._c_sw)
        action = SWITCH if q_switch < q_keep - 1e-9 else KEEP
        return Decision(action, (q_keep, q_switch))

    # -- rollout ----------------------------------------------------------------------
    def _value(self, h: int, s: int, ctx: int, confident: bool) -> NDArray[np.float64]:
        """Per-goal expected cost from the moment after a robot action left the robot in
        ``s`` with history ``ctx``, rolling out ``h`` more user inputs."""
        # The next history's rollout key depends only on this one and the step pushed, and
        # it decides what the features see, so the value is a function of it: key on it,
        # not on the raw context (histories that differ only further back than any
        # feature reads share an entry).
        if self._history_free:
            rkey: object = 0
        else:
            rkey = self._rkeys.get(ctx)
            if rkey is None:
                assert self.model is not None
                rkey = self.model.bound_features.rollout_key(context_info(ctx))
                if len(self._rkeys) >= _CACHE_LIMIT:
                    self._rkeys.clear()
                self._rkeys[ctx] = rkey
        key = (h, s, rkey, confident)
        cached = self._cache.get(key)
        if cached is not None:
            return cached
        world = self.world
        assert self.model is not None
        if h == 1:
            if self._history_free:
                row: NDArray[np.float64] = self._v1_table(None)[s]
            else:
                hkey = self.model.history_key_of(ctx, confident)
                v1 = self._v1.get(hkey)
                if v1 is None:
                    v1 = self._v1_table(hkey, context_info(ctx), confident)
                row = v1[s]
            self._cache[key] = row
            return row
        p = np.exp(self.model.log_probs(s, ctx, confident))  # (G, U)
        nxt = world.next_state[s]  # (U,)
        cost = world.cost[s]  # (U,)
        if h == 2 and not self._history_free:
            # the children are height-1 nodes: one row of a V1 table each, read directly
            # (no rollout-cache entry per child); the same numbers as the general path
            mem_mod, row_of = self._mod, self._v1_row
            nxt_l, eff_l, sw_l = self._nxt[s], self._eff[s], self._sw
            keep_rows, switch_rows = [], []
            trial = self._trial
            for u in range(N_INPUTS):
                su = nxt_l[u]
                steps = self._keep_sw_steps[u * 4 + eff_l[u]]
                if trial.any:
                    dt = float(world.time[s, u])
                    ck = advance_context(ctx, steps[KEEP], self.memory, dt, trial)
                    cs = advance_context(ctx, steps[SWITCH], self.memory, dt + self._t_auto, trial)
                else:
                    ck = (ctx * 64 + steps[KEEP]) % mem_mod
                    cs = (ctx * 64 + steps[SWITCH]) % mem_mod
                keep_rows.append(row_of(su, ck, confident))
                switch_rows.append(row_of(sw_l[su], cs, confident))
            after = np.minimum(np.array(keep_rows), self._c_sw + np.array(switch_rows)).T
        else:
            after = self._children(h, s, ctx, confident)
        after = np.where(world.goal_mask[:, nxt], 0.0, after)
        out: NDArray[np.float64] = (p * (cost[None, :] + after)).sum(axis=1)
        if len(self._cache) >= _CACHE_LIMIT:
            self._cache.clear()
        self._cache[key] = out
        return out

    def _v1_row(self, s: int, ctx: int, confident: bool) -> NDArray[np.float64]:
        """``V1[s, g]`` of history ``ctx``: a height-1 node's value."""
        assert self.model is not None
        hkey = self.model.history_key_of(ctx, confident)
        v1 = self._v1.get(hkey)
        if v1 is None:
            v1 = self._v1_table(hkey, context_info(ctx), confident)
        else:
            self._v1.move_to_end(hkey)
        row: NDArray[np.float64] = v1[s]
        return row

    def _children(self, h: int, s: int, ctx: int, confident: bool) -> NDArray[np.float64]:
        """``after[g, u]``: the best of KEEP and SWITCH after each input u from ``s``."""
        world = self.world
        after = np.empty((world.n_goals, N_INPUTS))
        nxt = world.next_state[s]
        eff = world.effect[s]
        trial, mem = self._trial, self.memory
        for u in range(N_INPUTS):
            su = int(nxt[u])
            steps = self._keep_sw_steps[u * 4 + int(eff[u])]
            if trial.any:
                dt = float(world.time[s, u])
                ck = advance_context(ctx, steps[KEEP], mem, dt, trial)
                cs = advance_context(ctx, steps[SWITCH], mem, dt + self._t_auto, trial)
            else:
                ck = push_context(ctx, steps[KEEP], mem)
                cs = push_context(ctx, steps[SWITCH], mem)
            vk = self._value(h - 1, su, ck, confident)
            vs = self._value(h - 1, int(world.switched[su]), cs, confident)
            after[:, u] = np.minimum(vk, self._c_sw + vs)
        return after

    def _v1_table(
        self, hkey: object, info: ContextInfo | None = None, confident: bool = False
    ) -> NDArray[np.float64]:
        """``V1[s, g]`` for one visible history (``None``: p_me, which has none)."""
        v1 = self._v1.get(hkey)
        if v1 is not None:
            self._v1.move_to_end(hkey)
        else:
            assert self.model is not None
            if hkey is None:
                logp = np.asarray(self.model.prior.log_policy).transpose(1, 0, 2)
            else:
                assert info is not None
                logp = self.model.table(info, confident)
            v1 = np.ascontiguousarray((np.exp(logp) * self._A1).sum(axis=2))
            if len(self._v1) >= self._v1_limit:
                self._v1.popitem(last=False)
            self._v1[hkey] = v1
        return v1


class RuleAwareOracle:
    """A calibration policy that knows a population's fight rule (not a study condition).

    ``rule(recent)`` is the probability that the user undoes an automatic switch that
    came after its inputs ``recent`` (this trial's, most recent first: the input just
    made, then the ones in ``ctx``), e.g. :meth:`OwnerUser.fight_rate`. The oracle takes
    time-optimal switching (``timeopt``) and prices in the fight: a switch undone with
    probability rho costs ``rho (c_sw + c(ROTATE) + Q_keep) + (1 - rho) Q_switch``, and
    it switches only where that is below ``Q_keep``. ``ctx`` holds ``memory`` steps, so
    the rule sees up to ``memory + 1`` inputs back (the default 2: 3 inputs)."""

    model: UserModel | None = None

    def __init__(
        self,
        world: World,
        rule: Callable[[Sequence[int]], float],
        *,
        memory: int = 2,
        takeover: Takeover | None = None,
        condition: str = "oracle",
    ) -> None:
        self.world = world
        self.rule = rule
        self.memory = memory
        self.condition = condition
        self._timeopt = Assistant(world, "timeopt", takeover=takeover)
        self._c_sw = world.config.switch_cost

    def decide(
        self, s: int, ctx: int, u: int, effect: int, belief: NDArray[np.float64]
    ) -> Decision:
        q_keep, q_switch = self._timeopt.decide(s, ctx, u, effect, belief).q
        info = context_info(ctx)
        rho = float(self.rule([u, *(info.u(j) for j in range(1, info.n_steps + 1))]))
        undo = self._c_sw + float(self.world.cost[int(self.world.switched[s]), ROTATE])
        q_sw = (1.0 - rho) * q_switch + rho * (q_keep + undo)
        action = SWITCH if q_sw < q_keep - 1e-9 else KEEP
        return Decision(action, (q_keep, q_sw))
