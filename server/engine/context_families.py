"""Feature families over the map relative to the goal, the robot's mode and the trial
so far (ALGORITHMS.md section 5; ``server.engine.families`` has the lagged ones).

- ``fight_x_mode[mode=M]``: fight, and the switch left the robot in mode M;
- ``fight_x_dist[d=D]``: fight, with the robot D cells from the goal (path distance,
  :data:`~server.engine.geometry.DIST_BINS`);
- ``fight_x_switches[n=N]``, ``fight_x_fights[n=N]``, ``fight_x_inputs[n=N]``,
  ``fight_x_elapsed[t=T]``: fight, when the trial's counter is in that bucket
  (:data:`~server.engine.trial.TRIAL_BUCKETS`; the switches counted include the pending
  one).

The first two read per-map tables only, so their members add no history key beyond
``pending`` (no table cost); a trial member adds at most two (pending and in the bucket,
or not), and makes the model advance that counter.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from .families import Family, FamilyParam, register_family
from .features import NOTHING, ROTATE_ONLY, Feature, FeatureView
from .geometry import DIST_BINS
from .history import ContextInfo
from .trial import bucket_labels, bucket_of

__all__ = ["DIST_LABELS", "MODE_VALUES"]

MODE_VALUES = ("h", "v")
DIST_LABELS: tuple[str, ...] = tuple(
    f"{lo}+" if i + 1 == len(DIST_BINS) else f"{lo}-{DIST_BINS[i + 1] - 1}"
    for i, lo in enumerate(DIST_BINS)
)


def _pending(info: ContextInfo, confident: bool) -> bool:
    return info.pending


def _make_fight_x_mode(mode: str) -> Feature:
    want = MODE_VALUES.index(mode)

    def fn(v: FeatureView) -> NDArray[np.float64]:
        if not v.info.pending:
            return NOTHING
        out: NDArray[np.float64] = ROTATE_ONLY * (v.tables.mode[v.s] == want)[:, None, None]
        return out

    return Feature(
        f"fight_x_mode[mode={mode}]",
        fn,
        f"fight, with the robot in mode {mode.upper()} (the mode the switch chose)",
        frozenset(("pending",)),
        _pending,
    )


def _make_fight_x_dist(d: str) -> Feature:
    want = DIST_LABELS.index(d)

    def fn(v: FeatureView) -> NDArray[np.float64]:
        if not v.info.pending:
            return NOTHING
        out: NDArray[np.float64] = ROTATE_ONLY * (v.tables.dist_bin[v.s] == want)[:, :, None]
        return out

    return Feature(
        f"fight_x_dist[d={d}]",
        fn,
        f"fight, {d} cells from g's cell (path distance)",
        frozenset(("pending",)),
        _pending,
    )


register_family(
    Family(
        "fight_x_mode",
        "fight, with the robot in the given mode (h or v): the mode the switch put it in",
        (FamilyParam("mode", MODE_VALUES),),
        _make_fight_x_mode,
    )
)
register_family(
    Family(
        "fight_x_dist",
        "fight, with the robot the given number of cells (a bin) from g's cell by path",
        (FamilyParam("d", DIST_LABELS),),
        _make_fight_x_dist,
    )
)


def _counter_fight(field: str, param: str, what: str) -> Callable[..., Feature]:
    labels = bucket_labels(field)

    def make(**value: str) -> Feature:
        label = value[param]
        want = labels.index(label)

        def hit(info: ContextInfo) -> bool:
            return info.pending and bucket_of(field, getattr(info, field)) == want

        def fn(v: FeatureView) -> NDArray[np.float64]:
            return ROTATE_ONLY if hit(v.info) else NOTHING

        return Feature(
            f"fight_x_{field}[{param}={label}]",
            fn,
            f"fight, when this trial's {what} so far is {label}",
            frozenset(("pending", field)),
            lambda info, confident: hit(info),
        )

    return make


for _field, _param, _what, _skip0 in (
    ("switches", "n", "count of automatic switches (the pending one included)", True),
    ("fights", "n", "count of switches the user undid", False),
    ("inputs", "n", "count of inputs", False),
    ("elapsed", "t", "model time", False),
):
    _labels = bucket_labels(_field)[1 if _skip0 else 0 :]  # a pending switch counts itself
    register_family(
        Family(
            f"fight_x_{_field}",
            f"fight, when this trial's {_what} so far is in the given bucket",
            (FamilyParam(_param, _labels),),
            _counter_fight(_field, _param, _what),
        )
    )
