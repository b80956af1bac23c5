"""Presenting a simulation: the results table and the learning-curve plot.

Outside the engine because it draws (matplotlib) and formats for people.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from server.engine.assist import CONDITIONS

__all__ = ["conditions_in", "format_table", "markdown_report", "plot_costs", "validate_result"]

#: what a simulate JSON may hold: the study conditions and ``simulate --oracle``'s
#: rule-aware calibration policy
REPORTED = (*CONDITIONS, "oracle")


_ROW_KEYS = (
    "round",
    "episodes",
    "user_cost_mean",
    "user_cost_ci95",
    "inputs_mean",
    "time_mean",
    "fights_mean",
    "switches_mean",
    "success_rate",
)


def validate_result(data: object) -> str | None:
    """What is missing from a simulate JSON for the report, or None if it is whole."""
    if not isinstance(data, dict):
        return "the top level is not an object"
    meta = data.get("meta")
    if not isinstance(meta, dict):
        return "no 'meta' object"
    cfg, mp = meta.get("config"), meta.get("map")
    if not isinstance(cfg, dict) or not isinstance(mp, dict):
        return "no 'meta.config' or 'meta.map'"
    for key in ("population", "rounds", "horizon", "heuristic", "features"):
        if key not in cfg:
            return f"no 'meta.config.{key}'"
    if not isinstance(cfg["features"], dict) or "memory" not in cfg["features"]:
        return "no 'meta.config.features.memory'"
    for key in ("name", "width", "height", "goals"):
        if key not in mp:
            return f"no 'meta.map.{key}'"
    conds = [c for c in REPORTED if c in data]
    if not conds:
        return f"no condition ({', '.join(CONDITIONS)})"
    for c in conds:
        rows = data[c]
        if not isinstance(rows, list) or len(rows) != cfg["rounds"]:
            return f"'{c}' is not a list of {cfg['rounds']} rounds"
        for r in rows:
            if not isinstance(r, dict) or any(k not in r for k in _ROW_KEYS):
                return f"a row of '{c}' lacks one of {', '.join(_ROW_KEYS)}"
    return None


def conditions_in(result: dict[str, Any]) -> list[str]:
    return [c for c in REPORTED if c in result]


def format_table(result: dict[str, Any]) -> str:
    """One row per (condition, round): user cost with its 95% interval and the rest."""
    meta = result["meta"]
    cfg = meta["config"]
    prior = meta["prior"]
    head = (
        f"population {cfg['population']} on map {meta['map']['name']} "
        f"({meta['map']['width']}x{meta['map']['height']}, {meta['map']['goals']} goals); "
        f"{cfg['rounds']} rounds x {cfg['episodes']} episodes per condition, "
        f"{cfg['trials_per_participant']} trial(s) per participant, horizon {cfg['horizon']}, "
        f"seed {cfg['seed']}\n"
        f"p_me fit on {prior['practice_steps']} practice steps: beta {prior['beta']:.3f}, "
        f"w_time {prior['w_time']:.3f}, w_input {prior['w_input']:.3f}\n"
    )
    cols = (
        "condition",
        "round",
        "n",
        "user cost",
        "95% CI",
        "inputs",
        "time",
        "fights",
        "switches",
        "success",
        "vs direct (paired)",
        "heldout NLL",
    )
    rows: list[tuple[str, ...]] = []
    for cond in conditions_in(result):
        for r in result[cond]:
            lo, hi = r["user_cost_ci95"]
            nll = r.get("heldout_nll")
            pd = r.get("paired_vs_direct")
            paired = (
                ""
                if pd is None
                else f"{pd['mean']:+.2f} [{pd['ci95'][0]:+.2f}, {pd['ci95'][1]:+.2f}]"
            )
            rows.append(
                (
                    cond,
                    str(r["round"]),
                    str(r["episodes"]),
                    f"{r['user_cost_mean']:.2f}",
                    f"[{lo:.2f}, {hi:.2f}]",
                    f"{r['inputs_mean']:.1f}",
                    f"{r['time_mean']:.1f}",
                    f"{r['fights_mean']:.2f}",
                    f"{r['switches_mean']:.2f}",
                    f"{r['success_rate']:.2f}",
                    paired,
                    "" if nll is None else f"{nll:.4f}",
                )
            )
    lines = text_table(cols, rows)
    last = {c: result[c][-1] for c in conditions_in(result)}
    summary = "last round: " + ", ".join(f"{c} {v['user_cost_mean']:.2f}" for c, v in last.items())
    gain = oracle_gain(last)
    if gain is not None:
        summary += (
            f"\noracle gain: {gain} (the share of the oracle's gain over the better of direct "
            f"and timeopt that learned takes)"
        )
    return head + "\n" + "\n".join(lines) + "\n\n" + summary + "\n"


def oracle_gain(last: dict[str, Any]) -> str | None:
    """The share of the oracle's gain over the better of ``direct`` and ``timeopt`` that
    ``learned`` takes in the rows ``last`` (by condition): ``"93%"``, ``"no gain to
    take"`` when the oracle does no better, None without an oracle or learned row."""
    base = [last[c]["user_cost_mean"] for c in ("direct", "timeopt") if c in last]
    if "oracle" not in last or "learned" not in last or not base:
        return None
    room = min(base) - last["oracle"]["user_cost_mean"]
    if room <= 0:
        return "no gain to take"
    return f"{(min(base) - last['learned']['user_cost_mean']) / room:.0%}"


