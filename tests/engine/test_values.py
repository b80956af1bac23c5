"""Soft values of direct teleoperation (ALGORITHMS.md section 2) and the "robot takes over"
Dijkstra values (section 4), checked against independent brute-force computations that
use nothing but ``World.step``."""

from __future__ import annotations

import heapq
import math

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.special import logsumexp

from server.engine.maps import MODE_H, MODE_V, bundled_maps, load_map, parse_map
from server.engine.values import SoftValueError, expected_to_go, soft_values, takeover_values
from server.engine.world import MOVED, N_INPUTS, ROTATE, StepResult, World, WorldConfig

Table = dict[tuple[int, int], StepResult]

# An L-shaped corridor: right along the top row, then down the right column.
L_CORRIDOR = "S...\n###.\n###1\n"


def step_table(world: World) -> Table:
    """World.step for every (state, input), computed once (the brute force is slow)."""
    return {(s, u): world.step(s, u) for s in range(world.n_states) for u in range(N_INPUTS)}


def user_dijkstra(world: World, table: Table, g: int) -> NDArray[np.float64]:
    """Hard shortest user cost to goal g with every input (moves and rotations)."""
    into: dict[int, list[tuple[int, float]]] = {s: [] for s in range(world.n_states)}
    for (s, _u), r in table.items():
        if r.state != s:
            into[r.state].append((s, r.cost))
    return _reverse_dijkstra(world, into, g)


def _reverse_dijkstra(
    world: World, into: dict[int, list[tuple[int, float]]], g: int
) -> NDArray[np.float64]:
    dist = np.full(world.n_states, np.inf)
    heap: list[tuple[float, int]] = []
    for x, y in [world.map.goals[g]]:
        for m in (MODE_H, MODE_V):
            s = (y * world.width + x) * 2 + m
            dist[s] = 0.0
            heap.append((0.0, s))
    heapq.heapify(heap)
    while heap:
        d, s = heapq.heappop(heap)
        if d > dist[s]:
            continue
        for p, c in into[s]:
            if d + c < dist[p]:
                dist[p] = d + c
                heapq.heappush(heap, (d + c, p))
    return dist


def brute_force_soft_value(
    world: World, table: Table, g: int, start: int, beta: float, margin: float
) -> float:
    """-(1/beta) log of the sum, over every input sequence from ``start`` that enters goal
    g for the first time at its end, of exp(-beta * cost(sequence)).

    Depth-first enumeration of all five inputs at every node. A branch is dropped when
    even its cheapest completion has ``beta * (cost + D(s) - D(start)) > margin`` (D is
    the hard shortest cost-to-go, a lower bound on any completion), i.e. when every
    sequence through it weighs less than exp(-margin) relative to the best one.
    """
    D = user_dijkstra(world, table, g)
    base = float(D[start])
    total = 0.0
    stack: list[tuple[int, float]] = [(start, 0.0)]
    while stack:
        s, c = stack.pop()
        for u in range(N_INPUTS):
            r = table[(s, u)]
            c2 = c + r.cost
            if world.goal_mask[g, r.state]:
                total += math.exp(-beta * (c2 - base))
            elif beta * (c2 + D[r.state] - base) <= margin:
                stack.append((r.state, c2))
    return base - math.log(total) / beta


@pytest.mark.parametrize(
    ("text", "beta", "margin"),
    [
        ("S.1\n", 2.5, 30.0),  # a 3x1 corridor
        ("S.\n.1\n", 3.0, 30.0),  # 2x2: one rotation is needed
        ("; mode: V\nS.\n.1\n", 3.0, 30.0),  # the same, starting in the other mode
        ("S~1\n", 2.5, 30.0),  # a slow cell on the way
        (load_map("tiny").to_text(), 4.0, 32.0),
    ],
)
def test_soft_values_equal_brute_force_enumeration(text: str, beta: float, margin: float) -> None:
    world = World(parse_map(text))
    table = step_table(world)
    sv = soft_values(world, beta=beta)
    hard = []
    for g in range(world.n_goals):
        want = brute_force_soft_value(world, table, g, world.start_state, beta, margin)
        assert sv.V[g, world.start_state] == pytest.approx(want, abs=1e-6)
        hard.append(user_dijkstra(world, table, g)[world.start_state])
    # the soft value is strictly below the hard one by more than the tolerance: the test
    # would notice a solver that returned shortest paths
    assert np.all(np.asarray(hard) - sv.V[:, world.start_state] > 1e-4)


