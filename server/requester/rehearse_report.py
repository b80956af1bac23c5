"""``assistlab rehearse``'s report (docs/rehearse.md), pure: no server, no database.
:func:`assemble` makes the report (its JSON) from what the run
(:mod:`server.requester.rehearse`) found: the results per round and condition, the
expected wall time of the real study, the cost per platform and the notes;
:func:`format_rehearsal` prints it."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from server.requester.cost import Platform, dollars, estimate
from server.requester.rehearse_options import RehearsalOptions

if TYPE_CHECKING:
    from server.study.config import StudyConfig

__all__ = [
    "ROUND_FIELDS",
    "assemble",
    "costs",
    "format_rehearsal",
    "per_round",
    "wall_time",
]

# what each per-round row of the JSON's `conditions` carries (from the results' rows)
ROUND_FIELDS = (
    "round",
    "episodes",
    "participants",
    "model_versions",
    "fights_mean",
    "fights_ci95",
    "user_cost_mean",
    "user_cost_ci95",
    "inputs_mean",
    "time_mean",
    "success_rate",
)


def per_round(results: Mapping[str, Any], conditions: Sequence[str]) -> dict[str, Any]:
    """``{condition: [row per round, ascending]}`` from :func:`study_results`'s rows,
    each with :data:`ROUND_FIELDS`; a condition without episodes has ``[]``."""
    out: dict[str, list[dict[str, Any]]] = {c: [] for c in conditions}
    for row in results["rows"]:
        out.setdefault(row["condition"], []).append({k: row[k] for k in ROUND_FIELDS})
    for rows in out.values():
        rows.sort(key=lambda r: r["round"])
    return out


def wall_time(
    inputs: Sequence[int],
    *,
    participants: int,
    concurrency: int,
    seconds_per_key: float,
    overhead_minutes: float,
    consent_minutes: float,
    base_usd: float,
    bonuses_usd: Sequence[float],
) -> dict[str, Any]:
    """The expected wall time of the real study and the pay per hour it gives.

    A participant's time: the mean keys per participant (``inputs``: each participant's
    keys in practice and scored trials) x ``seconds_per_key`` + ``overhead_minutes``.
    The study's: ``ceil(participants / concurrency)`` batches of that time. Pay per
    hour: (base + mean bonus) over the participant's time."""
    inputs_mean = sum(inputs) / len(inputs) if inputs else 0.0
    per_participant = inputs_mean * seconds_per_key / 60 + overhead_minutes
    batches = math.ceil(participants / concurrency)
    bonus_mean = sum(bonuses_usd) / len(bonuses_usd) if bonuses_usd else 0.0
    pay = base_usd + bonus_mean
    return {
        "formula": (
            "ceil(participants / concurrency) x (inputs_mean x seconds_per_key / 60 "
            "+ overhead_minutes)"
        ),
        "participants": participants,
        "concurrency": concurrency,
        "batches": batches,
        "inputs_mean": inputs_mean,
        "inputs_min": min(inputs) if inputs else 0,
        "inputs_max": max(inputs) if inputs else 0,
        "seconds_per_key": seconds_per_key,
        "overhead_minutes": overhead_minutes,
        "minutes_per_participant": per_participant,
        "consent_minutes": consent_minutes,
        "over_consent_minutes": per_participant > consent_minutes,
        "minutes": batches * per_participant,
        "hours": batches * per_participant / 60,
        "pay_per_participant_usd": pay,
        "hourly_pay_usd": pay / (per_participant / 60) if per_participant > 0 else None,
    }


def costs(
    study: StudyConfig, bonuses_usd: Sequence[float], platforms: Sequence[Platform]
) -> dict[str, dict[str, Any]]:
    """:func:`server.requester.cost.estimate` per platform, at the study's pay, HIT size
    (``[mturk] assignments``) and Prolific fee rate (``[prolific] fee_rate``)."""
    return {
        platform: estimate(
            platform,
            base_usd=study.payment.base_usd,
            bonuses_usd=bonuses_usd,
            assignments_per_hit=study.mturk.assignments,
            prolific_fee_rate=study.prolific.fee_rate,
        ).as_dict()
        for platform in platforms
    }


