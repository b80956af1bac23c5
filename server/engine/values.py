"""Per-goal value tables: soft value iteration (MaxEnt, ALGORITHMS.md section 2) and the
"robot takes over" Dijkstra values used as the QMDP heuristic (section 4).

Index order: ``V[g, s]``, ``Q[g, s, u]``. Tables are cached per (world, parameters) so a
map is solved once per process.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import dijkstra
from scipy.sparse.linalg import spsolve

from .world import MOVED, N_INPUTS, ROTATED, World

__all__ = [
    "SoftValueError",
    "SoftValues",
    "Takeover",
    "expected_to_go",
    "soft_values",
    "takeover_values",
]

_EPS = 1e-9
_MAX_PASSES = 10  # refinement passes of the exact solve per goal


@dataclass(frozen=True)
class SoftValues:
    """Soft (maximum causal entropy) values of direct teleoperation.

    ``V[g, s] = -(1/beta) log sum_u exp(-beta Q[g, s, u])``, ``V[g, goal] = 0``;
    ``log_policy[g, s, u] = log p_me(u | s, g) = -beta (Q - V)``. At goal g's own
    states the policy is uniform (never used: the episode has ended there).
    """

    beta: float
    w_time: float
    w_input: float
    V: NDArray[np.float64]
    Q: NDArray[np.float64]
    log_policy: NDArray[np.float64]
    n_solves: int


@dataclass(frozen=True)
class Takeover:
    """Cost to go when the user moves optimally and the robot switches modes for them.

    ``V[g, s]``: time-optimal completion with automatic switching (one Dijkstra per
    goal over (x, y, m)); ``W[g, s]``: the same when the next event must be a user
    input (no switch first), i.e. ``min_u cost[s, u] + V[g, T(s, u)]`` over moves and
    ROTATE;
    ``mode_good[g, s]``: s's mode is a best mode for g (``W[s] <= W[switched s]``);
    ``turn[g, s]``: moves along the optimal path from s in its mode before a switch is
    needed (capped at ``turn_cap``).
    """

    V: NDArray[np.float64]
    W: NDArray[np.float64]
    mode_good: NDArray[np.bool_]
    turn: NDArray[np.int16]


def soft_values(
    world: World,
    *,
    beta: float = 1.0,
    w_time: float | None = None,
    w_input: float | None = None,
) -> SoftValues:
    """Soft values for every goal (vectorised over goals and states).

    The user's cost weights default to the world's; they are parameters of the user
    model, which MaxEnt IOC may fit to differ from the task cost.
    """
    cfg = world.config
    wt = cfg.w_time if w_time is None else float(w_time)
    wi = cfg.w_input if w_input is None else float(w_input)
    if not (beta > 0 and np.isfinite(beta)):
        raise ValueError(f"beta must be finite and > 0, got {beta!r}")
    if wt < 0 or wi < 0 or (wt == 0 and wi == 0):
        raise ValueError(f"cost weights must be >= 0 and not both 0, got {wt!r}, {wi!r}")
    return _soft_values(world, float(beta), wt, wi)


class SoftValueError(ValueError):
    """The soft values do not exist: at this beta the entropy of looping outweighs its
    cost (the desirability system below has spectral radius >= 1)."""


@lru_cache(maxsize=64)
def _soft_values(world: World, beta: float, w_time: float, w_input: float) -> SoftValues:
    """Exact solve on the absorbing graph. With z = exp(-beta V) the soft Bellman equation
    is linear, ``z(s) = sum_u exp(-beta c(s, u)) z(T(s, u))``, ``z(goal) = 1``. To keep
    it in floating-point range it is solved for ``y = exp(beta (D - V))``, D being the
    user's shortest-path cost (Dijkstra), whose coefficients are <= 1 on optimal edges,
    then refined with the solution itself as D. A few sparse LUs per goal."""
    cost = w_time * world.time + w_input  # (S, U)
    nxt = world.next_state
    goal = world.goal_mask  # (G, S)
    G, S = goal.shape
    D = _user_dijkstra(world, cost)  # (G, S)
    V = np.full((G, S), np.inf)
    for g in range(G):
        # Refine: re-solve with the last solution as the potential. Then y ~ 1 on every
        # state, so states near the goal keep their precision too.
        # Far from the goal D - V can reach tens of nats (a big braided maze at beta ~ 1),
        # so the first solve may lose the small entries of y to rounding (some even come
        # out <= 0): only a pass whose solution is valid counts, earlier ones just improve
        # the potential. A positive solution certifies existence (Perron-Frobenius).
        V[g] = D[g]
        ok = False
        for _ in range(_MAX_PASSES):
            Vn, ok = _solve_goal(cost, nxt, beta, V[g], goal[g])
            fin = np.isfinite(Vn)
            change = float(np.max(np.abs(Vn[fin] - V[g][fin]))) if fin.any() else 0.0
            V[g] = Vn
            if ok and change < 1e-11 * max(1.0, float(np.max(Vn[fin], initial=1.0))):
                break
        if not ok:
            raise SoftValueError(
                f"soft values do not exist at beta={beta:g} with these cost weights: the "
                "entropy of wasted inputs outweighs their cost (raise beta or the input cost)"
            )
    Q = cost[None, :, :] + V[:, nxt]
    m = V[:, :, None]
    with np.errstate(invalid="ignore"):
        logp = -beta * (Q - m)
    dead = ~np.isfinite(V)
    logp[goal | dead] = -np.log(N_INPUTS)
    logp = np.where(np.isfinite(logp), logp, -np.inf)
    # renormalise away the last rounding error of the solve
    logp -= np.log(np.exp(logp).sum(axis=2, keepdims=True))
    for arr in (V, Q, logp):
        arr.flags.writeable = False
    return SoftValues(beta, w_time, w_input, V, Q, logp, G)


def _user_dijkstra(world: World, cost: NDArray[np.float64]) -> NDArray[np.float64]:
    """Shortest user cost to each goal with the user's own inputs (moves, rotations)."""
    S, G = world.n_states, world.n_goals
    useful = world.next_state != np.arange(S)[:, None]
    src, u = np.nonzero(useful)
    dst = world.next_state[src, u]
    w = np.maximum(cost[src, u], 1e-12)
    reverse = sp.csr_array((w, (dst, src)), shape=(S, S))
    D = np.empty((G, S))
    for g in range(G):
        D[g] = dijkstra(
            reverse, directed=True, indices=np.flatnonzero(world.goal_mask[g]), min_only=True
        )
    return D