def test_brute_force_other_start_states_on_tiny() -> None:
    world = World(load_map("tiny"))
    table = step_table(world)
    sv = soft_values(world, beta=4.0)
    for x, y, m in [(0, 2, MODE_V), (2, 1, MODE_H), (3, 1, MODE_H)]:
        s = world.state(x, y, m)
        for g in range(world.n_goals):
            want = brute_force_soft_value(world, table, g, s, 4.0, 32.0)
            assert sv.V[g, s] == pytest.approx(want, abs=1e-6)


@pytest.mark.parametrize("name", bundled_maps())
@pytest.mark.parametrize("beta", [0.81, 0.9, 1.0, 1.01, 3.0])
def test_bellman_residual_is_zero(name: str, beta: float) -> None:
    world = World(load_map(name))
    sv = soft_values(world, beta=beta)
    V, cost, nxt = sv.V, world.cost, world.next_state
    live = np.isfinite(V) & ~world.goal_mask
    assert live[:, world.start_state].all()
    Q = cost[None] + V[:, nxt]
    rhs = -logsumexp(-beta * Q, axis=2) / beta
    assert np.max(np.abs(V[live] - rhs[live])) < 1e-8 * max(1.0, float(V[live].max()))
    assert np.all(V[world.goal_mask] == 0.0)
    assert np.allclose(sv.Q[live], Q[live])


@pytest.mark.parametrize("name", bundled_maps())
@pytest.mark.parametrize("beta", [0.85, 1.0, 2.0, 5.0])
def test_policy_is_a_distribution_and_equals_the_soft_advantage(name: str, beta: float) -> None:
    world = World(load_map(name))
    sv = soft_values(world, beta=beta)
    p = np.exp(sv.log_policy)
    assert np.allclose(p.sum(axis=2), 1.0, atol=1e-12)
    live = np.isfinite(sv.V) & ~world.goal_mask
    advantage = -beta * (sv.Q - sv.V[:, :, None])
    assert np.allclose(sv.log_policy[live], advantage[live], atol=1e-9)


def test_policy_prefers_progress() -> None:
    world = World(parse_map("S..1\n"))
    sv = soft_values(world, beta=2.0)
    p = np.exp(sv.log_policy[0, world.start_state])
    assert int(np.argmax(p)) == 1  # RIGHT
    assert p[1] > 0.9
    # LEFT (blocked), UP and DOWN (wrong axis) waste one input each: equally likely;
    # ROTATE also costs one input but leads to the wrong mode: less likely still
    assert np.allclose(p[[2, 3]], p[0])
    assert p[4] < p[0]


def count_optimal_paths(
    world: World, table: Table, D: NDArray[np.float64], g: int
) -> NDArray[np.float64]:
    """Number of distinct input sequences of hard-optimal cost from each state to g."""
    N = np.zeros(world.n_states)
    N[world.goal_mask[g]] = 1.0
    order = [s for s in np.argsort(D, kind="stable") if np.isfinite(D[s]) and D[s] > 0]
    for s in order:
        for u in range(N_INPUTS):
            r = table[(int(s), u)]
            if r.state != s and abs(r.cost + D[r.state] - D[s]) < 1e-9:
                N[s] += N[r.state]
    return N


@pytest.mark.parametrize("name", ["tiny", "open", "corridors", "swamps"])
def test_large_beta_approaches_the_hard_shortest_path(name: str) -> None:
    """V -> D - log(number of optimal sequences) / beta as beta grows; the next-best
    sequence costs at least 2 more (every cost is a multiple of 2), so at beta = 60 the
    remainder is below exp(-120)."""
    world = World(load_map(name))
    table = step_table(world)
    beta = 60.0
    sv = soft_values(world, beta=beta)
    prev_gap = None
    for g in range(world.n_goals):
        D = user_dijkstra(world, table, g)
        fin = np.isfinite(D)
        assert np.array_equal(fin, np.isfinite(sv.V[g]))
        N = count_optimal_paths(world, table, D, g)
        assert np.all(N[fin] >= 1)
        assert np.max(np.abs(beta * (D[fin] - sv.V[g, fin]) - np.log(N[fin]))) < 1e-6
    # and the gap to the hard values shrinks like 1 / beta
    for b in (2.0, 8.0, 32.0):
        gap = float(np.max(soft_gap(world, table, b)))
        if prev_gap is not None:
            assert gap < prev_gap
        prev_gap = gap


def soft_gap(world: World, table: Table, beta: float) -> NDArray[np.float64]:
    sv = soft_values(world, beta=beta)
    D = np.stack([user_dijkstra(world, table, g) for g in range(world.n_goals)])
    fin = np.isfinite(D)
    gap = D[fin] - sv.V[fin]
    assert np.all(gap >= -1e-9)  # the soft minimum is below the minimum
    return gap


