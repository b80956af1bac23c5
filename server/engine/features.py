"""Bounded-memory features f(u, xi, g) of the learned user model (ALGORITHMS.md section 5).

A history xi is summarised by the current state ``s``, the last ``k`` steps (each step is
the user's input, what it did, and the robot's action after it) packed into one integer
``ctx``, and ``confident``: whether the belief's largest entry was at least a threshold
when the assistant decided (frozen over a rollout, so that per-goal values stay
independent of the belief and can be cached).

Features are a registry: a feature is a function of a :class:`FeatureView` (a batch of
N states sharing one decoded history and one ``confident`` flag) returning an array
broadcastable to ``(N, G, 5)`` (states x goals x inputs). Add one with
:func:`register_feature` or name it as ``"module:function"``; the solver never changes.
Because features see the history only through :class:`ContextInfo`, a model's
log-probabilities are one table over all states per (ContextInfo, confident).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .maps import SLOW
from .values import SoftValues, Takeover
from .world import KEEP, N_INPUTS, ROTATE, SWITCH, WRONG_AXIS, World

__all__ = [
    "DEFAULT_FEATURES",
    "FEATURES",
    "ContextInfo",
    "Feature",
    "FeatureSet",
    "FeatureView",
    "BoundFeatures",
    "HISTORY_FIELDS",
    "all_context_infos",
    "context_info",
    "encode_step",
    "push_context",
    "register_feature",
]

_BASE = 64  # one step packs into 6 bits
_ONEHOT: NDArray[np.float64] = np.eye(N_INPUTS)
_ROT: NDArray[np.float64] = _ONEHOT[ROTATE][None, None, :]
_ZERO: NDArray[np.float64] = np.zeros((1, 1, N_INPUTS))


def encode_step(u: int, effect: int, action: int) -> int:
    """One history step as a number in 1..40 (0 means "no step")."""
    return (u * 8 + effect * 2 + action) + 1


def push_context(ctx: int, step: int, memory: int) -> int:
    """Append an encoded step to a context, keeping the last ``memory`` steps."""
    return int((ctx * _BASE + step) % int(_BASE**memory))


@dataclass(frozen=True, slots=True)
class ContextInfo:
    """What the last k steps say. ``pending``: an automatic switch is in memory and the
    user has not rotated since; ``since``: inputs the user has made after it (0 = the
    switch came right after the last input)."""

    last_u: int
    last_effect: int
    last_action: int
    pending: bool
    since: int
    n_steps: int


@lru_cache(maxsize=65536)
def context_info(ctx: int) -> ContextInfo:
    steps: list[tuple[int, int, int]] = []
    code = ctx
    while code:
        v = code % _BASE - 1
        code //= _BASE
        if v < 0:
            break
        steps.append((v // 8, (v % 8) // 2, v % 2))  # most recent first
    pending, since, rotated_after = False, -1, False
    for j, (u, _eff, a) in enumerate(steps):
        if a == SWITCH:
            if not rotated_after:
                pending, since = True, j
            break
        rotated_after = rotated_after or u == ROTATE
    if steps:
        lu, le, la = steps[0]
    else:
        lu, le, la = -1, -1, KEEP
    return ContextInfo(lu, le, la, pending, since, len(steps))


@lru_cache(maxsize=4)
def all_context_infos(memory: int) -> tuple[ContextInfo, ...]:
    """Every distinct :class:`ContextInfo` of histories of up to ``memory`` steps."""
    steps = [encode_step(u, e, a) for u in range(N_INPUTS) for e in range(4) for a in (0, 1)]
    codes = {0}
    frontier = {0}
    for _ in range(memory):
        frontier = {push_context(c, st, memory) for c in frontier for st in steps}
        codes |= frontier
    return tuple(dict.fromkeys(context_info(c) for c in sorted(codes)))


class FeatureView:
    """What a feature function may read: per-map tables, the states ``s`` (an int array of
    shape (N,)), the decoded history ``info`` they share, and ``confident``."""

    __slots__ = ("tables", "s", "info", "confident")

    def __init__(
        self, tables: FeatureTables, s: NDArray[np.intp], info: ContextInfo, confident: bool
    ) -> None:
        self.tables = tables
        self.s = s
        self.info = info
        self.confident = confident


@dataclass(frozen=True)
class FeatureTables:
    """Per-map tables the built-in features read, indexed by state first.

    best[s, g, u]: u is a most likely input of p_me at s for goal g; wasted[s, u]: u is a
    key along the other axis; slow[s]; mode_good[s, g]: s's mode is a best mode for g;
    turn[s, g]: moves before the optimal path for g in s's mode needs a switch;
    switched[s]: s with its mode toggled. ``n_goals`` = G.
    """

    n_goals: int
    best: NDArray[np.float64]
    wasted: NDArray[np.float64]
    slow: NDArray[np.bool_]
    mode_good: NDArray[np.bool_]
    turn: NDArray[np.int16]
    switched: NDArray[np.intp]


FeatureFn = Callable[[FeatureView], Any]


@dataclass(frozen=True)
class Feature:
    """A registered feature. ``uses``: the :class:`ContextInfo` fields it reads, plus
    ``"confident"`` if it reads that; None means "any" (the safe default for features
    loaded as ``module:function``). A model keeps one table per distinct value of the
    fields its features use, so declaring them keeps models small and fast."""

    name: str
    fn: FeatureFn
    doc: str
    uses: frozenset[str] | None = None


FEATURES: dict[str, Feature] = {}


HISTORY_FIELDS: tuple[str, ...] = (
    "last_u",
    "last_effect",
    "last_action",
    "pending",
    "since",
    "n_steps",
    "confident",
)


def register_feature(
    name: str, doc: str, *, uses: tuple[str, ...] | None = None
) -> Callable[[FeatureFn], FeatureFn]:
    """Decorator: add a feature to the registry under ``name``. ``uses`` names the
    history fields it reads (see :data:`HISTORY_FIELDS`); None means any."""
    if uses is not None:
        bad = set(uses) - set(HISTORY_FIELDS)
        if bad:
            raise ValueError(f"unknown history fields {sorted(bad)}; valid: {HISTORY_FIELDS}")

    def deco(fn: FeatureFn) -> FeatureFn:
        if name in FEATURES:
            raise ValueError(f"feature {name!r} is already registered")
        FEATURES[name] = Feature(name, fn, doc, None if uses is None else frozenset(uses))
        return fn

    return deco


def _fight(v: FeatureView) -> NDArray[np.float64]:
    return _ROT if v.info.pending else _ZERO


@register_feature("rotate", "u is ROTATE (the user switches mode by hand)", uses=())
def _f_rotate(v: FeatureView) -> NDArray[np.float64]:
    return _ROT


@register_feature("wasted", "u is a key along the other axis (does nothing)", uses=())
def _f_wasted(v: FeatureView) -> NDArray[np.float64]:
    w: NDArray[np.float64] = v.tables.wasted[v.s][:, None, :]
    return w


@register_feature("best_move", "u is a most likely input of p_me for g", uses=())
def _f_best(v: FeatureView) -> NDArray[np.float64]:
    b: NDArray[np.float64] = v.tables.best[v.s]
    return b


@register_feature("repeat", "u repeats the user's previous input", uses=("last_u",))
def _f_repeat(v: FeatureView) -> NDArray[np.float64]:
    lu = v.info.last_u
    return _ONEHOT[lu][None, None, :] if lu >= 0 else _ZERO


@register_feature(
    "fight", "u undoes an automatic switch made within the last k steps", uses=("pending",)
)
def _f_fight(v: FeatureView) -> NDArray[np.float64]:
    return _fight(v)


@register_feature(
    "fight_x_good_mode",
    "fight, when the switch put the robot in a best mode for g",
    uses=("pending",),
)
def _f_fight_good(v: FeatureView) -> NDArray[np.float64]:
    if not v.info.pending:
        return _ZERO
    out: NDArray[np.float64] = _ROT * v.tables.mode_good[v.s][:, :, None]
    return out


@register_feature("fight_x_slow", "fight, on a slow cell", uses=("pending",))
def _f_fight_slow(v: FeatureView) -> NDArray[np.float64]:
    if not v.info.pending:
        return _ZERO
    out: NDArray[np.float64] = _ROT * v.tables.slow[v.s][:, None, None]
    return out


@register_feature(
    "fight_x_confident", "fight, while the belief was confident", uses=("pending", "confident")
)
def _f_fight_conf(v: FeatureView) -> NDArray[np.float64]:
    return _fight(v) if v.confident else _ZERO


@register_feature(
    "fight_x_early",
    "fight, when the old mode still had 2+ moves to go for g (an early switch)",
    uses=("pending",),
)
def _f_fight_early(v: FeatureView) -> NDArray[np.float64]:
    if not v.info.pending:
        return _ZERO
    t = v.tables
    out: NDArray[np.float64] = _ROT * (t.turn[t.switched[v.s]] >= 2)[:, :, None]
    return out


@register_feature(
    "confusion", "u is a wrong-axis key while an automatic switch is in memory", uses=("pending",)
)
def _f_confusion(v: FeatureView) -> NDArray[np.float64]:
    return _f_wasted(v) if v.info.pending else _ZERO


@register_feature(
    "accept_best",
    "u is the best move for g while an automatic switch is in memory",
    uses=("pending",),
)
def _f_accept(v: FeatureView) -> NDArray[np.float64]:
    return _f_best(v) if v.info.pending else _ZERO


DEFAULT_FEATURES: tuple[str, ...] = (
    "rotate",
    "wasted",
    "best_move",
    "repeat",
    "fight",
    "fight_x_good_mode",
    "fight_x_slow",
    "fight_x_confident",
    "fight_x_early",
    "confusion",
    "accept_best",
)


def _resolve(name: str) -> Feature:
    if name in FEATURES:
        return FEATURES[name]
    if ":" in name:
        module, _, attr = name.partition(":")
        try:
            obj = getattr(importlib.import_module(module), attr)
        except Exception as exc:  # ImportError, AttributeError, or any error in the module
            raise ValueError(f"cannot load feature {name!r} ({type(exc).__name__}: {exc})") from exc
        if isinstance(obj, Feature):
            return obj
        if callable(obj):
            return Feature(name, obj, (obj.__doc__ or "").strip())
        raise ValueError(f"feature {name!r} is not callable")
    valid = ", ".join(sorted(FEATURES))
    raise ValueError(f"unknown feature {name!r}; valid: {valid}, or module:function")


@dataclass(frozen=True)
class FeatureSet:
    """Which features, the memory k (1..3) and the confidence threshold."""

    names: tuple[str, ...] = DEFAULT_FEATURES
    memory: int = 2
    confidence: float = 0.6

    def __post_init__(self) -> None:
        if not 1 <= self.memory <= 3:
            raise ValueError(f"feature memory k must be 1, 2 or 3, got {self.memory}")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence threshold must be in (0, 1), got {self.confidence}")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"duplicate feature names in {self.names}")
        for n in self.names:
            _resolve(n)

    @property
    def size(self) -> int:
        return len(self.names)

    def bind(self, world: World, prior: SoftValues, takeover: Takeover) -> BoundFeatures:
        return BoundFeatures(self, world, prior, takeover)


class BoundFeatures:
    """A feature set bound to one map and prior.

    ``compute_states(states, info, confident)`` gives ``F[n, g, u, k]`` for a batch of
    states sharing one history; ``compute(s, ctx, confident)`` gives ``F[g, u, k]``.
    """

    def __init__(
        self, spec: FeatureSet, world: World, prior: SoftValues, takeover: Takeover
    ) -> None:
        self.spec = spec
        self.memory = spec.memory
        self._fns = [_resolve(n).fn for n in spec.names]
        lp = prior.log_policy
        best = (lp >= lp.max(axis=2, keepdims=True) - 1e-9).astype(np.float64)
        self.tables = FeatureTables(
            n_goals=world.n_goals,
            best=np.ascontiguousarray(best.transpose(1, 0, 2)),
            wasted=(world.effect == WRONG_AXIS).astype(np.float64),
            slow=world.cell_type == SLOW,
            mode_good=np.ascontiguousarray(takeover.mode_good.T),
            turn=np.ascontiguousarray(takeover.turn.T),
            switched=world.switched,
        )
        self.n_states = world.n_states
        self._goals = world.n_goals
        used: set[str] = set()
        for n in spec.names:
            u = _resolve(n).uses
            used |= set(HISTORY_FIELDS) if u is None else set(u)
        self.fields = tuple(f for f in HISTORY_FIELDS if f in used)
        self._info_fields = tuple(f for f in self.fields if f != "confident")
        self._uses_conf = "confident" in used

    def history_key(self, info: ContextInfo, confident: bool) -> tuple[object, ...]:
        """The part of the history these features can see: equal keys, equal features."""
        key = tuple(getattr(info, f) for f in self._info_fields)
        return (*key, bool(confident)) if self._uses_conf else key

    def compute_states(
        self, states: ArrayLike, info: ContextInfo, confident: bool
    ) -> NDArray[np.float64]:
        s = np.asarray(states, dtype=np.intp).reshape(-1)
        view = FeatureView(self.tables, s, info, bool(confident))
        shape = (s.size, self._goals, N_INPUTS)
        cols = []
        for name, fn in zip(self.spec.names, self._fns, strict=True):
            col = np.asarray(fn(view), dtype=np.float64)
            try:
                cols.append(np.broadcast_to(col, shape))
            except ValueError as exc:
                raise ValueError(
                    f"feature {name!r} returned shape {col.shape}, not broadcastable to "
                    f"{shape} (states, goals, inputs)"
                ) from exc
        return np.stack(cols, axis=-1)

    def tilt_states(
        self,
        states: ArrayLike,
        info: ContextInfo,
        confident: bool,
        theta: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """``theta . F[n, g, u]`` without materialising F: each feature is added at the
        shape it returns (most are (1, 1, 5) or zero), and zero weights are skipped."""
        s = np.asarray(states, dtype=np.intp).reshape(-1)
        view = FeatureView(self.tables, s, info, bool(confident))
        z = np.zeros((s.size, self._goals, N_INPUTS))
        for w, fn in zip(theta.tolist(), self._fns, strict=True):
            if w != 0.0:
                z += w * np.asarray(fn(view), dtype=np.float64)
        return z

    def compute(self, s: int, ctx: int, confident: bool) -> NDArray[np.float64]:
        out: NDArray[np.float64] = self.compute_states([s], context_info(ctx), confident)[0]
        return out

    def compute_many(
        self, s: ArrayLike, ctx: ArrayLike, confident: ArrayLike
    ) -> NDArray[np.float64]:
        """``F[n, g, u, k]`` for nodes with their own contexts, batched by history."""
        sa = np.asarray(s, dtype=np.intp).reshape(-1)
        ca = np.asarray(ctx).reshape(-1)
        ba = np.asarray(confident, dtype=bool).reshape(-1)
        out = np.empty((sa.size, self._goals, N_INPUTS, self.spec.size))
        groups: dict[tuple[ContextInfo, bool], list[int]] = {}
        for i, (ci, bi) in enumerate(zip(ca.tolist(), ba.tolist(), strict=True)):
            groups.setdefault((context_info(int(ci)), bool(bi)), []).append(i)
        for (info, conf), idx in groups.items():
            out[idx] = self.compute_states(sa[idx], info, conf)
        return out
