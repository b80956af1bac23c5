"""Assistance by QMDP over the user model (ALGORITHMS.md section 4), against an independent
brute-force expectimax written from the formula."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from server.engine.assist import Assistant, Decision, expected_costs
from server.engine.featureset import FeatureSet
from server.engine.history import advance_context, encode_step, push_context
from server.engine.maps import MODE_H, MODE_V, load_map, parse_map
from server.engine.predictor import UserModel
from server.engine.trial import CTX_STEPS, encode_trial
from server.engine.values import expected_to_go, soft_values, takeover_values
from server.engine.world import (
    DOWN,
    KEEP,
    MOVED,
    N_INPUTS,
    RIGHT,
    ROTATE,
    ROTATED,
    SWITCH,
    UP,
    WRONG_AXIS,
    World,
)

L_CORRIDOR = "S...\n###.\n###1\n"  # right 3, then down 2
# From S, goal 1 is along the top row (H is right), goal 2 down the left column (V is).
FORK = "S..1\n.#..\n.#..\n2...\n"
# Several goals, slow cells and walls, small enough for exhaustive rollouts.
ROLLOUT_MAP = "1..~.2\n.#.~..\n..S..#\n~~.#..\n3....4\n"


def prior_model(world: World, beta: float = 2.0) -> UserModel:
    return UserModel(world, soft_values(world, beta=beta))


def test_direct_always_keeps() -> None:
    world = World(parse_map(L_CORRIDOR))
    direct = Assistant(world, "direct")
    timeopt = Assistant(world, "timeopt")
    corner = world.state(3, 0, MODE_H)
    b = np.ones(1)
    assert timeopt.decide(corner, 0, RIGHT, MOVED, b).action == SWITCH  # there is a reason
    for s in range(world.n_states):
        for u in range(N_INPUTS):
            d = direct.decide(s, 0, u, int(world.effect[s, u]), b)
            assert d == Decision(KEEP, (0.0, 0.0))


def test_timeopt_switches_at_the_corner_not_before() -> None:
    world = World(parse_map(L_CORRIDOR))
    a = Assistant(world, "timeopt")
    b = np.ones(1)
    actions = [a.decide(world.state(x, 0, MODE_H), 0, RIGHT, MOVED, b).action for x in range(4)]
    assert actions == [KEEP, KEEP, KEEP, SWITCH]
    # q compares the takeover values of the two modes: 6 (rotate by hand, then 2 moves)
    # against 1 (the switch) + 4
    d = a.decide(world.state(3, 0, MODE_H), 0, RIGHT, MOVED, b)
    assert d.q == pytest.approx((6.0, 5.0))
    # already in the right mode: keep; down the column: keep
    assert a.decide(world.state(3, 0, MODE_V), 0, ROTATE, ROTATED, b).action == KEEP
    assert a.decide(world.state(3, 1, MODE_V), 0, DOWN, MOVED, b).action == KEEP


def test_timeopt_keeps_when_both_modes_are_equally_good() -> None:
    # diagonal to the goal: one turn either way, so H and V are worth the same
    world = World(parse_map("S..\n...\n..1\n"))
    tk = takeover_values(world)
    a = Assistant(world, "timeopt")
    for m in (MODE_H, MODE_V):
        s = world.state(0, 0, m)
        assert tk.W[0, s] == tk.W[0, world.switched[s]]
        assert tk.mode_good[0, s]
        assert a.decide(s, 0, ROTATE, ROTATED, np.ones(1)).action == KEEP


def test_timeopt_follows_the_belief_weighted_mode_values() -> None:
    """At the start of FORK in H: for goal 1 a switch costs 3 more (W 6 vs 1 + 8), for
    goal 2 it saves 1 (W 8 vs 1 + 6): switch iff b(2) > 3/4."""
    world = World(parse_map(FORK))
    tk = takeover_values(world)
    s = world.state(0, 0, MODE_H)
    assert tk.W[:, s].tolist() == [6.0, 8.0]
    assert tk.W[:, world.switched[s]].tolist() == [8.0, 6.0]
    a = Assistant(world, "timeopt")
    for b2, want in [(0.0, KEEP), (0.5, KEEP), (0.74, KEEP), (0.76, SWITCH), (1.0, SWITCH)]:
        d = a.decide(s, 0, UP, WRONG_AXIS, np.array([1 - b2, b2]))
        assert d.action == want, b2
        assert d.q == pytest.approx(((1 - b2) * 6 + b2 * 8, (1 - b2) * 9 + b2 * 7))


def test_prior_with_horizon_zero_is_timeopt() -> None:
    world = World(parse_map(ROLLOUT_MAP))
    timeopt = Assistant(world, "timeopt")
    prior = Assistant(world, "prior", model=prior_model(world), horizon=0)
    rng = np.random.default_rng(0)
    n_switch = 0
    for _ in range(300):
        s = int(rng.integers(world.n_states))
        u = int(rng.integers(N_INPUTS))
        b = rng.dirichlet(np.ones(world.n_goals) * 0.5)
        d0 = timeopt.decide(s, 0, u, int(world.effect[s, u]), b)
        d1 = prior.decide(s, 0, u, int(world.effect[s, u]), b)
        assert d0.action == d1.action
        assert d0.q == pytest.approx(d1.q)
        n_switch += d0.action == SWITCH
    assert 0 < n_switch < 300


# -- brute-force expectimax ---------------------------------------------------------------


class Expectimax:
    """Section 4, written out: Q^0_g(xi, a) = C_r(a) + leaf_g(s_a),
    Q^h_g(xi, a) = C_r(a) + sum_u p(u | xi.a, g) [C(s_a, u) + min_a' Q^{h-1}_g(xi.a.u, a')],
    with the bracket's min replaced by 0 once u reaches g."""

    def __init__(self, world: World, model: UserModel, leaf: NDArray[np.float64]) -> None:
        self.world = world
        self.model = model
        self.leaf = leaf
        self.memory = model.memory
        self.c_sw = world.config.switch_cost

    def q(
        self,
        h: int,
        g: int,
        s: int,
        ctx: int,
        u: int,
        effect: int,
        a: int,
        confident: bool,
        dt: float,
    ) -> float:
        """Q^h_g of action a after input u (with effect, taking time dt) left the robot in
        s; ctx is the history before u (its trial counters advance with the step)."""
        s_a = int(self.world.switched[s]) if a == SWITCH else s
        step_time = dt + (self.world.config.t_auto if a == SWITCH else 0.0)
        ctx_a = advance_context(
            ctx,
            encode_step(u, effect, a),
            self.memory,
            step_time,
            self.model.features.trial_counters,
        )
        c_r = self.c_sw if a == SWITCH else 0.0
        if h == 0:
            return c_r + float(self.leaf[g, s_a])
        p = np.exp(self.model.log_probs(s_a, ctx_a, confident)[g])
        total = 0.0
        for u2 in range(N_INPUTS):
            r = self.world.step(s_a, u2)
            if self.world.goal_mask[g, r.state]:
                rest = 0.0
            else:
                rest = min(
                    self.q(h - 1, g, r.state, ctx_a, u2, r.effect, a2, confident, r.time)
                    for a2 in (KEEP, SWITCH)
                )
            total += p[u2] * (r.cost + rest)
        return c_r + total

    def decide_q(
        self, h: int, s: int, ctx: int, u: int, effect: int, b: NDArray[np.float64], conf: float
    ) -> tuple[float, float]:
        confident = bool(b.max() >= conf)
        w = self.world
        # the time of input u that left the robot in s: from any state it came from
        came = np.flatnonzero((w.next_state[:, u] == s) & (w.effect[:, u] == effect))
        dt = float(w.time[int(came[0]), u])
        out = []
        for a in (KEEP, SWITCH):
            out.append(
                sum(
                    b[g] * self.q(h, g, s, ctx, u, effect, a, confident, dt)
                    for g in range(self.world.n_goals)
                )
            )
        return out[0], out[1]


