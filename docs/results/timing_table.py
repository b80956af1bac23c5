"""The tables of docs/results.md, "What the worker saw", from docs/results/timing.sh's JSON.

Usage: python3 docs/results/timing_table.py docs/results/timing > docs/results/timing.md
Standard library only. "Share of the benefit" is (direct - learned) / (direct - learned
of the idealised run) in the last round; the interval is the paired 95% t-interval of
learned - direct over the round's 40 episodes (40 participants of one trial each).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def load(folder: Path, name: str) -> dict:
    return json.loads((folder / f"{name}.json").read_text())


def last(d: dict, cond: str) -> dict:
    return d[cond][-1]


def fmt_ci(ci: list[float]) -> str:
    return f"[{ci[0]:+.2f}, {ci[1]:+.2f}]"


def main(folder: Path) -> None:
    ideal = load(folder, "ideal")
    benefit = last(ideal, "direct")["user_cost_mean"] - last(ideal, "learned")["user_cost_mean"]

    def row(label: str, d: dict) -> str:
        direct = last(d, "direct")["user_cost_mean"]
        t, lr = last(d, "timeopt"), last(d, "learned")
        share = (direct - lr["user_cost_mean"]) / benefit
        unseen = lr.get("switches_unseen_share")
        ahead = lr.get("typed_ahead_share")
        med = last(d, "direct").get("press_interval_median_ms")
        return (
            f"| {label} | {direct:.2f} | {t['user_cost_mean']:.2f} | {lr['user_cost_mean']:.2f} "
            f"| {fmt_ci(lr['paired_vs_direct']['ci95'])} | {share:.0%} | {lr['switches_mean']:.1f} "
            f"| {'' if unseen is None else f'{unseen:.0%}'} "
            f"| {'' if ahead is None else f'{ahead:.0%}'} | {'' if med is None else f'{med:.0f}'} |"
        )

    head = (
        "| setting | direct | timeopt | learned | learned - direct (paired) | share of the "
        "benefit | switches | switches unseen | keys typed ahead | median ms between keys |\n"
        "|---|---|---|---|---|---|---|---|---|---|"
    )
    print("## Cost by round trip\n")
    print(f"Idealised benefit (direct - learned, no timing): {benefit:.2f}.\n")
    print(head)
    print(row("idealised users (no timing)", ideal))
    for speed, who in ((1, "human speed"), (2, "twice as fast")):
        for rtt in (0, 50, 150, 300):
            print(row(f"{who}, {rtt} ms, today", load(folder, f"today-rtt{rtt}-speed{speed}")))
            print(row(f"{who}, {rtt} ms, new", load(folder, f"new-rtt{rtt}-speed{speed}")))
    print("\n## The page before the switch turned with the move (150 ms)\n")
    print(head)
    for speed, who in ((1, "human speed"), (2, "twice as fast")):
        print(row(f"{who}, old page, today", load(folder, f"oldpage-today-speed{speed}")))
        print(row(f"{who}, old page, new", load(folder, f"oldpage-new-speed{speed}")))
    print("\n## typed_ahead policies (150 ms, human speed, learner perceived)\n")
    print(head)
    for policy in ("apply", "hold"):
        print(row(f"typed_ahead {policy}", load(folder, f"policy-{policy}")))
    print(row("typed_ahead price", load(folder, "new-rtt150-speed1")))
    print("\n## decide_ms (150 ms, human speed)\n")
    print(head)
    for dm in (250, 500, 750, 1100):
        if dm == 750:
            print(row("decide 750 (default), today", load(folder, "today-rtt150-speed1")))
            print(row("decide 750 (default), new", load(folder, "new-rtt150-speed1")))
            continue
        print(row(f"decide {dm}, today", load(folder, f"today-decide{dm}")))
        print(row(f"decide {dm}, new", load(folder, f"new-decide{dm}")))
    if not (folder / "predict-today-rtt150-speed1.json").exists():
        return  # docs/results/predict.sh not run
    print("\n## A page that draws before the server answers (simulated; predict.sh)\n")
    print(head)
    for speed, who in ((1, "human speed"), (2, "twice as fast")):
        for rtt in (150, 300):
            d = load(folder, f"new-rtt{rtt}-speed{speed}")
            print(row(f"{who}, {rtt} ms, page of today, new", d))
            for reading in ("today", "new"):
                d = load(folder, f"predict-{reading}-rtt{rtt}-speed{speed}")
                print(row(f"{who}, {rtt} ms, predicting page, {reading}", d))
        d = load(folder, f"predict-nocatchup-speed{speed}")
        print(row(f"{who}, 150 ms, predicting page without catch-up, today", d))
    for rtt in (150, 0):
        d = load(folder, f"instant-rtt{rtt}-speed2")
        print(row(f"twice as fast, {rtt} ms, page of today drawing in 1 ms, new", d))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