def test_cost_weights_scale_like_beta() -> None:
    """p_me depends on beta only through beta * w_time and beta * w_input."""
    world = World(load_map("swamps"))
    a = soft_values(world, beta=2.0, w_time=1.0, w_input=1.0)
    b = soft_values(world, beta=1.0, w_time=2.0, w_input=2.0)
    live = np.isfinite(a.V)
    assert np.allclose(b.V[live], 2.0 * a.V[live], rtol=1e-9, atol=1e-9)
    assert np.allclose(np.exp(a.log_policy), np.exp(b.log_policy), atol=1e-9)
    c = soft_values(world, beta=2.0, w_time=3.0, w_input=1.0)
    assert not np.allclose(np.exp(a.log_policy), np.exp(c.log_policy), atol=1e-3)


def test_soft_values_do_not_exist_when_wasted_inputs_are_free() -> None:
    """With t_noop = 0 a dead key costs only w_input = 1; in a corner three keys are dead,
    and at beta = 0.5 the loop weight 3 exp(-0.5) > 1: no finite soft value."""
    corner = World(parse_map("S.\n.1\n"), WorldConfig(t_noop=0.0))
    with pytest.raises(SoftValueError, match="do not exist at beta=0.5"):
        soft_values(corner, beta=0.5)
    tiny = World(load_map("tiny"), WorldConfig(t_noop=0.0))
    with pytest.raises(SoftValueError):
        soft_values(tiny, beta=0.5)
    # a larger beta brings them back (3 exp(-2) < 1 ...) with the same code path
    assert np.isfinite(soft_values(corner, beta=2.0).V[0, corner.start_state])


@pytest.mark.parametrize("name", bundled_maps())
def test_soft_values_exist_exactly_above_log5_over_2(name: str) -> None:
    """Every input costs at least 2 (time 1 + input 1), an open cell has five of them:
    the loop weight per step is 5 exp(-2 beta), so on the bundled maps the soft values
    exist for beta > ln(5) / 2 = 0.8047 and not below. Just above the threshold D - V
    reaches 100+ nats on the maze: the solver must still find them (it used to give up
    on the maze at beta = 0.85 or 1.01 while accepting 1.0)."""
    world = World(load_map(name))
    threshold = math.log(5) / 2
    with pytest.raises(SoftValueError):
        soft_values(world, beta=threshold - 0.005)
    for beta in (threshold + 0.005, 0.83, 0.9, 1.01, 1.02):
        sv = soft_values(world, beta=beta)
        live = np.isfinite(sv.V) & ~world.goal_mask
        rhs = -logsumexp(-beta * (world.cost[None] + sv.V[:, world.next_state]), axis=2) / beta
        assert np.max(np.abs(sv.V[live] - rhs[live])) < 1e-8 * float(sv.V[live].max())


@pytest.mark.parametrize("beta", [0.0, -1.0, float("nan"), float("inf")])
def test_soft_values_reject_bad_beta(beta: float) -> None:
    with pytest.raises(ValueError, match="beta must be finite and > 0"):
        soft_values(World(load_map("tiny")), beta=beta)


def test_soft_values_reject_bad_weights() -> None:
    world = World(load_map("tiny"))
    with pytest.raises(ValueError, match="cost weights"):
        soft_values(world, w_time=-1.0)
    with pytest.raises(ValueError, match="cost weights"):
        soft_values(world, w_time=0.0, w_input=0.0)


# -- takeover ---------------------------------------------------------------------------


def takeover_dijkstra(world: World, table: Table, g: int) -> NDArray[np.float64]:
    """Time-optimal completion when the robot switches the mode for the user: moves cost
    what they cost, a switch costs w_time * t_auto and no input."""
    into: dict[int, list[tuple[int, float]]] = {s: [] for s in range(world.n_states)}
    for (s, _u), r in table.items():
        if r.effect == MOVED:
            into[r.state].append((s, r.cost))
    for s in range(world.n_states):
        x, y, m = world.coords(s)
        into[world.state(x, y, 1 - m)].append((s, world.config.switch_cost))
    return _reverse_dijkstra(world, into, g)