def random_nodes(
    world: World, rng: np.random.Generator, n: int, memory: int
) -> list[tuple[int, int, int, int, NDArray[np.float64]]]:
    """(s, ctx, u, effect, belief) as they arise: s = T(s_prev, u) off any goal, ctx a
    random history that often holds a switch."""
    live = np.flatnonzero(world.valid & (world.goal_at < 0))
    out: list[tuple[int, int, int, int, NDArray[np.float64]]] = []
    while len(out) < n:
        s_prev = int(rng.choice(live))
        u = int(rng.integers(N_INPUTS))
        s = int(world.next_state[s_prev, u])
        if world.goal_at[s] >= 0:
            continue
        ctx = 0
        for _ in range(int(rng.integers(0, memory + 1))):
            uu = int(rng.integers(N_INPUTS))
            ctx = push_context(
                ctx, encode_step(uu, int(rng.integers(4)), int(rng.integers(2))), memory
            )
        b = rng.dirichlet(np.ones(world.n_goals))
        if rng.random() < 0.4:  # confident beliefs too
            b = 0.8 * np.eye(world.n_goals)[int(rng.integers(world.n_goals))] + 0.2 * b
        out.append((s, ctx, u, int(world.effect[s_prev, u]), b))
    return out


@pytest.mark.parametrize("horizon", [1, 2, 3])
@pytest.mark.parametrize("kind", ["prior", "random_theta"])
def test_decide_equals_brute_force_expectimax(horizon: int, kind: str) -> None:
    world = World(parse_map(ROLLOUT_MAP))
    prior = soft_values(world, beta=2.0)
    rng = np.random.default_rng(100 + horizon)
    if kind == "prior":
        model = UserModel(world, prior)
        condition = "prior"
    else:
        fs = FeatureSet(memory=2)
        theta = rng.normal(0.0, 1.0, size=fs.size)
        model = UserModel(world, prior, features=fs, theta=theta)
        condition = "learned"
    tk = takeover_values(world)
    brute = Expectimax(world, model, np.where(world.goal_mask, 0.0, tk.W))
    assistant = Assistant(world, condition, model=model, horizon=horizon)
    n_nodes = {1: 25, 2: 12, 3: 4}[horizon]
    for s, ctx, u, e, b in random_nodes(world, rng, n_nodes, model.memory):
        if kind == "random_theta":  # some switches made earlier in the trial
            ctx += encode_trial(int(rng.integers(0, 10)), 0, 0, 0) * CTX_STEPS
        d = assistant.decide(s, ctx, u, e, b)
        want = brute.decide_q(horizon, s, ctx, u, e, b, model.features.confidence)
        assert d.q == pytest.approx(want, rel=1e-10, abs=1e-10)
        assert d.action == (SWITCH if want[1] < want[0] - 1e-9 else KEEP)
    # the history matters to a tilted model: the same node with another context differs
    if kind == "random_theta":
        # (at some of a few nodes: next to a goal a pending switch may not matter)
        with_switch = push_context(0, encode_step(RIGHT, MOVED, SWITCH), model.memory)
        differ = [
            not np.allclose(
                assistant.decide(s, 0, u, e, b).q, assistant.decide(s, with_switch, u, e, b).q
            )
            for s, _, u, e, b in random_nodes(world, rng, 5, model.memory)
        ]
        assert any(differ)


