"""The registry of features f(u, xi, g) of the learned user model (ALGORITHMS.md section 5).

A feature is a function of a :class:`FeatureView` (a batch of N states sharing one
decoded history, :class:`~server.engine.history.ContextInfo`, and one ``confident``
flag: whether the belief's largest entry was at least a threshold when the assistant
decided) returning an array broadcastable to ``(N, G, 5)`` (states x goals x inputs).
Add one with :func:`register_feature`; the solver never changes. This module holds the
eleven built-in features and the default feature set; ``server.engine.families`` adds
parametrised families and resolves names (``module:function`` too), and
``server.engine.featureset`` binds a chosen set to a map.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .history import ContextInfo, HistoryKeyFn, check_fields
from .world import N_INPUTS, ROTATE

__all__ = [
    "DEFAULT_FEATURES",
    "DEFAULT_MEMORY",
    "FEATURES",
    "NOTHING",
    "ROTATE_ONLY",
    "Feature",
    "FeatureFn",
    "FeatureTables",
    "FeatureView",
    "default_features",
    "register_feature",
]

_ONEHOT: NDArray[np.float64] = np.eye(N_INPUTS)
#: a feature's value that is 1 for u = ROTATE only, shape (1, 1, 5)
ROTATE_ONLY: NDArray[np.float64] = _ONEHOT[ROTATE][None, None, :]
#: a feature's value that is 0 everywhere, shape (1, 1, 5)
NOTHING: NDArray[np.float64] = np.zeros((1, 1, N_INPUTS))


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
    switched[s]: s with its mode toggled; cell[s]: FAST / SLOW; mode[s]: 0 (H) or 1 (V);
    dist[s, g]: path distance in cells to g's cell (``geometry.path_distance``), and
    dist_bin[s, g] its bin of ``geometry.DIST_BINS``; togo[s, g]: the takeover cost to go
    (the robot switching for a user who moves optimally). ``n_goals`` = G.
    """

    n_goals: int
    best: NDArray[np.float64]
    wasted: NDArray[np.float64]
    slow: NDArray[np.bool_]
    mode_good: NDArray[np.bool_]
    turn: NDArray[np.int16]
    switched: NDArray[np.intp]
    cell: NDArray[np.int8]
    mode: NDArray[np.int8]
    dist: NDArray[np.float64]
    dist_bin: NDArray[np.int8]
    togo: NDArray[np.float64]


FeatureFn = Callable[[FeatureView], Any]


@dataclass(frozen=True)
class Feature:
    """A registered feature. ``uses``: the :class:`ContextInfo` fields it reads (see
    :data:`~server.engine.history.HISTORY_FIELDS`), a remembered step's field with its
    lag (``"u@2"``: the input two steps back; ``"effect@j"``, ``"action@j"``), plus
    ``"confident"`` if it reads that; None means "any" (the safe default for features loaded as
    ``module:function``). A model keeps one table per distinct value of the fields its
    features use, so declaring them keeps models small and fast.

    ``key``, optional: a function of ``(info, confident)`` returning everything of the
    history the feature's value depends on (equal keys must give equal values). A
    feature with a key is keyed on it instead of on the values of its ``uses`` fields,
    which then only say how far back it reads (the rollout cache needs that). Families
    give their members keys: ``fight_x_u[j=2,u=rotate]`` is keyed on "pending and the
    input two back was ROTATE", two values instead of the 2 x 6 of its fields."""

    name: str
    fn: FeatureFn
    doc: str
    uses: frozenset[str] | None = None
    key: HistoryKeyFn | None = None


FEATURES: dict[str, Feature] = {}


def register_feature(
    name: str, doc: str, *, uses: tuple[str, ...] | None = None
) -> Callable[[FeatureFn], FeatureFn]:
    """Decorator: add a feature to the registry under ``name``. ``uses`` names the
    history fields it reads (see :data:`~server.engine.history.HISTORY_FIELDS`, and
    ``"u@j"``, ``"effect@j"``, ``"action@j"`` for a remembered step j steps back); None
    means any."""
    if uses is not None:
        check_fields(tuple(uses))

    def deco(fn: FeatureFn) -> FeatureFn:
        if name in FEATURES:
            raise ValueError(f"feature {name!r} is already registered")
        FEATURES[name] = Feature(name, fn, doc, None if uses is None else frozenset(uses))
        return fn

    return deco