def _solve_goal(
    cost: NDArray[np.float64],
    nxt: NDArray[np.intp],
    beta: float,
    D: NDArray[np.float64],
    goal: NDArray[np.bool_],
) -> tuple[NDArray[np.float64], bool]:
    """One pass: the soft values with ``D`` as the potential, and whether the solution
    is valid (finite, positive, small residual)."""
    S, U = cost.shape
    live = np.isfinite(D) & ~goal
    idx = np.flatnonzero(live)
    pos = np.full(S, -1)
    pos[idx] = np.arange(idx.size)
    out = np.full(S, np.inf)
    out[goal] = 0.0
    if idx.size == 0:
        return out, True
    tgt_state = nxt[idx]  # (n, U)
    # coefficient exp(-beta (c + D(s') - D(s))), <= 1 along optimal edges
    coef = np.exp(
        -beta
        * (cost[idx] + np.where(np.isfinite(D[tgt_state]), D[tgt_state], np.inf) - D[idx][:, None])
    )
    to_goal = goal[tgt_state]
    tgt = pos[tgt_state]
    inner = tgt >= 0
    rows = np.repeat(np.arange(idx.size), U).reshape(idx.size, U)
    M = sp.csr_array((coef[inner], (rows[inner], tgt[inner])), shape=(idx.size, idx.size))
    b = np.where(to_goal, coef, 0.0).sum(axis=1)
    A = (sp.identity(idx.size, format="csc") - M).tocsc()
    try:
        y = spsolve(A, b)
    except RuntimeError as exc:  # singular: spectral radius 1
        raise SoftValueError(f"soft values do not exist at beta={beta:g}: {exc}") from exc
    resid = float(np.max(np.abs(A @ y - b))) if y.size else 0.0
    good = np.isfinite(y) & (y > 0)
    ok = bool(good.all()) and resid <= 1e-6 * max(1.0, float(np.max(y[good], initial=1.0)))
    # where y is unusable keep the potential: the next pass starts from the rest
    out[idx] = D[idx]
    out[idx[good]] = D[idx[good]] - np.log(y[good]) / beta
    return out, ok