def test_soft_heuristic_equals_brute_force_with_the_expected_cost_leaf() -> None:
    world = World(parse_map(ROLLOUT_MAP))
    prior = soft_values(world, beta=2.0)
    model = UserModel(world, prior)
    # the soft leaf: the user's expected task cost to go under p_me, teleoperating alone
    to_go = expected_to_go(world, prior, world.cost[:, :, None])[:, :, 0]
    brute = Expectimax(world, model, np.where(world.goal_mask, 0.0, to_go))
    assistant = Assistant(world, "prior", model=model, horizon=2, heuristic="soft")
    rng = np.random.default_rng(5)
    for s, ctx, u, e, b in random_nodes(world, rng, 10, model.memory):
        want = brute.decide_q(2, s, ctx, u, e, b, 0.6)
        assert assistant.decide(s, ctx, u, e, b).q == pytest.approx(want, rel=1e-10)


def test_prior_switches_at_the_corner_and_a_fighting_model_keeps() -> None:
    world = World(parse_map(L_CORRIDOR))
    prior = soft_values(world, beta=2.0)
    corner = world.state(3, 0, MODE_H)
    b = np.ones(1)
    qmdp = Assistant(world, "prior", model=UserModel(world, prior), horizon=2)
    assert qmdp.decide(corner, 0, RIGHT, MOVED, b).action == SWITCH
    fs = FeatureSet(names=("fight",), memory=2)
    fighter = UserModel(world, prior, features=fs, theta=[14.0])
    # the model believes the user undoes a switch almost surely
    after_switch = push_context(0, encode_step(RIGHT, MOVED, SWITCH), 2)
    v_corner = world.switched[corner]
    assert math.exp(fighter.log_probs(int(v_corner), after_switch, False)[0, ROTATE]) > 0.95
    learned = Assistant(world, "learned", model=fighter, horizon=2)
    d = learned.decide(corner, 0, RIGHT, MOVED, b)
    assert d.action == KEEP
    assert d.q[1] > d.q[0]


