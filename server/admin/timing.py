"""What the worker saw, derived (docs/data.md, "What the worker saw"): the facts an
analysis needs per step without recomputing them from neighbouring rows, and the timing
of each participant (round trips, keys typed ahead). No web code.

A step's stored display facts are the page's, sent with its key: ``seen`` (the last step
drawn at the press), ``prev_shown_ms`` and ``prev_rtt_ms`` (of the step before). The
derived ones, in one place for the export, the console's replay and the participants'
timing:

- ``typed_ahead``: ``seen < seq - 1``, the key was pressed before step ``seq - 1``'s
  result had finished drawing (NULL when ``seen`` is unknown);
- ``since_shown_ms``: ``client_time_ms - prev_shown_ms``, from that display to the
  press (negative when typed ahead);
- ``shown_ms`` and ``rtt_ms``: the step's own display and round trip, which the next
  key carries (its ``prev_shown_ms``, ``prev_rtt_ms``, or where that key went before
  them, with planned steps, its ``prev_shown_late_ms``, ``prev_rtt_late_ms``), or for
  the episode's last step the episode's ``final_shown_ms`` and ``final_rtt_ms``.

``since_shown_ms`` reads the late display too: what the page told afterwards is what it
drew, though the key frame could not say it (the live assistant never read it).

They are SQL expressions over the ``step`` table (window functions over its episode's
rows, ``LEAD ... OVER (PARTITION BY episode_id ORDER BY seq)``, on SQLite and
PostgreSQL alike), so every reader gets the same values from the database itself.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import sqlalchemy as sa

from server.study.models.base import Base

__all__ = [
    "DERIVED_STEP_COLUMNS",
    "Derived",
    "Timing",
    "derived_step_columns",
    "far_participants",
    "left_out_text",
    "participant_timing",
]

_STEP = Base.metadata.tables["step"]
_EPISODE = Base.metadata.tables["episode"]
WALL = "milliseconds since 1970, worker's clock"


@dataclass(frozen=True)
class Derived:
    """A derived column of the exported ``step`` table, as the codebook describes it."""

    name: str
    type: str  # a codebook type (server/admin/codebook.py TYPES)
    unit: str | None
    meaning: str


DERIVED_STEP_COLUMNS: tuple[Derived, ...] = (
    Derived(
        "typed_ahead",
        "boolean",
        None,
        "derived: the key was pressed before the result of step `seq - 1` had finished "
        "drawing on the page (`seen < seq - 1`); NULL when `seen` is unknown",
    ),
    Derived(
        "since_shown_ms",
        "float",
        "milliseconds",
        "derived: from the display of step `seq - 1`'s result to the key's press "
        "(`client_time_ms - prev_shown_ms`, or `prev_shown_late_ms` where the key went "
        "before that display); negative when the key was typed ahead",
    ),
    Derived(
        "shown_ms",
        "float",
        WALL,
        "derived: when this step's own result had finished drawing on the page (the next "
        "key's `prev_shown_ms` or `prev_shown_late_ms`; for the episode's last step the "
        "episode's `final_shown_ms`)",
    ),
    Derived(
        "rtt_ms",
        "float",
        "milliseconds",
        "derived: this key's round trip on the page, sent to its step received (the next "
        "key's `prev_rtt_ms` or `prev_rtt_late_ms`; for the last step the episode's "
        "`final_rtt_ms`)",
    ),
)


def derived_step_columns() -> list[sa.ColumnElement[Any]]:
    """The expressions of :data:`DERIVED_STEP_COLUMNS`, labelled, over the ``step`` table
    (select them beside its columns; the windows see the rows the query keeps, so keep
    whole episodes)."""
    step, episode = _STEP.c, _EPISODE.c
    window: dict[str, Any] = {"partition_by": step.episode_id, "order_by": step.seq}
    is_last = sa.func.lead(step.seq).over(**window).is_(None)

    def final(column: sa.Column[Any]) -> sa.ScalarSelect[Any]:
        # stored only when the episode ended with that step (writer.py _store_shown)
        return (
            sa.select(column)
            .where(episode.id == step.episode_id, episode.n_steps == step.seq + 1)
            .scalar_subquery()
        )

    def own(prev: sa.ColumnElement[Any], last: sa.Column[Any]) -> sa.ColumnElement[Any]:
        return sa.case((is_last, final(last)), else_=sa.func.lead(prev).over(**window))

    shown = sa.func.coalesce(step.prev_shown_ms, step.prev_shown_late_ms)
    rtt = sa.func.coalesce(step.prev_rtt_ms, step.prev_rtt_late_ms)
    exprs: dict[str, sa.ColumnElement[Any]] = {
        "typed_ahead": step.seen < step.seq - 1,
        "since_shown_ms": step.client_time_ms - shown,
        "shown_ms": own(shown, episode.final_shown_ms),
        "rtt_ms": own(rtt, episode.final_rtt_ms),
    }
    types: dict[str, Any] = {"boolean": sa.Boolean(), "float": sa.Float()}
    return [
        sa.type_coerce(exprs[d.name], types[d.type]).label(d.name) for d in DERIVED_STEP_COLUMNS
    ]


# --- per participant ----------------------------------------------------------------------


@dataclass(frozen=True)
class Timing:
    """One participant's round trips (every key measured, the episodes' last ones too)
    and keys typed ahead (of the keys with a known ``seen`` after a trial's first, which
    cannot be). None where nothing was measured (the bots, an old page)."""

    rtt_n: int
    rtt_median_ms: float | None
    rtt_p95_ms: float | None
    keys_seen: int
    typed_ahead: int

    @property
    def typed_ahead_share(self) -> float | None:
        return self.typed_ahead / self.keys_seen if self.keys_seen else None

    def as_dict(self) -> dict[str, Any]:
        return {
            "rtt_n": self.rtt_n,
            "rtt_median_ms": self.rtt_median_ms,
            "rtt_p95_ms": self.rtt_p95_ms,
            "keys_seen": self.keys_seen,
            "typed_ahead": self.typed_ahead,
            "typed_ahead_share": self.typed_ahead_share,
        }


def _timing(rtts: Sequence[float], seen: int, ahead: int) -> Timing:
    # np.percentile's linear interpolation: the median of an even count is the mean of
    # the two middle values
    arr = np.asarray(rtts, dtype=float)
    return Timing(
        rtt_n=int(arr.size),
        rtt_median_ms=float(np.percentile(arr, 50)) if arr.size else None,
        rtt_p95_ms=float(np.percentile(arr, 95)) if arr.size else None,
        keys_seen=seen,
        typed_ahead=ahead,
    )


def participant_timing(
    conn: sa.Connection | Any, study_id: str, participants: Iterable[str] | None = None
) -> dict[str, Timing]:
    """The :class:`Timing` of each participant of ``study_id`` (of ``participants``
    only, if given), over every episode they played; ``conn`` is a connection or a
    session. One participant with no step has an empty Timing."""
    step, episode = _STEP.c, _EPISODE.c
    scope = [episode.study_id == study_id]
    wanted = None if participants is None else sorted(set(participants))
    if wanted is not None:
        if not wanted:
            return {}
        scope.append(episode.participant_id.in_(wanted))
    rtts: dict[str, list[float]] = defaultdict(list)
    seen: dict[str, int] = defaultdict(int)
    ahead: dict[str, int] = defaultdict(int)
    rows = conn.execute(
        sa.select(
            episode.participant_id,
            step.seq,
            step.seen,
            sa.func.coalesce(step.prev_rtt_ms, step.prev_rtt_late_ms),
        )
        .join_from(_STEP, _EPISODE, step.episode_id == episode.id)
        .where(*scope)
    )
    for person, seq, key_seen, rtt in rows:
        if rtt is not None:
            rtts[person].append(rtt)
        if key_seen is not None and seq >= 1:
            seen[person] += 1
            ahead[person] += key_seen < seq - 1
    finals = conn.execute(
        sa.select(episode.participant_id, episode.final_rtt_ms).where(
            *scope, episode.final_rtt_ms.is_not(None)
        )
    )
    for person, rtt in finals:
        rtts[person].append(rtt)
    people = wanted if wanted is not None else set(rtts) | set(seen)
    return {p: _timing(rtts[p], seen[p], ahead[p]) for p in people}


def far_participants(
    timings: dict[str, Timing], max_rtt_ms: float
) -> tuple[set[str], dict[str, Any]]:
    """Who a round-trip limit leaves out: the participants whose median round trip is
    above ``max_rtt_ms``; and a report of it (how many, the limit, why, and how many had
    no round trip measured: kept, as nothing says they were far)."""
    far = {
        p
        for p, t in timings.items()
        if t.rtt_median_ms is not None and t.rtt_median_ms > max_rtt_ms
    }
    unmeasured = sum(1 for t in timings.values() if t.rtt_median_ms is None)
    return far, {
        "max_rtt_ms": max_rtt_ms,
        "participants": len(far),
        "reason": f"median round trip above {max_rtt_ms:g} ms",
        "unmeasured_kept": unmeasured,
    }


def left_out_text(report: dict[str, Any]) -> str:
    """One line for a command's output: how many were left out and why."""
    n = report["participants"]
    line = (
        f"left out {n} participant{'s' if n != 1 else ''} (--max-rtt-ms "
        f"{report['max_rtt_ms']:g}): {report['reason']}"
    )
    if report["unmeasured_kept"]:
        line += f"; {report['unmeasured_kept']} with no round trip measured were kept"
    return line
