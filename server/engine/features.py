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
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .maps import FAST, SLOW
from .values import SoftValues, Takeover
from .world import (
    ACTION_NAMES,
    EFFECT_NAMES,
    INPUT_NAMES,
    KEEP,
    N_INPUTS,
    ROTATE,
    SWITCH,
    WRONG_AXIS,
    World,
)

__all__ = [
    "DEFAULT_FEATURES",
    "DEFAULT_MEMORY",
    "FAMILIES",
    "FEATURES",
    "Family",
    "FamilyParam",
    "ContextInfo",
    "Feature",
    "FeatureSet",
    "FeatureView",
    "BoundFeatures",
    "HISTORY_FIELDS",
    "MAX_MEMORY",
    "STEP_FIELDS",
    "all_context_codes",
    "all_context_infos",
    "context_info",
    "default_features",
    "lag_field",
    "encode_step",
    "expand_features",
    "parse_feature_list",
    "push_context",
    "register_family",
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


STEP_FIELDS: tuple[str, ...] = ("u", "effect", "action")
_STEP_VALUES: dict[str, tuple[str, ...]] = {
    "u": INPUT_NAMES,
    "effect": EFFECT_NAMES,
    "action": ACTION_NAMES,
}
MAX_MEMORY = 3
_NO_STEP: tuple[int, int, int] = (-1, -1, KEEP)
HISTORY_FIELDS: tuple[str, ...] = (
    "last_u",
    "last_effect",
    "last_action",
    "pending",
    "since",
    "n_steps",
    "confident",
)
_ANY = frozenset(
    (*HISTORY_FIELDS, *(f"{f}@{j}" for j in range(1, MAX_MEMORY + 1) for f in STEP_FIELDS))
)
_ALIASES = {"last_u": "u@1", "last_effect": "effect@1", "last_action": "action@1"}


def lag_field(name: str, j: int) -> str:
    """The name under which a feature declares that it reads step field ``name`` (one of
    :data:`STEP_FIELDS`) ``j`` steps back, e.g. ``lag_field("u", 2) == "u@2"``."""
    field = f"{name}@{j}"
    _parse_lag(field)
    return field


def _parse_lag(field: str) -> tuple[str, int] | None:
    """``("u", 2)`` for ``"u@2"`` (and for ``"u@2=rotate"``); None for a field without a
    lag; ValueError if bad."""
    read = _parse_read(field)
    return None if read is None else (read[0], read[1])


def _parse_read(field: str) -> tuple[str, int, int | None] | None:
    """``("u", 2, None)`` for ``"u@2"`` (the whole input two back), ``("u", 2, ROTATE)``
    for ``"u@2=rotate"`` (only whether it was ROTATE); None without a lag."""
    if "@" not in field:
        return None
    name, _, rest = field.partition("@")
    lag, eq, value = rest.partition("=")
    if name not in STEP_FIELDS or not lag.isdigit() or not 1 <= int(lag) <= MAX_MEMORY:
        raise ValueError(
            f"bad history field {field!r}: a lagged field is NAME@J or NAME@J=VALUE with "
            f"NAME in {STEP_FIELDS} and J in 1..{MAX_MEMORY}"
        )
    if not eq:
        return name, int(lag), None
    names = _STEP_VALUES[name]
    if value not in names:
        raise ValueError(
            f"bad history field {field!r}: the value of {name} is one of {', '.join(names)}"
        )
    return name, int(lag), names.index(value)


@dataclass(frozen=True, slots=True)
class ContextInfo:
    """What the last k steps say. ``steps``: every remembered step as (input, effect,
    robot action), most recent first; :meth:`u`, :meth:`effect` and :meth:`action` read
    the one ``j`` steps back (j = 1 is the last step; ``-1``, ``-1`` and ``KEEP`` when
    the history has fewer than j steps, as ``last_u``, ``last_effect`` and
    ``last_action`` do for j = 1). ``pending``: an automatic switch is in memory and the
    user has not rotated since; ``since``: inputs the user has made after it (0 = the
    switch came right after the last input)."""

    last_u: int
    last_effect: int
    last_action: int
    pending: bool
    since: int
    n_steps: int
    steps: tuple[tuple[int, int, int], ...] = ()

    def step(self, j: int) -> tuple[int, int, int]:
        """``(input, effect, action)`` j steps back (j >= 1)."""
        if j < 1:
            raise ValueError(f"a lag is 1 or more, got {j}")
        return self.steps[j - 1] if j <= len(self.steps) else _NO_STEP

    def u(self, j: int) -> int:
        """The user's input j steps back, -1 if there is none."""
        return self.step(j)[0]

    def effect(self, j: int) -> int:
        """What the input j steps back did, -1 if there is none."""
        return self.step(j)[1]

    def action(self, j: int) -> int:
        """The robot's action after the input j steps back (KEEP if there is none)."""
        return self.step(j)[2]

    def field(self, name: str) -> object:
        """A history field by its declared name: ``"pending"``, ``"last_u"``, ``"u@2"``..."""
        lag = _parse_lag(name)
        if lag is None:
            return getattr(self, name)
        return self.step(lag[1])[STEP_FIELDS.index(lag[0])]


@lru_cache(maxsize=1 << 17)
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
        lu, le, la = _NO_STEP
    return ContextInfo(lu, le, la, pending, since, len(steps), tuple(steps))


@lru_cache(maxsize=4)
def all_context_codes(memory: int) -> tuple[int, ...]:
    """Every context code of histories of up to ``memory`` steps, sorted."""
    steps = [encode_step(u, e, a) for u in range(N_INPUTS) for e in range(4) for a in (0, 1)]
    codes = {0}
    frontier = {0}
    for _ in range(memory):
        frontier = {push_context(c, st, memory) for c in frontier for st in steps}
        codes |= frontier
    return tuple(sorted(codes))


@lru_cache(maxsize=4)
def all_context_infos(memory: int) -> tuple[ContextInfo, ...]:
    """Every distinct :class:`ContextInfo` of histories of up to ``memory`` steps (one
    per history: the info holds every remembered step)."""
    return tuple(dict.fromkeys(context_info(c) for c in all_context_codes(memory)))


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
    switched[s]: s with its mode toggled; cell[s]: FAST / SLOW. ``n_goals`` = G.
    """

    n_goals: int
    best: NDArray[np.float64]
    wasted: NDArray[np.float64]
    slow: NDArray[np.bool_]
    mode_good: NDArray[np.bool_]
    turn: NDArray[np.int16]
    switched: NDArray[np.intp]
    cell: NDArray[np.int8]


FeatureFn = Callable[[FeatureView], Any]
#: ``key(info, confident)``: everything of the history a feature's value depends on
HistoryKeyFn = Callable[["ContextInfo", bool], Hashable]


@dataclass(frozen=True)
class Feature:
    """A registered feature. ``uses``: the :class:`ContextInfo` fields it reads (see
    :data:`HISTORY_FIELDS`), a remembered step's field with its lag (``"u@2"``: the
    input two steps back; ``"effect@j"``, ``"action@j"``), plus ``"confident"`` if it
    reads that; None means "any" (the safe default for features loaded as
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


def _check_uses(uses: tuple[str, ...]) -> None:
    bad = []
    for f in uses:
        try:
            if _parse_lag(f) is None and f not in HISTORY_FIELDS:
                bad.append(f)
        except ValueError:
            bad.append(f)
    if bad:
        raise ValueError(
            f"unknown history fields {sorted(bad)}; valid: {HISTORY_FIELDS}, NAME@J "
            f"(NAME in {STEP_FIELDS}, J in 1..{MAX_MEMORY}: that field J steps back), or "
            f"NAME@J=VALUE (only whether it had that value, e.g. u@2=rotate)"
        )


def register_feature(
    name: str, doc: str, *, uses: tuple[str, ...] | None = None
) -> Callable[[FeatureFn], FeatureFn]:
    """Decorator: add a feature to the registry under ``name``. ``uses`` names the
    history fields it reads (see :data:`HISTORY_FIELDS`, and ``"u@j"``, ``"effect@j"``,
    ``"action@j"`` for a remembered step j steps back); None means any."""
    if uses is not None:
        _check_uses(tuple(uses))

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


# -- families ----------------------------------------------------------------------------
#
# A family is a feature written once with parameters: ``fight_x_u[j=2,u=rotate]`` is
# "fight, when the user's input two steps back was ROTATE". Each parameter has a finite
# list of values, so a family is also the set of all its members: ``fight_x_u`` alone
# means every (j, u) with j up to the memory k, ``fight_x_u[u=rotate]`` every j for that
# input, ``fight_x_u[j=1..2]`` a range of lags. Members are ordinary features (the
# learner, the tables and the rollout cache see no difference) named canonically with
# every parameter in the family's order; they are keyed on the predicate they test, so a
# member adds at most two history keys, not one per value of the fields it reads.


@dataclass(frozen=True)
class FamilyParam:
    """One parameter of a family: its ``name``, its ``values`` (what a name may say) and,
    for a parameter that counts steps back, ``offset``: a value ``v`` needs memory
    ``k >= v + offset`` (a lag j: offset 0; inputs since a switch: 1). Expanding a family
    keeps the values the memory allows."""

    name: str
    values: tuple[str, ...]
    offset: int | None = None

    def allowed(self, value: str, memory: int) -> bool:
        return self.offset is None or int(value) + self.offset <= memory


@dataclass(frozen=True)
class Family:
    """A registered feature family: ``make(**params)`` builds the member for one value of
    each parameter (as strings, from :attr:`FamilyParam.values`)."""

    name: str
    doc: str
    params: tuple[FamilyParam, ...]
    make: Callable[..., Feature]

    def member_name(self, values: dict[str, str]) -> str:
        inner = ",".join(f"{p.name}={values[p.name]}" for p in self.params)
        return f"{self.name}[{inner}]"

    def members(self, memory: int, fixed: dict[str, tuple[str, ...]] | None = None) -> list[str]:
        """Canonical member names: every combination of the values in ``fixed`` (a
        parameter left out takes all its values; lags at most ``memory``)."""
        fixed = fixed or {}
        combos: list[dict[str, str]] = [{}]
        for p in self.params:
            vals = fixed.get(p.name)
            if vals is None:
                vals = tuple(v for v in p.values if p.allowed(v, memory))
            combos = [{**c, p.name: v} for c in combos for v in vals]
        return [self.member_name(c) for c in combos]


FAMILIES: dict[str, Family] = {}


def register_family(family: Family) -> Family:
    """Add a family to the registry (its name must not clash with a feature's)."""
    if family.name in FAMILIES or family.name in FEATURES:
        raise ValueError(f"feature family {family.name!r} is already registered")
    if not family.params:
        raise ValueError(f"family {family.name!r} has no parameters; register a feature")
    FAMILIES[family.name] = family
    return family


_LAGS = tuple(str(j) for j in range(1, MAX_MEMORY + 1))
_INPUT_VALUES = INPUT_NAMES
_EFFECT_VALUES = EFFECT_NAMES
_ACTION_VALUES = ACTION_NAMES
_CELL_VALUES = ("fast", "slow")


def _lagged_fight(field: str, names: tuple[str, ...]) -> Callable[..., Feature]:
    idx = STEP_FIELDS.index(field)
    label = {"u": "input", "effect": "effect", "action": "robot action"}[field]

    def make(j: str, **value: str) -> Feature:
        lag, want = int(j), names.index(value[field])
        fam = f"fight_x_{field}"

        def hit(info: ContextInfo) -> bool:
            return info.pending and info.step(lag)[idx] == want

        def fn(v: FeatureView) -> NDArray[np.float64]:
            return _ROT if hit(v.info) else _ZERO

        def key(info: ContextInfo, confident: bool) -> bool:
            return hit(info)

        name = f"{fam}[j={j},{field}={value[field]}]"
        doc = f"fight, when the {label} {j} step(s) back was {value[field]}"
        uses = frozenset(("pending", f"{field}@{lag}={value[field]}"))
        return Feature(name, fn, doc, uses, key)

    return make


for _field, _names, _what in (
    ("u", _INPUT_VALUES, "the user's input"),
    ("effect", _EFFECT_VALUES, "what the input did"),
    ("action", _ACTION_VALUES, "the robot's action after the input"),
):
    register_family(
        Family(
            f"fight_x_{_field}",
            f"fight (ROTATE while an automatic switch is pending), when {_what} j steps "
            f"back was {_field}",
            (FamilyParam("j", _LAGS, offset=0), FamilyParam(_field, _names)),
            _lagged_fight(_field, _names),
        )
    )


def _make_fight_x_since(n: str) -> Feature:
    since = int(n)

    def hit(info: ContextInfo) -> bool:
        return info.pending and info.since == since

    def fn(v: FeatureView) -> NDArray[np.float64]:
        return _ROT if hit(v.info) else _ZERO

    return Feature(
        f"fight_x_since[n={n}]",
        fn,
        f"fight, when the pending switch came {n} input(s) before the last one",
        frozenset(("pending", "since")),
        lambda info, confident: hit(info),
    )


register_family(
    Family(
        "fight_x_since",
        "fight, when the pending switch came n inputs before the last one (n = 0: right after it)",
        (FamilyParam("n", tuple(str(n) for n in range(MAX_MEMORY)), offset=1),),
        _make_fight_x_since,
    )
)


def _make_fight_x_cell(cell: str) -> Feature:
    code = {"fast": FAST, "slow": SLOW}[cell]

    def fn(v: FeatureView) -> NDArray[np.float64]:
        if not v.info.pending:
            return _ZERO
        out: NDArray[np.float64] = _ROT * (v.tables.cell[v.s] == code)[:, None, None]
        return out

    return Feature(
        f"fight_x_cell[cell={cell}]",
        fn,
        f"fight, on a {cell} cell",
        frozenset(("pending",)),
        lambda info, confident: info.pending,
    )


register_family(
    Family(
        "fight_x_cell",
        "fight, on a cell of the given type (fast or slow)",
        (FamilyParam("cell", _CELL_VALUES),),
        _make_fight_x_cell,
    )
)


def parse_feature_list(spec: str) -> list[str]:
    """``"rotate,fight_x_u[j=1..3,u=rotate],lab:f"`` -> its items: split on commas
    outside square brackets, blanks stripped. ValueError on an empty item or an
    unbalanced bracket."""
    items: list[str] = []
    depth, cur = 0, list[str]()
    for ch in spec:
        if ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
            if depth < 0:
                raise ValueError(f"unbalanced ']' in feature list {spec!r}")
        if ch == "," and depth == 0:
            items.append("".join(cur).strip())
            cur = []
        else:
            cur.append(ch)
    if depth:
        raise ValueError(f"unbalanced '[' in feature list {spec!r}")
    items.append("".join(cur).strip())
    if any(not it for it in items):
        raise ValueError(f"empty item in feature list {spec!r} (two commas, or one at an end)")
    return items


def _parse_member(name: str) -> tuple[Family, dict[str, tuple[str, ...]]] | None:
    """``fight_x_u[j=1..2,u=rotate]`` -> (family, {"j": ("1", "2"), "u": ("rotate",)});
    a bare family name -> (family, {}); None if ``name`` names no family."""
    base, br, rest = name.partition("[")
    fam = FAMILIES.get(base.strip())
    if fam is None:
        return None
    if not br:
        return fam, {}
    if not rest.endswith("]"):
        raise ValueError(f"feature {name!r}: parameters go in [...] at the end")
    params = {p.name: p for p in fam.params}
    fixed: dict[str, tuple[str, ...]] = {}
    for part in filter(None, (x.strip() for x in rest[:-1].split(","))):
        key, eq, val = part.partition("=")
        key, val = key.strip(), val.strip()
        p = params.get(key)
        if not eq or p is None:
            raise ValueError(
                f"feature {name!r}: {part!r} is not PARAM=VALUE with PARAM one of "
                f"{', '.join(params)}"
            )
        if key in fixed:
            raise ValueError(f"feature {name!r}: {key} is given twice")
        if p.offset is not None and ".." in val:
            lo, _, hi = val.partition("..")
            if not (lo.isdigit() and hi.isdigit()):
                raise ValueError(f"feature {name!r}: {key}={val} is not a range A..B")
            vals = tuple(str(v) for v in range(int(lo), int(hi) + 1))
        else:
            vals = (val,)
        bad = [v for v in vals if v not in p.values]
        if bad or not vals:
            raise ValueError(f"feature {name!r}: {key} may be {', '.join(p.values)}, got {val!r}")
        fixed[key] = vals
    return fam, fixed


def expand_features(names: Sequence[str], memory: int) -> tuple[str, ...]:
    """Canonical feature names for a researcher's list: each item is a registered
    feature, ``default`` (:func:`default_features` at ``memory``), a family (every
    member, lags up to ``memory``), a family with some parameters (``fight_x_u[u=rotate]``,
    ``fight_x_u[j=1..2,u=rotate]``) or ``module:function``. Duplicates are dropped (the
    first stays). ValueError naming what is valid for anything else."""
    out: dict[str, None] = {}
    for raw in names:
        name = raw.strip()
        if name == "default":
            out.update(dict.fromkeys(default_features(memory)))
            continue
        parsed = _parse_member(name)
        if parsed is not None:
            fam, fixed = parsed
            deep = [
                f"{p.name}={v}"
                for p in fam.params
                for v in fixed.get(p.name, ())
                if not p.allowed(v, memory)
            ]
            if deep:
                raise ValueError(
                    f"feature {name!r}: {', '.join(deep)} reads further back than the "
                    f"memory k = {memory}"
                )
            members = fam.members(memory, fixed)
            if not members:
                raise ValueError(f"feature family {name!r} has no member at memory k = {memory}")
            out.update(dict.fromkeys(members))
            continue
        _resolve(name)  # a feature, module:function, or a clear error
        out[name] = None
    if not out:
        raise ValueError("no features given")
    return tuple(out)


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


def default_features(memory: int = DEFAULT_MEMORY) -> tuple[str, ...]:
    """The default feature set at memory k: the eleven features of the paper's
    experiment and ``fight_x_u[u=rotate]`` (fight, when the user rotated by hand j
    inputs back) for every j <= k. Chosen on the runs in docs/results.md."""
    lags = tuple(f"fight_x_u[j={j},u=rotate]" for j in range(1, memory + 1))
    return (*_PLAIN_DEFAULTS, *lags)


#: :func:`default_features` at the default memory
DEFAULT_FEATURES: tuple[str, ...] = default_features(DEFAULT_MEMORY)


@lru_cache(maxsize=1024)
def _member(name: str) -> Feature | None:
    """The family member a canonical name (every parameter, one value each) names."""
    parsed = _parse_member(name)
    if parsed is None:
        return None
    fam, fixed = parsed
    if set(fixed) != {p.name for p in fam.params} or any(len(v) != 1 for v in fixed.values()):
        raise ValueError(
            f"{name!r} names several features of family {fam.name!r}: a feature set "
            f"lists its members one by one (expand_features does it)"
        )
    canonical = fam.member_name({k: v[0] for k, v in fixed.items()})
    if canonical != name:
        raise ValueError(f"feature {name!r}: write it as {canonical!r}")
    return fam.make(**{k: v[0] for k, v in fixed.items()})


def _resolve(name: str) -> Feature:
    if name in FEATURES:
        return FEATURES[name]
    member = _member(name)
    if member is not None:
        return member
    if ":" in name:
        module, _, attr = name.partition(":")
        try:
            obj = getattr(importlib.import_module(module), attr)
        except Exception as exc:  # ImportError, AttributeError, or any error in the module
            raise ValueError(f"cannot load feature {name!r} ({type(exc).__name__}: {exc})") from exc
        if isinstance(obj, Feature):
            return obj
        if callable(obj):
            # a function registered with @register_feature keeps the fields it declared
            known = next((f for f in FEATURES.values() if f.fn is obj), None)
            if known is not None:
                return Feature(name, obj, known.doc, known.uses, known.key)
            uses = getattr(obj, "uses", None)
            if uses is not None:
                _check_uses(tuple(uses))
            doc = (obj.__doc__ or "").strip()
            return Feature(name, obj, doc, None if uses is None else frozenset(uses))
        raise ValueError(f"feature {name!r} is not callable")
    valid = ", ".join(sorted(FEATURES))
    fams = ", ".join(
        f"{f.name}[{','.join(p.name + '=...' for p in f.params)}]" for f in FAMILIES.values()
    )
    raise ValueError(
        f"unknown feature {name!r}; valid: {valid}; families {fams}; or module:function"
    )


@dataclass(frozen=True)
class FeatureSet:
    """Which features, the memory k (1..3) and the confidence threshold. ``names``
    left out: :func:`default_features` at that memory."""

    names: tuple[str, ...] = ()
    memory: int = DEFAULT_MEMORY
    confidence: float = 0.6

    def __post_init__(self) -> None:
        if not 1 <= self.memory <= 3:
            raise ValueError(f"feature memory k must be 1, 2 or 3, got {self.memory}")
        if not self.names:
            object.__setattr__(self, "names", default_features(self.memory))
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence threshold must be in (0, 1), got {self.confidence}")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"duplicate feature names in {self.names}")
        for n in self.names:
            uses = _resolve(n).uses
            deep = [f for f in uses or () if (lag := _parse_lag(f)) and lag[1] > self.memory]
            if deep:
                raise ValueError(
                    f"feature {n!r} reads {sorted(deep)}, further back than the memory "
                    f"k = {self.memory}"
                )

    @property
    def size(self) -> int:
        return len(self.names)

    def bind(self, world: World, prior: SoftValues, takeover: Takeover) -> BoundFeatures:
        return BoundFeatures(self, world, prior, takeover)


def _key(
    info: ContextInfo,
    confident: bool,
    plain: tuple[str, ...],
    lagged: tuple[tuple[int, int, int | None], ...],
    uses_conf: bool,
) -> tuple[object, ...]:
    key: list[object] = [getattr(info, f) for f in plain]
    steps = info.steps
    for j, i, v in lagged:
        x = steps[j][i] if j < len(steps) else _NO_STEP[i]
        key.append(x if v is None else x == v)
    if uses_conf:
        key.append(bool(confident))
    return tuple(key)


@lru_cache(maxsize=64)
def _histories(
    memory: int,
    plain: tuple[str, ...],
    lagged: tuple[tuple[int, int, int | None], ...],
    uses_conf: bool,
    keyed: tuple[HistoryKeyFn, ...] = (),
) -> tuple[tuple[ContextInfo, bool], ...]:
    """A representative (info, confident) per distinct history key (shared by every
    model whose features read the same fields: DAgger's rounds, the trainer's swaps),
    the shortest histories first."""
    seen: dict[tuple[object, ...], tuple[ContextInfo, bool]] = {}
    for c in all_context_codes(memory):
        info = context_info(c)
        for conf in (False, True):
            key = _key(info, conf, plain, lagged, uses_conf)
            if keyed:
                key = (*key, *(k(info, conf) for k in keyed))
            seen.setdefault(key, (info, conf))
    return tuple(seen.values())


def _reads(fields: set[str], memory: int) -> list[tuple[int, int, int | None]]:
    """``(lag, field index, value or None)`` of each lagged field read, up to ``memory``,
    sorted; a test against a value is dropped where the whole field is read."""
    out = {
        (r[1], STEP_FIELDS.index(r[0]), r[2])
        for f in fields
        if (r := _parse_read(f)) is not None and r[1] <= memory
    }
    full = {(j, i) for j, i, v in out if v is None}
    return sorted(
        (r for r in out if r[2] is None or (r[0], r[1]) not in full),
        key=lambda r: (r[0], r[1], -1 if r[2] is None else r[2]),
    )


def _read_name(j: int, i: int, v: int | None) -> str:
    name = STEP_FIELDS[i]
    return f"{name}@{j}" if v is None else f"{name}@{j}={_STEP_VALUES[name][v]}"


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
            cell=world.cell_type,
        )
        self.n_states = world.n_states
        self._goals = world.n_goals
        used: set[str] = set()  # fields the features without a key read
        reach: set[str] = set()  # fields any feature reads (how far back, for rollouts)
        keyed: list[HistoryKeyFn] = []
        for n in spec.names:
            feat = _resolve(n)
            # None: any field, and every remembered step
            u: frozenset[str] = _ANY if feat.uses is None else feat.uses
            fields = {_ALIASES.get(f, f) for f in u}
            reach |= fields
            if feat.key is not None:
                keyed.append(feat.key)
            else:
                used |= fields
        lagged = _reads(used, spec.memory)
        plain = tuple(f for f in HISTORY_FIELDS if f in used and f != "confident")
        #: the fields the features without a key read, ``"confident"`` last if they read it
        self.fields = (
            *plain,
            *(_read_name(j, i, v) for j, i, v in lagged),
            *(("confident",) if "confident" in used else ()),
        )
        self._plain = plain
        self._lagged = tuple((j - 1, i, v) for j, i, v in lagged)
        self._uses_conf = "confident" in used
        self._keyed = tuple(keyed)
        # The rollout keys its cache on pending, since and n_steps (which a push updates
        # from their old values and the step alone) and on the remembered steps, each
        # projected on what is read of it now or will be after later pushes: the step j
        # back keeps the fields (or the tests of a field against a value, ``u@2=rotate``)
        # read at lags j and deeper. So pushing a step gives a key that depends on the old
        # key and the step only, and the key decides every history key these features see
        # further down the rollout.
        reads = _reads(reach, spec.memory)
        self.max_lag = max([0, *(j for j, _, _ in reads)])
        project = []
        for pos in range(1, self.max_lag + 1):
            full = sorted({i for j, i, v in reads if j >= pos and v is None})
            tests = sorted(
                {(i, v) for j, i, v in reads if j >= pos and v is not None and i not in full}
            )
            project.append((tuple(full), tuple(tests)))
        self._project = tuple(project)
        self._histories: tuple[tuple[ContextInfo, bool], ...] | None = None

    def history_key(self, info: ContextInfo, confident: bool) -> tuple[object, ...]:
        """The part of the history these features can see: equal keys, equal features."""
        key = _key(info, confident, self._plain, self._lagged, self._uses_conf)
        if self._keyed:
            return (*key, *(k(info, confident) for k in self._keyed))
        return key

    def rollout_key(self, info: ContextInfo) -> tuple[object, ...]:
        """What decides a rollout from this history (without ``confident``): pending,
        since, n_steps and, of each step back to the deepest lag these features read, the
        fields read of it now or after later pushes."""
        steps = info.steps
        proj = tuple(
            (*(steps[pos][i] for i in full), *(steps[pos][i] == v for i, v in tests))
            for pos, (full, tests) in enumerate(self._project[: len(steps)])
        )
        return (info.pending, info.since, info.n_steps, proj)

    def histories(self) -> tuple[tuple[ContextInfo, bool], ...]:
        """One (info, confident) per distinct :meth:`history_key` over every history of
        up to k steps: what a model needs a table for."""
        if self._histories is None:
            self._histories = _histories(
                self.memory, self._plain, self._lagged, self._uses_conf, self._keyed
            )
        return self._histories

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
