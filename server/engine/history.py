"""How the learned user model sees a history xi (ALGORITHMS.md section 5).

The last ``k`` steps (each step is the user's input, what it did, and the robot's action
after it) are packed into one integer ``ctx`` (:func:`encode_step`, :func:`push_context`)
and decoded into a :class:`ContextInfo`. Features name what they read of it by field
(:data:`HISTORY_FIELDS`, and ``NAME@J`` / ``NAME@J=VALUE`` for a remembered step J steps
back); this module parses and checks those names and, for a set of fields read, lists
the histories they can tell apart (:func:`distinct_histories`): a model keeps one table
per such history.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from dataclasses import dataclass
from functools import lru_cache

from .trial import CTX_STEPS, TRIAL_FIELDS, TrialCounters, decode_trial, encode_trial
from .world import ACTION_NAMES, EFFECT_NAMES, INPUT_NAMES, KEEP, N_INPUTS, ROTATE, SWITCH

__all__ = [
    "HISTORY_FIELDS",
    "MAX_MEMORY",
    "STEP_FIELDS",
    "ContextInfo",
    "advance_context",
    "HistoryKeyFn",
    "all_context_codes",
    "all_context_infos",
    "check_fields",
    "context_info",
    "distinct_histories",
    "encode_step",
    "field_key",
    "lag_field",
    "lagged_reads",
    "parse_lag",
    "parse_read",
    "push_context",
    "read_fields",
    "read_name",
]

_BASE = 64  # one step packs into 6 bits


def encode_step(u: int, effect: int, action: int) -> int:
    """One history step as a number in 1..40 (0 means "no step")."""
    return (u * 8 + effect * 2 + action) + 1


def push_context(ctx: int, step: int, memory: int) -> int:
    """Append an encoded step to a context, keeping the last ``memory`` steps (and the
    trial counters above them, unchanged: :func:`advance_context` advances them)."""
    if ctx < CTX_STEPS:
        return int((ctx * _BASE + step) % int(_BASE**memory))
    low = ctx % CTX_STEPS
    return int(ctx - low + (low * _BASE + step) % int(_BASE**memory))


def advance_context(ctx: int, step: int, memory: int, dt: float, counters: TrialCounters) -> int:
    """:func:`push_context`, and the trial counters in ``counters`` advanced by the step
    (``dt``: its time, an automatic switch after it included; see
    :mod:`server.engine.trial`). With no counters it is :func:`push_context`."""
    new = push_context(ctx, step, memory)
    if not counters.any:
        return new
    sw, fi, inp, el = decode_trial(ctx // CTX_STEPS)
    u, a = (step - 1) // 8, (step - 1) % 2
    if counters.switches and a == SWITCH:
        sw += 1
    if counters.fights and u == ROTATE and context_info(ctx).pending:
        fi += 1
    if counters.inputs:
        inp += 1
    if counters.elapsed:
        el += int(round(dt))
    return encode_trial(sw, fi, inp, el) * CTX_STEPS + new % CTX_STEPS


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
    *TRIAL_FIELDS,
)
# "any" field: everything of the remembered steps; a trial counter is read only if declared
_ANY = frozenset(
    (
        *(f for f in HISTORY_FIELDS if f not in TRIAL_FIELDS),
        *(f"{f}@{j}" for j in range(1, MAX_MEMORY + 1) for f in STEP_FIELDS),
    )
)
_ALIASES = {"last_u": "u@1", "last_effect": "effect@1", "last_action": "action@1"}


def lag_field(name: str, j: int) -> str:
    """The name under which a feature declares that it reads step field ``name`` (one of
    :data:`STEP_FIELDS`) ``j`` steps back, e.g. ``lag_field("u", 2) == "u@2"``."""
    field = f"{name}@{j}"
    parse_lag(field)
    return field


def parse_lag(field: str) -> tuple[str, int] | None:
    """``("u", 2)`` for ``"u@2"`` (and for ``"u@2=rotate"``); None for a field without a
    lag; ValueError if bad."""
    read = parse_read(field)
    return None if read is None else (read[0], read[1])


def parse_read(field: str) -> tuple[str, int, int | None] | None:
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


def check_fields(uses: tuple[str, ...]) -> None:
    """ValueError naming every entry of ``uses`` that is no history field a feature may
    declare (see :data:`HISTORY_FIELDS` and :func:`parse_read`)."""
    bad = []
    for f in uses:
        try:
            if parse_lag(f) is None and f not in HISTORY_FIELDS:
                bad.append(f)
        except ValueError:
            bad.append(f)
    if bad:
        raise ValueError(
            f"unknown history fields {sorted(bad)}; valid: {HISTORY_FIELDS}, NAME@J "
            f"(NAME in {STEP_FIELDS}, J in 1..{MAX_MEMORY}: that field J steps back), or "
            f"NAME@J=VALUE (only whether it had that value, e.g. u@2=rotate)"
        )


def read_fields(uses: frozenset[str] | None) -> set[str]:
    """The fields a feature declaring ``uses`` reads, with ``last_u`` and the other
    ``last_*`` written as their lag-1 names; None ("any") is every field and every
    remembered step."""
    return {_ALIASES.get(f, f) for f in (_ANY if uses is None else uses)}


@dataclass(frozen=True, slots=True)
class ContextInfo:
    """What the last k steps say. ``steps``: every remembered step as (input, effect,
    robot action), most recent first; :meth:`u`, :meth:`effect` and :meth:`action` read
    the one ``j`` steps back (j = 1 is the last step; ``-1``, ``-1`` and ``KEEP`` when
    the history has fewer than j steps, as ``last_u``, ``last_effect`` and
    ``last_action`` do for j = 1). ``pending``: an automatic switch is in memory and the
    user has not rotated since; ``since``: inputs the user has made after it (0 = the
    switch came right after the last input). ``switches``, ``fights``, ``inputs``,
    ``elapsed``: the trial counters (:mod:`server.engine.trial`; 0 unless the model
    advances them)."""

    last_u: int
    last_effect: int
    last_action: int
    pending: bool
    since: int
    n_steps: int
    steps: tuple[tuple[int, int, int], ...] = ()
    switches: int = 0
    fights: int = 0
    inputs: int = 0
    elapsed: int = 0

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
        lag = parse_lag(name)
        if lag is None:
            return getattr(self, name)
        return self.step(lag[1])[STEP_FIELDS.index(lag[0])]


@lru_cache(maxsize=1 << 17)
def context_info(ctx: int) -> ContextInfo:
    steps: list[tuple[int, int, int]] = []
    code = ctx % CTX_STEPS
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
    if ctx < CTX_STEPS:
        return ContextInfo(lu, le, la, pending, since, len(steps), tuple(steps))
    sw, fi, inp, el = decode_trial(ctx // CTX_STEPS)
    return ContextInfo(lu, le, la, pending, since, len(steps), tuple(steps), sw, fi, inp, el)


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


#: ``key(info, confident)``: everything of the history a feature's value depends on
HistoryKeyFn = Callable[[ContextInfo, bool], Hashable]


def field_key(
    info: ContextInfo,
    confident: bool,
    plain: tuple[str, ...],
    lagged: tuple[tuple[int, int, int | None], ...],
    uses_conf: bool,
) -> tuple[object, ...]:
    """What of ``info`` (and ``confident``, if ``uses_conf``) the fields read: the
    ``plain`` fields' values, then per ``(lag - 1, field index, value or None)`` in
    ``lagged`` that field of the step (or whether it equals the value)."""
    key: list[object] = [getattr(info, f) for f in plain]
    steps = info.steps
    for j, i, v in lagged:
        x = steps[j][i] if j < len(steps) else _NO_STEP[i]
        key.append(x if v is None else x == v)
    if uses_conf:
        key.append(bool(confident))
    return tuple(key)


@lru_cache(maxsize=64)
def distinct_histories(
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
            key = field_key(info, conf, plain, lagged, uses_conf)
            if keyed:
                key = (*key, *(k(info, conf) for k in keyed))
            seen.setdefault(key, (info, conf))
    return tuple(seen.values())


def lagged_reads(fields: set[str], memory: int) -> list[tuple[int, int, int | None]]:
    """``(lag, field index, value or None)`` of each lagged field read, up to ``memory``,
    sorted; a test against a value is dropped where the whole field is read."""
    out = {
        (r[1], STEP_FIELDS.index(r[0]), r[2])
        for f in fields
        if (r := parse_read(f)) is not None and r[1] <= memory
    }
    full = {(j, i) for j, i, v in out if v is None}
    return sorted(
        (r for r in out if r[2] is None or (r[0], r[1]) not in full),
        key=lambda r: (r[0], r[1], -1 if r[2] is None else r[2]),
    )


def read_name(j: int, i: int, v: int | None) -> str:
    """The field name of a lagged read ``(lag, field index, value or None)``: ``u@2``."""
    name = STEP_FIELDS[i]
    return f"{name}@{j}" if v is None else f"{name}@{j}={_STEP_VALUES[name][v]}"
