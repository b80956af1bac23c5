"""User models and goal inference (ALGORITHMS.md sections 2, 3 and 5).

``p_me``: MaxEnt IOC prior of direct teleoperation, fit by maximum likelihood.
``p_kl``: the exponential tilt of p_me by learned feature weights theta.
Index order: ``log_probs(...)[g, u]``; beliefs are ``b[g]``.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize

from .featureset import BoundFeatures, FeatureSet
from .history import ContextInfo, context_info
from .values import (
    SoftValueError,
    SoftValues,
    Takeover,
    expected_to_go,
    soft_values,
    takeover_values,
)
from .world import INPUT_NAMES, World

__all__ = [
    "MAX_BELIEF",
    "MAX_TABLES",
    "MaxEntPrior",
    "UserModel",
    "clip_belief",
    "uniform_belief",
    "update_belief",
]

MAX_BELIEF = 0.99
#: default bound on a model's log-probability tables (S x G x 5 floats each: 250 kB on
#: the maze); docs/performance.md gives the memory per model
MAX_TABLES = 256
_KEY_LIMIT = 200_000  # (context, confident) -> history key entries


class MaxEntPrior:
    """Fit beta and the user's time weight of p_me by maximum likelihood (MaxEnt IOC).

    p_me depends on the parameters only through ``a = beta * w_time`` and
    ``b = beta * w_input``, so the input weight is pinned to the world's ``w_input`` and
    ``beta_ = b / w_input``, ``w_time_ = a / beta_`` are reported. The likelihood's
    gradient is analytic: ``d log p(u|s)/da = T(s) - time(s, u) - T(s')`` with T the
    expected time to go under p_me (likewise for b with the inputs to go), so L-BFGS
    needs a dozen exact solves. On maps with few slow cells time and inputs are nearly
    collinear and only ``a + b`` is well determined. With no data the defaults stand
    (beta = 1, the world's weights).
    """

    def __init__(self, *, beta: float = 1.0, bounds: tuple[float, float] = (0.01, 200.0)) -> None:
        self.beta = beta
        self.bounds = bounds

    def fit(
        self, world: World, states: ArrayLike, inputs: ArrayLike, goals: ArrayLike
    ) -> MaxEntPrior:
        """Fit on one map's demonstrations: ``(state, input, goal)`` per step."""
        self.fit_many([(world, states, inputs, goals)])
        self.values_ = soft_values(
            world, beta=self.beta_, w_time=self.w_time_, w_input=self.w_input_
        )
        return self

    def fit_many(
        self, demonstrations: Sequence[tuple[World, ArrayLike, ArrayLike, ArrayLike]]
    ) -> MaxEntPrior:
        """Fit one (beta, w_time) on the demonstrations of several maps at once: the
        likelihood is the product over every step of every map. The worlds must share
        ``w_input`` (one cost scale). Sets ``beta_``, ``w_time_``, ``w_input_``,
        ``nll_`` (per step; NaN without data), ``n_steps_``, ``n_evals_``; ``values_``
        only through :meth:`fit`."""
        if not demonstrations:
            raise ValueError("fit_many needs at least one (world, states, inputs, goals)")
        wi = demonstrations[0][0].config.w_input
        terms = []
        for world, states, inputs, goals in demonstrations:
            s = np.asarray(states, dtype=np.intp)
            u = np.asarray(inputs, dtype=np.intp)
            g = np.asarray(goals, dtype=np.intp)
            if not (s.shape == u.shape == g.shape and s.ndim == 1):
                raise ValueError("states, inputs and goals must be 1-D arrays of one length")
            if world.config.w_input != wi:
                raise ValueError("every world of a joint fit must have the same w_input")
            if s.size and (s.min() < 0 or s.max() >= world.n_states):
                raise ValueError(
                    f"a state is outside 0..{world.n_states - 1} of map {world.map.name!r}"
                )
            if u.size and (u.min() < 0 or u.max() >= len(INPUT_NAMES)):
                raise ValueError(f"an input is outside 0..{len(INPUT_NAMES) - 1}")
            if g.size and (g.min() < 0 or g.max() >= world.n_goals):
                raise ValueError(
                    f"a goal is outside 0..{world.n_goals - 1} of map {world.map.name!r}"
                )
            if s.size:
                terms.append((world, s, u, g))
        n = sum(int(s.size) for _, s, _, _ in terms)
        self.n_steps_ = n
        self.n_evals_ = 0
        self.w_input_ = wi
        if n == 0:
            self.beta_, self.w_time_ = self.beta, demonstrations[0][0].config.w_time
            self.nll_ = float("nan")
            return self
        prepared = []
        for world, s, u, g in terms:
            keys, counts = np.unique(np.stack([g, s, u]), axis=1, return_counts=True)
            kg, ks, ku = keys
            reward = np.stack([world.time, np.ones_like(world.time)], axis=2)  # (S, U, 2)
            prepared.append((world, kg, ks, ku, counts / n, world.next_state[ks, ku], reward))

        def split(x: NDArray[np.float64]) -> tuple[float, float]:
            a, b = np.exp(x)
            beta = b / wi
            return float(beta), float(a / beta)

        def nll(x: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
            self.n_evals_ += 1
            beta, wt = split(x)
            f, grad = 0.0, np.zeros(2)
            for world, kg, ks, ku, w, nxt, reward in prepared:
                try:
                    sv = soft_values(world, beta=beta, w_time=wt, w_input=wi)
                except SoftValueError:  # outside the model's domain: push a and b up
                    return 1e3, np.array([-1e3, -1e3])
                f -= float(np.dot(w, sv.log_policy[kg, ks, ku]))
                X = expected_to_go(world, sv, reward)  # (G, S, 2)
                d = reward[ks, ku] + X[kg, nxt] - X[kg, ks]  # (n, 2): -d log p / d(a, b)
                grad += (w[:, None] * d).sum(axis=0)
            return f, grad * np.exp(x)

        w_time0 = demonstrations[0][0].config.w_time
        x0 = np.log([self.beta * max(w_time0, 1e-3), self.beta * wi])
        lo, hi = np.log(self.bounds[0]), np.log(self.bounds[1])
        res = minimize(
            nll,
            x0,
            jac=True,
            method="L-BFGS-B",
            bounds=[(lo, hi), (lo, hi)],
            options={"ftol": 1e-12, "gtol": 1e-8},
        )
        self.beta_, self.w_time_ = split(np.asarray(res.x))
        self.nll_ = float(res.fun)
        return self


class UserModel:
    """p(u | xi, g) for every goal: p_me tilted by ``theta`` over ``features``.

    ``log_probs(s, ctx, confident)`` returns a read-only ``(G, 5)`` array of
    log-probabilities; with ``theta`` None (or all zero) it is exactly p_me. Features see
    the history only through the fields of its :class:`ContextInfo` they declare
    (:meth:`BoundFeatures.history_key`), so the model is a table over all states per
    distinct history key, built on first use and shared by every history with that key:
    that makes rollouts cheap. Tables are built on first use and kept in an LRU cache of
    at most ``max_tables`` (the least recently used goes first); ``tables_built`` counts
    the tables built, evictions included.
    """

    def __init__(
        self,
        world: World,
        prior: SoftValues,
        *,
        features: FeatureSet | None = None,
        theta: ArrayLike | None = None,
        version: int = 0,
        takeover: Takeover | None = None,
        max_tables: int = MAX_TABLES,
    ) -> None:
        if max_tables < 1:
            raise ValueError(f"max_tables must be >= 1, got {max_tables}")
        self.world = world
        self.max_tables = max_tables
        self.prior = prior
        self.features = features if features is not None else FeatureSet()
        self.memory = self.features.memory
        self.version = version
        th = np.zeros(self.features.size) if theta is None else np.asarray(theta, float)
        if th.shape != (self.features.size,):
            raise ValueError(f"theta must have shape ({self.features.size},), got {th.shape}")
        if not np.all(np.isfinite(th)):
            raise ValueError("theta must be finite")
        self.theta = th
        self.theta.flags.writeable = False
        self.is_prior = not np.any(th)
        self._bound: BoundFeatures | None = None
        self._prior_t: NDArray[np.float64] | None = None
        self._takeover = takeover
        self._tables: OrderedDict[tuple[object, ...], NDArray[np.float64]] = OrderedDict()
        # (context code, confident) -> its history key: what the features compute once
        self._keys: dict[tuple[int, bool], tuple[object, ...]] = {}
        self.tables_built = 0

    @property
    def bound_features(self) -> BoundFeatures:
        if self._bound is None:
            tk = self._takeover if self._takeover is not None else takeover_values(self.world)
            self._bound = self.features.bind(self.world, self.prior, tk)
        return self._bound

    def log_probs(self, s: int, ctx: int, confident: bool) -> NDArray[np.float64]:
        if self.is_prior:
            return self.prior.log_policy[:, s, :]
        hkey = self._keys.get((ctx, confident))
        if hkey is not None:
            t = self._tables.get(hkey)
            if t is not None:
                self._tables.move_to_end(hkey)
                row: NDArray[np.float64] = t[s]
                return row
        if hkey is None:
            hkey = self.history_key_of(ctx, confident)
        fresh: NDArray[np.float64] = self._table(hkey, context_info(ctx), confident)[s]
        return fresh

    def history_key_of(self, ctx: int, confident: bool) -> tuple[object, ...]:
        """:meth:`BoundFeatures.history_key` of a context code, computed once per
        (context, confident)."""
        hkey = self._keys.get((ctx, confident))
        if hkey is None:
            if len(self._keys) >= _KEY_LIMIT:
                self._keys.clear()
            hkey = self.bound_features.history_key(context_info(ctx), confident)
            self._keys[(ctx, confident)] = hkey
        return hkey

    def table(self, info: ContextInfo, confident: bool) -> NDArray[np.float64]:
        """``log p[s, g, u]`` over all states for one decoded history: built once per
        history key (the fields of ``info`` and ``confident`` the features read)."""
        return self._table(self.bound_features.history_key(info, confident), info, confident)

    def _table(
        self, key: tuple[object, ...], info: ContextInfo, confident: bool
    ) -> NDArray[np.float64]:
        out = self._tables.get(key)
        if out is not None:
            self._tables.move_to_end(key)
        else:
            bound = self.bound_features
            tilt = bound.tilt_states(np.arange(bound.n_states), info, confident, self.theta)
            z = self._prior_sgu + tilt
            m = z.max(axis=2, keepdims=True)
            out = z - (m + np.log(np.exp(z - m).sum(axis=2, keepdims=True)))
            out.flags.writeable = False
            self.tables_built += 1
            if len(self._tables) >= self.max_tables:
                self._tables.popitem(last=False)
            self._tables[key] = out
        return out

    def warm(self) -> int:
        """Build the tables now: one per distinct history key over all histories of up to
        k steps and both values of ``confident``, shortest histories first, at most
        ``max_tables`` (the trainer calls this before a hot swap, so that no participant's
        keypress pays for it; past the bound the rest are built when first used).
        Returns the number of tables held."""
        if self.is_prior:
            return 0
        for info, conf in self.bound_features.histories()[: self.max_tables]:
            self.table(info, conf)
        return len(self._tables)

    @property
    def _prior_sgu(self) -> NDArray[np.float64]:
        if self._prior_t is None:
            self._prior_t = np.ascontiguousarray(self.prior.log_policy.transpose(1, 0, 2))
        return self._prior_t

    def with_theta(self, theta: ArrayLike, *, version: int) -> UserModel:
        """The same prior and features with new weights (a new cache)."""
        return UserModel(
            self.world,
            self.prior,
            features=self.features,
            theta=theta,
            version=version,
            takeover=self._takeover,
            max_tables=self.max_tables,
        )


def uniform_belief(n_goals: int) -> NDArray[np.float64]:
    return np.full(n_goals, 1.0 / n_goals)


def clip_belief(belief: NDArray[np.float64], max_prob: float = MAX_BELIEF) -> NDArray[np.float64]:
    """No goal above ``max_prob``; the excess is spread over the other goals in
    proportion to their mass (evenly if they have none)."""
    b = np.asarray(belief, dtype=np.float64)
    G = b.size
    # the first largest entry, as np.argmax gives it; a list is cheaper for a few goals
    values = b.tolist()
    top = values.index(max(values)) if G else 0
    if G < 2 or values[top] <= max_prob:
        return b.copy()
    rest = float(b[:top].sum() + b[top + 1 :].sum())  # not 1 - b[top]: that loses digits
    if rest > 0:
        out = b.copy()
        out[top] = 0.0
        out = out / rest * (1.0 - max_prob)  # each entry / rest <= 1: no overflow
    else:
        out = np.full(G, (1.0 - max_prob) / (G - 1))
    out[top] = max_prob
    return out


def update_belief(
    belief: NDArray[np.float64],
    loglik: NDArray[np.float64],
    *,
    excluded: NDArray[np.bool_] | None = None,
    max_prob: float = MAX_BELIEF,
) -> NDArray[np.float64]:
    """``log b' = log b + log p(u | xi, g)``, normalised, then clipped and stored clipped.

    ``excluded[g]``: goals ruled out (the user stood on g's cell and the episode went
    on); they get probability 0 and are never revived by the clip.

    This runs once per key on the live server, for a few goals, where numpy's call
    overhead is most of the cost: below eight goals it works on Python floats, with
    the same operations in the same order as :func:`_update_belief_arrays`, and libm's
    ``log`` and ``exp``. Where numpy calls libm too (a CPU without AVX-512) the result
    is the same to the bit; where numpy has its own AVX-512 ``log`` and ``exp`` the two
    differ in the last bits (the tests check both: to the bit given the same ``log`` and
    ``exp``, and to 1e-12 relative against numpy's own).
    """
    if belief.size >= _LIST_GOALS:
        return _update_belief_arrays(belief, loglik, excluded=excluded, max_prob=max_prob)
    log, exp, inf = math.log, math.exp, math.inf
    logb = [
        (log(p) if p > 0.0 else -inf if p == 0.0 else math.nan) + ll
        for p, ll in zip(belief.tolist(), loglik.tolist(), strict=True)
    ]
    ex: list[bool] | None = None
    if excluded is not None:
        ex = excluded.tolist()
        logb = [-inf if out else v for v, out in zip(logb, ex, strict=True)]
    m = max(logb)
    if not math.isfinite(m):  # every goal ruled out: the arrays' fallback
        return _update_belief_arrays(belief, loglik, excluded=excluded, max_prob=max_prob)
    b = [exp(v - m) for v in logb]
    total = _fold(b)
    b = [v / total for v in b]
    if ex is not None and any(ex):
        live = [i for i, out in enumerate(ex) if not out]
        kept = _clip_list([b[i] for i in live], max_prob) if len(live) > 1 else [1.0]
        full = [0.0] * len(b)
        for i, v in zip(live, kept, strict=True):
            full[i] = v
        return np.array(full, dtype=np.float64)
    return np.array(_clip_list(b, max_prob), dtype=np.float64)


# Below this many goals update_belief works on lists; numpy's sum is pairwise (eight
# accumulators) from eight numbers on, so a left-to-right sum would differ from it.
_LIST_GOALS = 8


def _fold(values: list[float]) -> float:
    """``sum`` as numpy does it for fewer than eight numbers: left to right from 0.0."""
    total = 0.0
    for v in values:
        total += v
    return total


def _clip_list(values: list[float], max_prob: float) -> list[float]:
    """:func:`clip_belief` on a list of fewer than eight floats, to the bit."""
    G = len(values)
    top = values.index(max(values)) if G else 0
    if G < 2 or values[top] <= max_prob:
        return list(values)
    rest = _fold(values[:top]) + _fold(values[top + 1 :])
    if rest > 0:
        out = [v / rest * (1.0 - max_prob) for v in values]
        out[top] = max_prob
        return out
    out = [(1.0 - max_prob) / (G - 1)] * G
    out[top] = max_prob
    return out


def _update_belief_arrays(
    belief: NDArray[np.float64],
    loglik: NDArray[np.float64],
    *,
    excluded: NDArray[np.bool_] | None = None,
    max_prob: float = MAX_BELIEF,
) -> NDArray[np.float64]:
    """:func:`update_belief` in numpy: for eight goals or more, and the reference the
    list version is tested against."""
    if 0.0 in belief.tolist():  # log 0 = -inf, on purpose: say nothing
        with np.errstate(divide="ignore"):
            logb = np.log(belief) + loglik
    else:
        logb = np.log(belief) + loglik
    if excluded is not None:
        logb = np.where(excluded, -np.inf, logb)
    m: float = max(logb.tolist())  # np.max without its dispatch (no NaN: models refuse NaN theta)
    if not math.isfinite(m):  # every goal ruled out: fall back to the live ones, uniformly
        live = ~excluded if excluded is not None else np.ones(belief.size, bool)
        if not live.any():
            live = np.ones(belief.size, bool)
        flat: NDArray[np.float64] = live / live.sum()
        return flat
    b = np.exp(logb - m)
    b /= b.sum()
    if excluded is not None and excluded.any():
        live = ~excluded
        out = np.zeros_like(b)
        out[live] = clip_belief(b[live], max_prob) if live.sum() > 1 else 1.0
        return out
    return clip_belief(b, max_prob)