def test_assistant_rejects_bad_arguments() -> None:
    world = World(load_map("tiny"))
    model = prior_model(world)
    with pytest.raises(ValueError, match="unknown condition 'magic'; valid: direct, timeopt"):
        Assistant(world, "magic")
    with pytest.raises(ValueError, match="unknown heuristic 'oracle'; valid: takeover, soft"):
        Assistant(world, "prior", model=model, heuristic="oracle")
    for h in (-1, 4):
        with pytest.raises(ValueError, match="horizon must be 0..3"):
            Assistant(world, "prior", model=model, horizon=h)
    for cond in ("prior", "learned"):
        with pytest.raises(ValueError, match="needs a user model"):
            Assistant(world, cond)
    with pytest.raises(ValueError, match="soft heuristic needs a user model"):
        Assistant(world, "direct", heuristic="soft")
    # timeopt ignores horizon and heuristic: it is H = 0 with the takeover values
    t = Assistant(world, "timeopt", model=model, horizon=3, heuristic="soft")
    assert (t.horizon, t.heuristic) == (0, "takeover")


def test_assistant_on_a_bundled_map_switches_sometimes() -> None:
    world = World(load_map("corridors"))
    a = Assistant(world, "prior", model=prior_model(world, beta=3.0), horizon=2)
    rng = np.random.default_rng(1)
    acts = [a.decide(s, ctx, u, e, b).action for s, ctx, u, e, b in random_nodes(world, rng, 60, 2)]
    assert KEEP in acts
    assert SWITCH in acts


@hypothesis_settings(max_examples=500, deadline=None)
@given(
    data=st.data(),
    goals=st.integers(1, 10),
    switch_cost=st.sampled_from([0.0, 0.5, 1.0, 2.75]),
)
def test_expected_costs_are_numpy_s_sums_of_products(
    data: st.DataObject, goals: int, switch_cost: float
) -> None:
    """The decision's two expectations, on lists below eight goals, are to the bit numpy's
    elementwise products summed by numpy (``np.add.reduce(b * q)``, left to right below
    eight numbers), on every CPU. BLAS's ``b @ q``, used from eight goals on, may fuse
    the multiply-adds (OpenBLAS does on AVX-512 CPUs): within a few ulps of the sum's
    magnitude of it, and the same floats from eight goals on."""
    raw = data.draw(st.lists(st.floats(0.0, 1.0), min_size=goals, max_size=goals))
    belief = np.array(raw) / (sum(raw) or 1.0)
    costs = st.floats(0.0, 1e4, allow_subnormal=False)
    keep = np.array(data.draw(st.lists(costs, min_size=goals, max_size=goals)))
    switch = np.array(data.draw(st.lists(costs, min_size=goals, max_size=goals)))
    got = expected_costs(belief, keep, switch, switch_cost)
    assert all(type(v) is float for v in got)
    blas = (float(belief @ keep), float(belief @ (switch_cost + switch)))
    if goals >= 8:
        assert got == blas
        return
    sums = (
        float(np.add.reduce(belief * keep)),
        float(np.add.reduce(belief * (switch_cost + switch))),
    )
    assert got == sums
    for value, q in zip(got, (keep, switch_cost + switch), strict=True):
        scale = float(np.abs(belief * q).sum())
        assert abs(value - float(belief @ q)) <= 4 * goals * np.finfo(float).eps * scale
