"""Trial memory: bounded running summaries of the trial so far (ALGORITHMS.md section 5).

Four counters summarise the whole trial up to the current input, beside the last k
steps of :mod:`server.engine.history`:

===========  ===============================================================  =======
counter      counts                                                           buckets
===========  ===============================================================  =======
switches     automatic switches made so far (a pending one included)          see below
fights       the user's ROTATEs while a switch was pending (undone switches)
inputs       the user's inputs so far
elapsed      model time so far, each step's time (its switch included)
             rounded to a whole unit
===========  ===============================================================  =======

Each counter saturates at its last bucket's edge, so it is advanced exactly (a
saturating sum of non-negative steps is the minimum of the sum and the cap) and takes at
most ``cap + 1`` values. Buckets are declared by their lower edges in
:data:`TRIAL_BUCKETS`; features test buckets (``fight_x_switches[n=3]``). The counters
live in the same integer ``ctx`` as the steps, above them (``ctx // CTX_STEPS``), and
only the counters some feature of the model reads are advanced: a model whose features
read none has the contexts and the numbers it had without trial memory.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "CTX_STEPS",
    "TRIAL_BUCKETS",
    "TRIAL_FIELDS",
    "TrialCounters",
    "bucket_label",
    "bucket_labels",
    "bucket_of",
    "decode_trial",
    "encode_trial",
    "trial_codes",
]

#: the steps part of a context is below this (3 steps of 6 bits); the counters above it
CTX_STEPS = 64**3

#: lower edges of each counter's buckets; the last edge is the counter's cap
TRIAL_BUCKETS: dict[str, tuple[int, ...]] = {
    "switches": (0, 1, 2, 3, 4, 6, 9),
    "fights": (0, 1, 2, 3, 5),
    "inputs": (0, 10, 20, 40, 80),
    "elapsed": (0, 20, 40, 80, 160),
}
TRIAL_FIELDS: tuple[str, ...] = tuple(TRIAL_BUCKETS)
_CAPS = tuple(TRIAL_BUCKETS[f][-1] for f in TRIAL_FIELDS)
_RADIX = tuple(c + 1 for c in _CAPS)


@dataclass(frozen=True, slots=True)
class TrialCounters:
    """Which counters a model advances (the ones its features read)."""

    switches: bool = False
    fights: bool = False
    inputs: bool = False
    elapsed: bool = False

    @classmethod
    def of(cls, fields: set[str] | frozenset[str]) -> TrialCounters:
        return cls(**{f: f in fields for f in TRIAL_FIELDS})

    @property
    def any(self) -> bool:
        return self.switches or self.fights or self.inputs or self.elapsed

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f for f in TRIAL_FIELDS if getattr(self, f))


def encode_trial(switches: int, fights: int, inputs: int, elapsed: int) -> int:
    """The counters' code (mixed radix, each counter capped)."""
    code = 0
    for v, cap, r in zip((switches, fights, inputs, elapsed), _CAPS, _RADIX, strict=True):
        code = code * r + min(int(v), cap)
    return code


@lru_cache(maxsize=1 << 14)
def decode_trial(code: int) -> tuple[int, int, int, int]:
    """``(switches, fights, inputs, elapsed)`` of a counters' code."""
    out = []
    for r in reversed(_RADIX):
        out.append(code % r)
        code //= r
    sw, fi, inp, el = reversed(out)
    return sw, fi, inp, el


def bucket_of(field: str, value: int) -> int:
    """The index of the bucket of ``value`` among ``field``'s buckets."""
    edges = TRIAL_BUCKETS[field]
    i = 0
    while i + 1 < len(edges) and value >= edges[i + 1]:
        i += 1
    return i


def bucket_label(field: str, i: int) -> str:
    """``"3"``, ``"4-5"``, ``"9+"``: bucket i of ``field`` by the values it holds."""
    edges = TRIAL_BUCKETS[field]
    lo = edges[i]
    if i + 1 == len(edges):
        return f"{lo}+"
    hi = edges[i + 1] - 1
    return str(lo) if hi == lo else f"{lo}-{hi}"


def bucket_labels(field: str) -> tuple[str, ...]:
    return tuple(bucket_label(field, i) for i in range(len(TRIAL_BUCKETS[field])))


def trial_codes(
    counters: TrialCounters,
    t: NDArray[np.intp],
    switched: NDArray[np.bool_],
    fought: NDArray[np.bool_],
    dt: NDArray[np.float64],
) -> NDArray[np.int64]:
    """The counters' code before each step of concatenated episodes (vectorised
    :func:`~server.engine.history.advance_context`): ``t`` is each step's index in its
    episode, ``switched`` whether the robot switched after it, ``fought`` whether it was
    a ROTATE while a switch was pending, ``dt`` its time. Counters not in ``counters``
    stay 0."""
    n = t.size
    start = np.flatnonzero(t == 0)
    cols = []
    for name, cap, inc in (
        ("switches", _CAPS[0], switched.astype(np.int64)),
        ("fights", _CAPS[1], fought.astype(np.int64)),
        ("inputs", _CAPS[2], np.ones(n, dtype=np.int64)),
        ("elapsed", _CAPS[3], np.rint(dt).astype(np.int64)),
    ):
        if not getattr(counters, name) or n == 0:
            cols.append(np.zeros(n, dtype=np.int64))
            continue
        total = np.cumsum(inc) - inc  # before this step, over all episodes
        total -= np.repeat(total[start], np.diff(np.append(start, n)))  # from each start
        cols.append(np.minimum(total, cap))
    code = np.zeros(n, dtype=np.int64)
    for col, r in zip(cols, _RADIX, strict=True):
        code = code * r + col
    return code
