"""Bounded-memory features f(u, xi, g) of the learned user model (ALGORITHMS.md section 5).

A history xi is summarised by the current state ``s``, the last ``k`` steps (each step is
the user's input, what it did, and the robot's action after it) packed into one integer
``ctx``, and ``confident``: whether the belief's largest entry was at least a threshold
when the assistant decided (frozen over a rollout, so that per-goal values stay
independent of the belief and can be cached).

Features are a registry: a feature is a function of a :class:`FeatureView` returning an
array broadcastable to ``(G, 5)`` (goals x inputs). Add one with
:func:`register_feature` or name it as ``"module:function"``; the solver never changes.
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
    "context_info",
    "encode_step",
    "push_context",
    "register_feature",
]

_BASE = 64  # one step packs into 6 bits
_ONEHOT: NDArray[np.float64] = np.eye(N_INPUTS)
_ROT: NDArray[np.float64] = _ONEHOT[ROTATE][None, :]
_ZERO: NDArray[np.float64] = np.zeros((1, N_INPUTS))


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


class FeatureView:
    """What a feature function may read: precomputed per-map tables plus this node."""

    __slots__ = ("tables", "s", "info", "confident")

    def __init__(self, tables: FeatureTables, s: int, info: ContextInfo, confident: bool) -> None:
        self.tables = tables
        self.s = s
        self.info = info
        self.confident = confident


@dataclass(frozen=True)
class FeatureTables:
    """Per-map tables the built-in features read.

    best[g, s, u]: u is a most likely input of p_me at s for goal g; wasted[s, u]: u is a
    key along the other axis; slow[s]; mode_good[g, s]: s's mode is a best mode for g;
    turn[g, s]: moves before the optimal path for g in s's mode needs a switch;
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
    name: str
    fn: FeatureFn
    doc: str


FEATURES: dict[str, Feature] = {}


def register_feature(name: str, doc: str) -> Callable[[FeatureFn], FeatureFn]:
    """Decorator: add a feature to the registry under ``name``."""

    def deco(fn: FeatureFn) -> FeatureFn:
        if name in FEATURES:
            raise ValueError(f"feature {name!r} is already registered")
        FEATURES[name] = Feature(name, fn, doc)
        return fn

    return deco


def _fight(v: FeatureView) -> NDArray[np.float64]:
    return _ROT if v.info.pending else _ZERO


@register_feature("rotate", "u is ROTATE (the user switches mode by hand)")
def _f_rotate(v: FeatureView) -> NDArray[np.float64]:
    return _ROT


@register_feature("wasted", "u is a key along the other axis (does nothing)")
def _f_wasted(v: FeatureView) -> NDArray[np.float64]:
    w: NDArray[np.float64] = v.tables.wasted[v.s][None, :]
    return w


@register_feature("best_move", "u is a most likely input of p_me for g")
def _f_best(v: FeatureView) -> NDArray[np.float64]:
    return v.tables.best[:, v.s, :]


@register_feature("repeat", "u repeats the user's previous input")
def _f_repeat(v: FeatureView) -> NDArray[np.float64]:
    lu = v.info.last_u
    return _ONEHOT[lu][None, :] if lu >= 0 else _ZERO


@register_feature("fight", "u undoes an automatic switch made within the last k steps")
def _f_fight(v: FeatureView) -> NDArray[np.float64]:
    return _fight(v)


@register_feature("fight_x_good_mode", "fight, when the switch put the robot in a best mode for g")
def _f_fight_good(v: FeatureView) -> NDArray[np.float64]:
    if not v.info.pending:
        return _ZERO
    out: NDArray[np.float64] = _ROT * v.tables.mode_good[:, v.s][:, None]
    return out


@register_feature("fight_x_slow", "fight, on a slow cell")
def _f_fight_slow(v: FeatureView) -> NDArray[np.float64]:
    return _fight(v) if v.tables.slow[v.s] else _ZERO


@register_feature("fight_x_confident", "fight, while the belief was confident")
def _f_fight_conf(v: FeatureView) -> NDArray[np.float64]:
    return _fight(v) if v.confident else _ZERO


@register_feature(
    "fight_x_early", "fight, when the old mode still had 2+ moves to go for g (an early switch)"
)
def _f_fight_early(v: FeatureView) -> NDArray[np.float64]:
    if not v.info.pending:
        return _ZERO
    t = v.tables
    out: NDArray[np.float64] = _ROT * (t.turn[:, t.switched[v.s]] >= 2)[:, None]
    return out


@register_feature("confusion", "u is a wrong-axis key while an automatic switch is in memory")
def _f_confusion(v: FeatureView) -> NDArray[np.float64]:
    return v.tables.wasted[v.s][None, :] if v.info.pending else _ZERO


@register_feature("accept_best", "u is the best move for g while an automatic switch is in memory")
def _f_accept(v: FeatureView) -> NDArray[np.float64]:
    return v.tables.best[:, v.s, :] if v.info.pending else _ZERO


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
        except (ImportError, AttributeError) as exc:
            raise ValueError(f"cannot load feature {name!r}: {exc}") from exc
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
    """A feature set bound to one map and prior: ``compute(s, ctx, confident)`` gives
    ``F[g, u, k]``."""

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
            best=best,
            wasted=(world.effect == WRONG_AXIS).astype(np.float64),
            slow=world.cell_type == SLOW,
            mode_good=takeover.mode_good,
            turn=takeover.turn,
            switched=world.switched,
        )
        self._shape = (world.n_goals, N_INPUTS)

    def compute(self, s: int, ctx: int, confident: bool) -> NDArray[np.float64]:
        view = FeatureView(self.tables, s, context_info(ctx), confident)
        shape = self._shape
        cols = [np.broadcast_to(fn(view), shape) for fn in self._fns]
        return np.stack(cols, axis=-1)

    def compute_many(
        self, s: ArrayLike, ctx: ArrayLike, confident: ArrayLike
    ) -> NDArray[np.float64]:
        """``F[n, g, u, k]`` for a batch of nodes."""
        sa, ca, ba = np.asarray(s), np.asarray(ctx), np.asarray(confident)
        out = np.empty((sa.size, *self._shape, self.spec.size))
        for i, (si, ci, bi) in enumerate(zip(sa, ca, ba, strict=True)):
            out[i] = self.compute(int(si), int(ci), bool(bi))
        return out