@pytest.mark.parametrize(
    ("text", "config"),
    [
        (load_map("tiny").to_text(), WorldConfig()),
        ("S.~1\n.#..\n~..2\n", WorldConfig(t_slow=4.0, t_auto=0.5, w_time=2.0)),
        (L_CORRIDOR, WorldConfig()),
        (load_map("open").to_text(), WorldConfig(t_auto=2.5, t_rot=0.5)),
    ],
)
def test_takeover_values_equal_brute_force_dijkstra(text: str, config: WorldConfig) -> None:
    world = World(parse_map(text), config)
    table = step_table(world)
    tk = takeover_values(world)
    for g in range(world.n_goals):
        V = takeover_dijkstra(world, table, g)
        assert np.allclose(tk.V[g], V, atol=1e-9, equal_nan=False)
        W = np.full(world.n_states, np.inf)
        for s in range(world.n_states):
            if world.goal_mask[g, s]:
                W[s] = 0.0
                continue
            for u in range(N_INPUTS):
                r = table[(s, u)]
                if r.effect == MOVED or u == ROTATE:
                    W[s] = min(W[s], r.cost + V[r.state])
        assert np.allclose(tk.W[g], W, atol=1e-9)
        fin = np.isfinite(W)
        switched = world.switched
        good = W <= W[switched] + 1e-9
        assert np.array_equal(tk.mode_good[g][fin], good[fin])


def test_takeover_on_an_l_shaped_corridor_by_hand() -> None:
    """S at (0, 0) in H, goal at (3, 2): three moves right, a switch, two moves down.
    Each move costs 2 (time 1 + input 1), a switch 1."""
    world = World(parse_map(L_CORRIDOR))
    tk = takeover_values(world)
    st = world.state
    H, V = MODE_H, MODE_V
    assert tk.V[0, st(0, 0, H)] == 11.0
    assert tk.V[0, st(0, 0, V)] == 12.0
    assert tk.V[0, st(3, 0, H)] == 5.0
    assert tk.V[0, st(3, 0, V)] == 4.0
    # W: the next event is a user input. In V at the start only a hand rotation helps.
    assert tk.W[0, st(0, 0, H)] == 11.0
    assert tk.W[0, st(0, 0, V)] == 13.0
    assert tk.W[0, st(3, 0, H)] == 6.0  # rotate by hand (2) then 4
    assert tk.W[0, st(3, 0, V)] == 4.0
    assert tk.W[0, st(3, 2, H)] == 0.0
    # the horizontal mode is good along the top row until the corner, then vertical
    for x in range(3):
        assert tk.mode_good[0, st(x, 0, H)]
        assert not tk.mode_good[0, st(x, 0, V)]
    assert not tk.mode_good[0, st(3, 0, H)]
    assert tk.mode_good[0, st(3, 0, V)]
    assert tk.mode_good[0, st(3, 1, V)]
    assert not tk.mode_good[0, st(3, 1, H)]
    # turn: moves in the current mode before the switch is due
    assert [int(tk.turn[0, st(x, 0, H)]) for x in range(4)] == [3, 2, 1, 0]
    assert tk.turn[0, st(0, 0, V)] == 0  # the switch is due right away
    cap = 8
    assert tk.turn[0, st(3, 1, V)] == cap  # no turn left before the goal


def test_takeover_turn_is_capped() -> None:
    world = World(parse_map("S" + "." * 11 + "\n" + "#" * 11 + "1\n"))
    tk = takeover_values(world, turn_cap=5)
    assert tk.turn[0, world.state(0, 0, MODE_H)] == 5
    assert tk.turn[0, world.state(9, 0, MODE_H)] == 2
    assert tk.turn[0, world.state(11, 0, MODE_H)] == 0


def test_expected_to_go_matches_monte_carlo_and_the_linear_equation() -> None:
    """E[sum of cost until the goal] under p_me: it solves X = sum_u p (c + X[next]) with
    X = 0 at the goal, and 4000 sampled walks agree with it within 4 standard errors."""
    world = World(load_map("tiny"))
    sv = soft_values(world, beta=2.0)
    X = expected_to_go(world, sv, world.cost[:, :, None])[:, :, 0]
    p = np.exp(sv.log_policy)
    for g in range(world.n_goals):
        live = ~world.goal_mask[g] & world.valid
        rhs = (p[g] * (world.cost + X[g][world.next_state])).sum(axis=1)
        assert np.allclose(X[g][live], rhs[live], atol=1e-9)
        assert np.all(X[g][world.goal_mask[g]] == 0)
    rng = np.random.default_rng(0)
    g, s0 = 1, world.start_state
    totals = []
    for _ in range(4000):
        s, total = s0, 0.0
        while not world.goal_mask[g, s]:
            u = int(rng.choice(5, p=p[g, s]))
            total += world.cost[s, u]
            s = int(world.next_state[s, u])
        totals.append(total)
    se = np.std(totals) / np.sqrt(len(totals))
    assert abs(np.mean(totals) - X[g, s0]) < 4 * se
