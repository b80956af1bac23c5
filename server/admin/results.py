"""Results of the live study: user cost per DAgger round and condition, as ``assistlab
simulate`` reports the offline experiment (docs/results-live.md). No web code.

Which episodes count: scored ones (``practice = false``), one per (participant,
trial_index): the latest attempt that was not ``restarted``, if it ended (``reached``
or ``step_limit``); participants of platform ``bot`` are left out unless
``include_bots``; with ``max_rtt_ms``, so are the participants whose median round trip
(server/admin/timing.py) is above it. An episode's round is the highest ``dagger_round``
of the accepted ``learned`` versions activated at or before it started (0 before the
first), so every condition's episodes are grouped by the DAgger round that was live when
they started.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from server.admin.queries import episodes_to_score
from server.admin.timing import far_participants, left_out_text, participant_timing
from server.engine.simulate import ci95
from server.report import text_table
from server.study.config import StudyConfig
from server.study.models.base import utcnow
from server.study.models.study import Episode
from server.study.models.training import ModelVersion
from server.study.repository import Repository

__all__ = ["ENDED", "format_results", "round_of", "scored_episodes", "study_results"]

ENDED = ("reached", "step_limit")


def scored_episodes(session: Session, study_id: str, *, include_bots: bool) -> list[Episode]:
    """The episodes the results count (the module's rule), in (participant, trial) order."""
    latest: dict[tuple[str, int], Episode] = {}
    for episode in episodes_to_score(session, study_id, include_bots=include_bots):
        latest[(episode.participant_id, episode.trial_index)] = episode  # attempts ascend
    return [e for e in latest.values() if e.outcome in ENDED]


def _round_starts(versions: Sequence[ModelVersion]) -> list[tuple[datetime, int]]:
    return [
        (mv.activated_at, mv.dagger_round)
        for mv in versions
        if mv.kind == "learned"
        and mv.status == "accepted"
        and mv.activated_at is not None
        and mv.dagger_round is not None
    ]


def round_of(started_at: datetime, starts: Sequence[tuple[datetime, int]]) -> int:
    """The round live at ``started_at``: the highest round among ``starts`` (activation
    time, round) activated at or before it, 0 when none was."""
    return max((r for at, r in starts if at <= started_at), default=0)


def _paired(mine: Sequence[Episode], direct: Sequence[Episode] | None) -> dict[str, Any] | None:
    """Per participant, the mean cost here minus the mean cost in direct (same round)."""
    if direct is None:
        return None
    base: dict[str, list[float]] = defaultdict(list)
    for e in direct:
        base[e.participant_id].append(e.user_cost)
    own: dict[str, list[float]] = defaultdict(list)
    for e in mine:
        own[e.participant_id].append(e.user_cost)
    diffs = np.array(
        [float(np.mean(own[p])) - float(np.mean(base[p])) for p in sorted(own) if p in base]
    )
    if diffs.size == 0:
        return {"mean": None, "ci95": None, "pairs": 0}
    return {"mean": float(diffs.mean()), "ci95": ci95(diffs), "pairs": int(diffs.size)}


def _row(
    rnd: int,
    condition: str,
    episodes: Sequence[Episode],
    direct: Sequence[Episode] | None,
    starter: ModelVersion | None,
) -> dict[str, Any]:
    cost = np.array([e.user_cost for e in episodes], dtype=float)
    fights = np.array([e.n_fights for e in episodes], dtype=float)
    return {
        "round": rnd,
        "condition": condition,
        "episodes": len(episodes),
        "participants": len({e.participant_id for e in episodes}),
        "model_versions": sorted(
            {e.model_version for e in episodes if e.model_version is not None}
        ),
        "user_cost_mean": float(cost.mean()),
        "user_cost_ci95": ci95(cost),
        "fights_mean": float(fights.mean()),
        "fights_ci95": ci95(fights),
        "inputs_mean": float(np.mean([e.n_inputs for e in episodes])),
        "time_mean": float(np.mean([e.total_time for e in episodes])),
        "success_rate": sum(e.outcome == "reached" for e in episodes) / len(episodes),
        "paired_vs_direct": _paired(episodes, direct),
        "heldout_nll": starter.heldout_nll if starter is not None else None,
        "heldout_nll_active": starter.heldout_nll_active if starter is not None else None,
    }


def _iso(value: datetime | None) -> str | None:
    """ISO 8601 in UTC with a ``Z``, as the rest of the admin API writes times."""
    if value is None:
        return None
    return value.astimezone(UTC).isoformat().replace("+00:00", "Z")


def study_results(
    session: Session,
    study: StudyConfig,
    *,
    include_bots: bool = False,
    max_rtt_ms: float | None = None,
) -> dict[str, Any]:
    """The live study's results (docs/results-live.md): a row per (round, condition), in
    round order and the study's condition order, and every model version. ``max_rtt_ms``
    leaves out the participants whose median round trip is above it (``left_out`` says
    how many and why)."""
    versions = Repository(session).list_model_versions(study.id)
    starts = _round_starts(versions)
    # the accepted learned version whose activation started each round
    starters: dict[int, ModelVersion] = {}
    for mv in versions:
        if mv.kind == "learned" and mv.status == "accepted" and mv.dagger_round is not None:
            starters[mv.dagger_round] = mv  # versions ascend: the newest wins
    scored = scored_episodes(session, study.id, include_bots=include_bots)
    left_out = None
    if max_rtt_ms is not None:
        timings = participant_timing(session, study.id, {e.participant_id for e in scored})
        far, left_out = far_participants(timings, max_rtt_ms)
        scored = [e for e in scored if e.participant_id not in far]
    groups: dict[tuple[int, str], list[Episode]] = defaultdict(list)
    for e in scored:
        groups[(round_of(e.started_at, starts), e.condition)].append(e)
    order = {c: i for i, c in enumerate(study.conditions)}
    pairs = study.design == "within" and "direct" in study.conditions
    rows = [
        _row(
            rnd,
            condition,
            groups[(rnd, condition)],
            groups.get((rnd, "direct"), []) if pairs else None,
            starters.get(rnd) if condition == "learned" else None,
        )
        for rnd, condition in sorted(
            groups, key=lambda k: (k[0], order.get(k[1], len(order)), k[1])
        )
    ]
    return {
        "study": study.id,
        "generated_at": _iso(utcnow()),
        "include_bots": include_bots,
        "left_out": left_out,
        "design": study.design,
        "rows": rows,
        "versions": [
            {
                "version": mv.version,
                "kind": mv.kind,
                "status": mv.status,
                "dagger_round": mv.dagger_round,
                "created_at": _iso(mv.created_at),
                "activated_at": _iso(mv.activated_at),
                "n_steps": mv.n_steps,
                "n_episodes": mv.n_episodes,
                "train_nll": mv.train_nll,
                "heldout_nll": mv.heldout_nll,
                "heldout_nll_active": mv.heldout_nll_active,
                "reason": mv.reason,
            }
            for mv in versions
        ],
    }


def _paired_text(pd: dict[str, Any] | None) -> str:
    if pd is None or pd["mean"] is None:
        return ""
    lo, hi = pd["ci95"]
    return f"{pd['mean']:+.2f} [{lo:+.2f}, {hi:+.2f}]"


def format_results(results: dict[str, Any]) -> str:
    """A plain-text table of :func:`study_results`, one row per (condition, round), in the
    look of ``assistlab simulate``'s table (server/report.py)."""
    rows_in = results["rows"]
    n_episodes = sum(r["episodes"] for r in rows_in)
    accepted = [
        v for v in results["versions"] if v["kind"] == "learned" and v["status"] == "accepted"
    ]
    head = (
        f"study {results['study']} ({results['design']} design); {n_episodes} scored "
        f"episodes in {len({r['round'] for r in rows_in})} round(s); bots "
        f"{'included' if results['include_bots'] else 'left out'}; "
        f"{len(results['versions'])} model version(s), {len(accepted)} accepted learned; "
        f"generated {results['generated_at']}\n"
    )
    if results.get("left_out") is not None:
        head += left_out_text(results["left_out"]) + "\n"
    cols = (
        "condition",
        "round",
        "n",
        "participants",
        "user cost",
        "95% CI",
        "inputs",
        "time",
        "fights",
        "fights 95% CI",
        "success",
        "vs direct (paired)",
        "pairs",
        "heldout NLL",
        "active NLL",
        "versions",
    )
    order = {c: i for i, c in enumerate(dict.fromkeys(r["condition"] for r in rows_in))}
    rows: list[tuple[str, ...]] = []
    for r in sorted(rows_in, key=lambda r: (order[r["condition"]], r["round"])):
        lo, hi = r["user_cost_ci95"]
        flo, fhi = r["fights_ci95"]
        pd = r["paired_vs_direct"]
        nll, active = r["heldout_nll"], r["heldout_nll_active"]
        rows.append(
            (
                r["condition"],
                str(r["round"]),
                str(r["episodes"]),
                str(r["participants"]),
                f"{r['user_cost_mean']:.2f}",
                f"[{lo:.2f}, {hi:.2f}]",
                f"{r['inputs_mean']:.1f}",
                f"{r['time_mean']:.1f}",
                f"{r['fights_mean']:.2f}",
                f"[{flo:.2f}, {fhi:.2f}]",
                f"{r['success_rate']:.2f}",
                _paired_text(pd),
                "" if pd is None else str(pd["pairs"]),
                "" if nll is None else f"{nll:.4f}",
                "" if active is None else f"{active:.4f}",
                ",".join(str(v) for v in r["model_versions"]),
            )
        )
    lines = text_table(cols, rows)
    if not rows:
        hint = (
            ""
            if results["include_bots"]
            else " (participants of platform bot are left out: --include-bots counts them)"
        )
        return head + "\n" + "\n".join(lines) + f"\n\nno scored episodes yet{hint}\n"
    last = max(r["round"] for r in rows_in)
    latest = [r for r in rows_in if r["round"] == last]
    summary = f"round {last}: " + ", ".join(
        f"{r['condition']} {r['user_cost_mean']:.2f}" for r in latest
    )
    return head + "\n" + "\n".join(lines) + "\n\n" + summary + "\n"