def _notes(
    study: StudyConfig,
    results: Mapping[str, Any],
    wall: Mapping[str, Any],
    cost: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[str]:
    notes = []
    if study.training.include_bots:
        notes.append("the study file already trains on bots ([training] include_bots = true)")
    else:
        notes.append(
            "the rehearsal's server ran a copy of the study file with [training] "
            "include_bots = true (bots join as platform bot), and the results count bots"
        )
    if "learned" in study.conditions:
        accepted = [
            v for v in results["versions"] if v["kind"] == "learned" and v["status"] == "accepted"
        ]
        if not study.training.enabled:
            notes.append(
                "[training] enabled = false: the trainer fits nothing, so learned stays at "
                "round 0 on the prior"
            )
        elif not accepted:
            tr = study.training
            notes.append(
                "the trainer accepted no learned version, so learned stayed at round 0 "
                f"([training] every_episodes = {tr.every_episodes}, min_steps = "
                f"{tr.min_steps}: more participants or smaller values give it rounds)"
            )
    if wall["over_consent_minutes"]:
        notes.append(
            f"warning: the estimated time per participant "
            f"({wall['minutes_per_participant']:.1f} min) is over [consent] minutes "
            f"({wall['consent_minutes']}): the consent page promises less than it takes"
        )
    cap = study.payment.spend_cap_usd
    for platform, c in (cost or {}).items():
        if cap is None:
            notes.append(
                f"{platform}: [payment] spend_cap_usd is unset, so `assistlab {platform}` "
                "will refuse to spend real money: set it above the total"
            )
        elif c["total_cents"] > round(cap * 100):
            notes.append(
                f"warning: {platform}'s estimated total ${c['total_usd']:.2f} is over "
                f"[payment] spend_cap_usd (${cap:.2f}): the cap would stop the study early"
            )
    return notes


def assemble(
    study: StudyConfig,
    options: RehearsalOptions,
    *,
    results: dict[str, Any],
    people: Sequence[Mapping[str, Any]],
    bots: dict[str, Any],
    trainer: dict[str, Any],
    database: dict[str, Any],
    seconds: float,
) -> dict[str, Any]:
    """The rehearsal's report (its JSON, docs/rehearse.md) from what the run found:
    ``people`` as :func:`participant_figures` gives them."""
    paid = [p for p in people if p["paid"]]
    bonuses = [float(p["bonus_usd"]) for p in paid]
    concurrency = options.concurrency or study.mturk.assignments
    wall = wall_time(
        [int(p["inputs"]) for p in paid],
        participants=options.participants,
        concurrency=concurrency,
        seconds_per_key=options.seconds_per_key,
        overhead_minutes=options.overhead_minutes,
        consent_minutes=study.consent.minutes,
        base_usd=study.payment.base_usd,
        bonuses_usd=bonuses,
    )
    wall["concurrency_from"] = "--concurrency" if options.concurrency else "[mturk] assignments"
    return {
        "study": study.id,
        "participants": options.participants,
        "population": options.population,
        "seed": options.seed,
        "bots_at_once": options.bots_at_once,
        "database": database,
        "seconds": round(seconds, 3),
        "training": {
            "enabled": study.training.enabled,
            "every_episodes": study.training.every_episodes,
            "min_steps": study.training.min_steps,
            "include_bots_in_study_file": study.training.include_bots,
            "include_bots": True,
            **trainer,
        },
        "results": results,
        "conditions": per_round(results, study.conditions),
        "wall_time": wall,
        "cost": (cost := costs(study, bonuses, options.platforms)),
        "bonuses_usd": bonuses,
        "paid_participants": len(paid),
        "per_participant": [dict(p) for p in people],
        "notes": _notes(study, results, wall, cost),
        "bots": bots,
    }


def _usd(amount: float) -> str:
    return f"${amount:,.2f}"


def _pct(rate: float) -> str:
    return f"{rate * 100:.4g}%"


def _minutes(m: float) -> str:
    return f"{m:.1f} min" if m < 120 else f"{m:.1f} min ({m / 60:.1f} h)"


def _aligned(rows: Sequence[Sequence[str]]) -> list[str]:
    """Rows as lines: the first column left-aligned, the others right-aligned."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = []
    for r in rows:
        pairs = enumerate(zip(r, widths, strict=True))
        cells = [v.ljust(w) if i == 0 else v.rjust(w) for i, (v, w) in pairs]
        lines.append("  ".join(cells).rstrip())
    return lines


def format_rehearsal(report: Mapping[str, Any]) -> str:
    """The rehearsal as text: the results table (``assistlab results``'s, bots counted),
    the run, the wall time and the cost per platform."""
    from server.admin.results import format_results

    out = [format_results(report["results"]).rstrip(), ""]
    bots, tr = report["bots"], report["training"]
    runs = ", ".join(f"{n} {s}" for s, n in tr["by_status"].items()) or "none"
    out.append(
        f"rehearsal: {report['participants']} bot participant(s) of population "
        f"{report['population']} (seed {report['seed']}, {report['bots_at_once']} at once) "
        f"played {bots['episodes']} episodes, {bots['steps']} keys in "
        f"{bots['seconds']:.1f} s on this machine; {report['seconds']:.1f} s in all"
    )
    out.append(
        f"trainer: {tr['runs']} run(s) ({runs}); the bots played in {bots['waves']} wave(s) "
        f"and waited {tr['waited_s']:.1f} s in all for the trainer between them"
    )
    for note in report["notes"]:
        out.append(f"note: {note}")
    w = report["wall_time"]
    out += ["", f"wall time, for people at {w['seconds_per_key']:g} s per key:"]
    hourly = w["hourly_pay_usd"]
    rows = [
        (
            "  keys per participant",
            f"{w['inputs_mean']:.1f} mean (practice and scored trials; "
            f"{w['inputs_min']} to {w['inputs_max']})",
        ),
        (
            "  time per participant",
            f"{w['minutes_per_participant']:.1f} min = {w['inputs_mean']:.1f} keys x "
            f"{w['seconds_per_key']:g} s + {w['overhead_minutes']:g} min overhead "
            f"([consent] minutes: {w['consent_minutes']}"
            f"{', EXCEEDED' if w['over_consent_minutes'] else ''})",
        ),
        (
            "  at once",
            f"{w['concurrency']} participant(s) ({w['concurrency_from']})",
        ),
        (
            "  expected wall time",
            f"{_minutes(w['minutes'])} = ceil({w['participants']} / {w['concurrency']}) = "
            f"{w['batches']} batch(es) x {w['minutes_per_participant']:.1f} min",
        ),
        (
            "  pay per hour",
            "n/a"
            if hourly is None
            else f"{_usd(hourly)} = (base + mean bonus) {_usd(w['pay_per_participant_usd'])} "
            f"/ {w['minutes_per_participant']:.1f} min",
        ),
    ]
    width = max(len(k) for k, _ in rows)
    out += [f"{k.ljust(width)}  {v}" for k, v in rows]
    cost = report["cost"]
    if cost:
        names = list(cost)
        table: list[tuple[str, ...]] = [("cost", *names)]

        def line(label: str, key: str) -> None:
            table.append((label, *(f"${dollars(cost[n][key])}" for n in names)))

        table.append(("participants paid", *(str(cost[n]["participants"]) for n in names)))
        line("base per participant", "base_cents")
        line("base, all", "base_total_cents")
        line("bonuses, all", "bonus_total_cents")
        table.append(("bonus mean", *(f"${cost[n]['bonus_mean_cents'] / 100:.2f}" for n in names)))
        table.append(("bonuses paid", *(str(cost[n]["bonuses_paid"]) for n in names)))
        table.append(("fee rate on rewards", *(_pct(cost[n]["fee_rate_reward"]) for n in names)))
        line("fee on rewards", "reward_fee_cents")
        table.append(("fee rate on bonuses", *(_pct(cost[n]["fee_rate_bonus"]) for n in names)))
        line("fee on bonuses", "bonus_fee_cents")
        line("fees", "fee_total_cents")
        line("total", "total_cents")
        out += ["", *_aligned(table)]
        if "mturk" in cost:
            out.append(
                f"mturk: HITs of {cost['mturk']['assignments_per_hit']} assignment(s) "
                "([mturk] assignments); the fee is 20% of rewards and bonuses, 40% of "
                "rewards from 10 assignments a HIT, at least $0.01 each"
            )
        if "prolific" in cost:
            out.append(
                f"prolific: the service fee is [prolific] fee_rate = "
                f"{cost['prolific']['fee_rate_reward']:.4g} of rewards and bonuses (check "
                "your account's rate)"
            )
    return "\n".join(out) + "\n"
