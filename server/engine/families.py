"""Feature families and feature names (ALGORITHMS.md section 5).

A family is a feature written once with parameters: ``fight_x_u[j=2,u=rotate]`` is
"fight, when the user's input two steps back was ROTATE". Each parameter has a finite
list of values, so a family is also the set of all its members: ``fight_x_u`` alone
means every (j, u) with j up to the memory k, ``fight_x_u[u=rotate]`` every j for that
input, ``fight_x_u[j=1..2]`` a range of lags. Members are ordinary features (the
learner, the tables and the rollout cache see no difference) named canonically with
every parameter in the family's order; they are keyed on the predicate they test, so a
member adds at most two history keys, not one per value of the fields it reads.

Since a name may be a feature, a family member or ``module:function``, the names a
researcher writes are read here: :func:`parse_feature_list` splits a list,
:func:`expand_features` expands it, :func:`resolve_feature` gives the feature one
canonical name names.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from .features import FEATURES, NOTHING, ROTATE_ONLY, Feature, FeatureView, default_features
from .history import MAX_MEMORY, STEP_FIELDS, ContextInfo, check_fields
from .maps import FAST, SLOW
from .world import ACTION_NAMES, EFFECT_NAMES, INPUT_NAMES

__all__ = [
    "FAMILIES",
    "Family",
    "FamilyParam",
    "expand_features",
    "parse_feature_list",
    "register_family",
    "resolve_feature",
]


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
            return ROTATE_ONLY if hit(v.info) else NOTHING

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
        return ROTATE_ONLY if hit(v.info) else NOTHING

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
            return NOTHING
        out: NDArray[np.float64] = ROTATE_ONLY * (v.tables.cell[v.s] == code)[:, None, None]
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
        resolve_feature(name)  # a feature, module:function, or a clear error
        out[name] = None
    if not out:
        raise ValueError("no features given")
    return tuple(out)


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


def resolve_feature(name: str) -> Feature:
    """The feature ``name`` names: a registered feature, a family member by its
    canonical name, or ``module:function`` (a function, or a :class:`Feature` object).
    ValueError naming what is valid for anything else."""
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
                check_fields(tuple(uses))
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