def _fight(v: FeatureView) -> NDArray[np.float64]:
    return ROTATE_ONLY if v.info.pending else NOTHING


@register_feature("rotate", "u is ROTATE (the user switches mode by hand)", uses=())
def _f_rotate(v: FeatureView) -> NDArray[np.float64]:
    return ROTATE_ONLY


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
    return _ONEHOT[lu][None, None, :] if lu >= 0 else NOTHING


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
        return NOTHING
    out: NDArray[np.float64] = ROTATE_ONLY * v.tables.mode_good[v.s][:, :, None]
    return out


@register_feature("fight_x_slow", "fight, on a slow cell", uses=("pending",))
def _f_fight_slow(v: FeatureView) -> NDArray[np.float64]:
    if not v.info.pending:
        return NOTHING
    out: NDArray[np.float64] = ROTATE_ONLY * v.tables.slow[v.s][:, None, None]
    return out


@register_feature(
    "fight_x_confident", "fight, while the belief was confident", uses=("pending", "confident")
)
def _f_fight_conf(v: FeatureView) -> NDArray[np.float64]:
    return _fight(v) if v.confident else NOTHING


@register_feature(
    "fight_x_early",
    "fight, when the old mode still had 2+ moves to go for g (an early switch)",
    uses=("pending",),
)
def _f_fight_early(v: FeatureView) -> NDArray[np.float64]:
    if not v.info.pending:
        return NOTHING
    t = v.tables
    out: NDArray[np.float64] = ROTATE_ONLY * (t.turn[t.switched[v.s]] >= 2)[:, :, None]
    return out


@register_feature(
    "confusion", "u is a wrong-axis key while an automatic switch is in memory", uses=("pending",)
)
def _f_confusion(v: FeatureView) -> NDArray[np.float64]:
    return _f_wasted(v) if v.info.pending else NOTHING


@register_feature(
    "accept_best",
    "u is the best move for g while an automatic switch is in memory",
    uses=("pending",),
)
def _f_accept(v: FeatureView) -> NDArray[np.float64]:
    return _f_best(v) if v.info.pending else NOTHING


#: the default memory k: the owner population's rule needs three steps (docs/results.md)
DEFAULT_MEMORY = 3

_PLAIN_DEFAULTS: tuple[str, ...] = (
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


#: what the defaults add beyond the lagged members (issue 29, docs/results.md): the mode the
#: switch chose and the path distance to the goal; both read per-map tables only, so they
#: add no table. The trial counters' families (``fight_x_switches``...) are not defaults:
#: on little data the switches made so far stand in for other causes of fights
_CONTEXT_DEFAULTS: tuple[str, ...] = (
    "fight_x_mode[mode=h]",
    "fight_x_mode[mode=v]",
    "fight_x_dist[d=0-2]",
    "fight_x_dist[d=3-5]",
    "fight_x_dist[d=6-9]",
    "fight_x_dist[d=10-15]",
    "fight_x_dist[d=16+]",
)


def default_features(memory: int = DEFAULT_MEMORY) -> tuple[str, ...]:
    """The default feature set at memory k: the eleven features of the paper's
    experiment, ``fight_x_u[u=rotate]`` (fight, when the user rotated by hand j inputs
    back) for every j <= k, and every member of ``fight_x_mode`` and ``fight_x_dist``
    (issue 29). Chosen on the runs in docs/results.md."""
    lags = tuple(f"fight_x_u[j={j},u=rotate]" for j in range(1, memory + 1))
    return (*_PLAIN_DEFAULTS, *lags, *_CONTEXT_DEFAULTS)


#: :func:`default_features` at the default memory
DEFAULT_FEATURES: tuple[str, ...] = default_features(DEFAULT_MEMORY)