def text_table(cols: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """A plain table's lines: the first column left-aligned, the others right-aligned,
    a rule under the header, and a blank line wherever the first column changes (one
    block per condition)."""
    widths = [max([len(c), *(len(row[i]) for row in rows)]) for i, c in enumerate(cols)]

    def fmt(row: Sequence[str]) -> str:
        return "  ".join(
            v.ljust(w) if i == 0 else v.rjust(w)
            for i, (v, w) in enumerate(zip(row, widths, strict=True))
        ).rstrip()

    lines = [fmt(cols), "  ".join("-" * w for w in widths)]
    prev = None
    for row in rows:
        if prev is not None and row[0] != prev:
            lines.append("")
        lines.append(fmt(row))
        prev = row[0]
    return lines


def plot_costs(result: dict[str, Any], path: str | Path) -> None:
    """PNG: mean user cost per round per condition with 95% intervals; beside it (when
    ``direct`` ran) the paired per-episode difference to ``direct``, whose intervals are
    much tighter because every condition plays the same participants and dice."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meta = result["meta"]
    conds = conditions_in(result)
    paired = "direct" in conds and all("paired_vs_direct" in r for r in result[conds[0]])
    fig, axes = plt.subplots(
        1, 2 if paired else 1, figsize=(11 if paired else 6.4, 4.0), dpi=110, squeeze=False
    )
    n = len(conds)
    for i, cond in enumerate(conds):
        rows = result[cond]
        x = [r["round"] + (i - (n - 1) / 2) * 0.06 for r in rows]
        y = [r["user_cost_mean"] for r in rows]
        lo = [r["user_cost_mean"] - r["user_cost_ci95"][0] for r in rows]
        hi = [r["user_cost_ci95"][1] - r["user_cost_mean"] for r in rows]
        axes[0, 0].errorbar(x, y, yerr=[lo, hi], marker="o", capsize=3, label=cond)
        if paired and cond != "direct":
            d = [r["paired_vs_direct"]["mean"] for r in rows]
            dlo = [m - r["paired_vs_direct"]["ci95"][0] for m, r in zip(d, rows, strict=True)]
            dhi = [r["paired_vs_direct"]["ci95"][1] - m for m, r in zip(d, rows, strict=True)]
            axes[0, 1].errorbar(
                x, d, yerr=[dlo, dhi], marker="o", capsize=3, label=cond, color=f"C{i}"
            )
    ticks = sorted({r["round"] for c in conds for r in result[c]})
    axes[0, 0].set_ylabel("mean user cost per episode")
    axes[0, 0].set_title(
        f"{meta['config']['population']} users on {meta['map']['name']} "
        f"(95% intervals, n={meta['config']['episodes']} per point)",
        fontsize=9,
    )
    if paired:
        axes[0, 1].axhline(0.0, color="C0", lw=1)
        axes[0, 1].set_ylabel("user cost minus direct (same episodes)")
        axes[0, 1].set_title("paired difference to direct, 95% intervals", fontsize=9)
    for ax in axes[0]:
        ax.set_xlabel("DAgger round")
        ax.set_xticks(ticks)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)


def _cell(row: dict[str, Any]) -> str:
    lo, hi = row["user_cost_ci95"]
    return f"{row['user_cost_mean']:.1f} [{lo:.1f}, {hi:.1f}]"


def _features_label(features: dict[str, Any]) -> str:
    """The feature set in a few words: how many plain features, then each family with
    the number of its members (``11 + fight_x_u x3``)."""
    names = features.get("names")
    if names is None:
        return ""
    plain = [n for n in names if "[" not in n]
    fams: dict[str, int] = {}
    for n in names:
        if "[" in n:
            fams[n.partition("[")[0]] = fams.get(n.partition("[")[0], 0) + 1
    return " + ".join([str(len(plain)), *(f"{f} x{c}" for f, c in fams.items())])


def markdown_report(results: Sequence[tuple[Path, dict[str, Any]]]) -> str:
    """Summary of the last round of each run, then each run's rounds, as Markdown.

    With an ``oracle`` run among them (``simulate --oracle``) the summary gets its column
    and "oracle gain": the share of the oracle's gain over the better baseline (``direct``
    or ``timeopt``, whichever costs less) that ``learned`` captures."""
    conds = [c for c in REPORTED if any(c in res for _, res in results)]
    oracle = "oracle" in conds
    out = [
        "| population | map | setup | features | "
        + " | ".join(conds)
        + " | learned - direct (paired) | learned / direct | learned / timeopt"
        + (" | oracle gain" if oracle else "")
        + " | learned fights |",
        "|---|---|---|---|" + "---|" * (len(conds) + 4 + oracle),
    ]
    for _path, res in results:
        cfg = res["meta"]["config"]
        last = {c: res[c][-1] for c in conds if c in res}
        cells = [(_cell(last[c]) if c in last else "") for c in conds]
        ratio_d = ratio_t = fights = paired = gain = ""
        if "learned" in last:
            lc = last["learned"]["user_cost_mean"]
            fights = f"{last['learned']['fights_mean']:.2f}"
            pd = last["learned"].get("paired_vs_direct")
            if pd is not None:
                paired = f"{pd['mean']:+.1f} [{pd['ci95'][0]:+.1f}, {pd['ci95'][1]:+.1f}]"
            if "direct" in last:
                ratio_d = f"{lc / last['direct']['user_cost_mean']:.3f}"
            if "timeopt" in last:
                ratio_t = f"{lc / last['timeopt']['user_cost_mean']:.3f}"
            gain = oracle_gain(last) or ""
        setup = f"H={cfg['horizon']}, k={cfg['features']['memory']}, {cfg['heuristic']}"
        if cfg.get("explore"):
            setup += f", explore {cfg['explore']:g}"
        params = cfg.get("user_params") or {}
        if params:
            setup += ", " + ", ".join(f"{k}={v}" for k, v in sorted(params.items()))
        out.append(
            f"| {cfg['population']} | {res['meta']['map']['name']} | {setup} | "
            f"{_features_label(cfg['features'])} | "
            + " | ".join(cells)
            + f" | {paired} | {ratio_d} | {ratio_t}"
            + (f" | {gain}" if oracle else "")
            + f" | {fights} |"
        )
    out.append("")
    for path, res in results:
        cfg = res["meta"]["config"]
        rounds = range(cfg["rounds"])
        out.append(f"#### {cfg['population']} on {res['meta']['map']['name']} (`{path.name}`)")
        out.append("")
        out.append(
            "| round | "
            + " | ".join(c for c in conds if c in res)
            + " | learned held-out NLL | p_me held-out NLL |"
        )
        out.append("|---|" + "---|" * (sum(c in res for c in conds) + 2))
        for r in rounds:
            cells = [_cell(res[c][r]) for c in conds if c in res]
            lr = res.get("learned", [{}] * (r + 1))[r]
            nll = f"{lr['heldout_nll']:.4f}" if "heldout_nll" in lr else ""
            pnll = f"{lr['heldout_nll_prior']:.4f}" if "heldout_nll_prior" in lr else ""
            out.append(f"| {r} | " + " | ".join(cells) + f" | {nll} | {pnll} |")
        out.append("")
    return "\n".join(out) + "\n"