def expected_to_go(
    world: World, values: SoftValues, reward: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``X[g, s, k]``: expected sum of ``reward[s, u, k]`` until goal g, following p_me.

    With reward = (time, 1) these are the derivatives of ``beta * V`` with respect to
    ``beta * w_time`` and ``beta * w_input``: what the MaxEnt fit's gradient needs.
    """
    nxt = world.next_state
    S, U = nxt.shape
    K = reward.shape[2]
    G = world.n_goals
    out = np.full((G, S, K), np.nan)
    for g in range(G):
        goal = world.goal_mask[g]
        live = np.isfinite(values.V[g]) & ~goal
        idx = np.flatnonzero(live)
        pos = np.full(S, -1)
        pos[idx] = np.arange(idx.size)
        out[g, goal] = 0.0
        if idx.size == 0:
            continue
        p = np.exp(values.log_policy[g, idx])  # (n, U)
        tgt = pos[nxt[idx]]
        inner = (tgt >= 0) & (p > 0)
        rows = np.repeat(np.arange(idx.size), U).reshape(idx.size, U)
        P = sp.csr_array((p[inner], (rows[inner], tgt[inner])), shape=(idx.size, idx.size))
        A = (sp.identity(idx.size, format="csc") - P).tocsc()
        rhs = np.einsum("nu,nuk->nk", p, reward[idx])
        sol = spsolve(A, rhs)
        out[g, idx] = sol.reshape(idx.size, K)
    return out


@lru_cache(maxsize=64)
def takeover_values(world: World, turn_cap: int = 8) -> Takeover:
    """Dijkstra per goal on the reversed graph of user moves and automatic switches."""
    S, G = world.n_states, world.n_goals
    moves = world.effect == MOVED
    src, u = np.nonzero(moves)
    dst = world.next_state[src, u]
    w = world.cost[src, u]
    s_all = np.arange(S)
    src = np.concatenate([src, s_all])
    dst = np.concatenate([dst, world.switched])
    w = np.concatenate([w, np.full(S, world.config.switch_cost)])
    # A zero-cost switch would be dropped as an implicit zero: keep it strictly positive.
    w = np.maximum(w, 1e-12)
    reverse = sp.csr_array((w, (dst, src)), shape=(S, S))
    V = np.empty((G, S))
    for g in range(G):
        V[g] = dijkstra(
            reverse, directed=True, indices=np.flatnonzero(world.goal_mask[g]), min_only=True
        )
    # The next event is a user input: a move, or a rotation by hand.
    useful = moves | (world.effect == ROTATED)
    cost_in = np.where(useful, world.cost, np.inf)  # (S, U)
    W = np.min(cost_in[None] + V[:, world.next_state], axis=2)
    W[world.goal_mask] = 0.0
    mode_good = W <= W[:, world.switched] + _EPS
    turn = _turn_distance(world, V, W, turn_cap)
    for arr in (V, W, mode_good, turn):
        arr.flags.writeable = False
    return Takeover(V, W, mode_good, turn)


def _turn_distance(
    world: World, V: NDArray[np.float64], W: NDArray[np.float64], cap: int
) -> NDArray[np.int16]:
    """Moves in the current mode, along an optimal takeover path, before a switch is due."""
    G, S = V.shape
    moves = world.effect == MOVED
    cost_move = np.where(moves, world.cost, np.inf)
    after = cost_move[None] + V[:, world.next_state]  # (G, S, U)
    best_u = np.argmin(after, axis=2)  # (G, S)
    switch_now = world.config.switch_cost + W[:, world.switched] < W - _EPS
    stuck = ~np.isfinite(W)
    nxt = world.next_state[np.arange(S)[None, :], best_u]  # (G, S)
    fixed = switch_now | stuck
    at_goal = world.goal_mask  # no turn is left to make at the goal: "far"
    # Walk the policy: turn(s) = 1 + turn(next(s)), capped; cap sweeps suffice.
    dist = np.where(fixed, 0, cap).astype(np.int16)
    for _ in range(cap):
        cand = np.minimum(cap, 1 + np.take_along_axis(dist, nxt, axis=1))
        dist = np.where(fixed, 0, np.where(at_goal, cap, cand)).astype(np.int16)
    return dist
