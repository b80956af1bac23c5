"""Per-map precompute: World tables, soft values, takeover values, bound feature tables.

For every bundled map, each step is timed ``--reps`` times (median and min reported, ms):
  world     World(grid): the compiled transition tables
  soft      the exact soft value solve of p_me at beta = 1 with the world's weights
            (the uncached inner function ``values._soft_values.__wrapped__``; the public
            ``soft_values`` caches it per process with an lru_cache)
  takeover  ``takeover_values.__wrapped__``: one Dijkstra per goal over (x, y, m) plus
            the derived W, mode_good and turn tables (also lru-cached in normal use)
  bind      ``FeatureSet().bind(world, prior, takeover)``: the per-map feature tables

A server pays these once per (map, prior parameters) and process.

Usage: python benchmarks/bench_values.py [--quick] [--json PATH]
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as C  # noqa: E402  (pins to one core before numpy loads)
import numpy as np  # noqa: E402

from server.engine import FeatureSet, World, bundled_maps, load_map  # noqa: E402
from server.engine import values as V  # noqa: E402


def time_ms(fn: Callable[[], Any], reps: int) -> tuple[dict[str, float], Any]:
    out, last = [], None
    for _ in range(reps):
        t0 = time.perf_counter_ns()
        last = fn()
        out.append((time.perf_counter_ns() - t0) * 1e-6)
    x = np.asarray(out)
    return {
        "median": float(np.median(x)),
        "min": float(x.min()),
        "max": float(x.max()),
        "reps": reps,
    }, last


def main() -> None:
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=None, help="repetitions per step (default 5)")
    args = ap.parse_args()
    info = C.machine_info()
    C.print_machine(info)
    reps = args.reps if args.reps is not None else (2 if args.quick else 5)
    maps = bundled_maps()
    soft_inner = V._soft_values.__wrapped__
    takeover_inner = V.takeover_values.__wrapped__
    fs = FeatureSet()
    results = []
    for name in maps:
        grid = load_map(name)
        t_world, world = time_ms(lambda g=grid: World(g), reps)
        wt, wi = float(world.config.w_time), float(world.config.w_input)
        t_soft, prior = time_ms(lambda w=world, a=wt, b=wi: soft_inner(w, 1.0, a, b), reps)
        t_tk, tk = time_ms(lambda w=world: takeover_inner(w, 8), reps)
        t_bind, _ = time_ms(lambda w=world, p=prior, t=tk: fs.bind(w, p, t), reps)
        results.append(
            {
                "map": name,
                "width": world.width,
                "height": world.height,
                "states": world.n_states,
                "goals": world.n_goals,
                "world_ms": t_world,
                "soft_values_ms": t_soft,
                "takeover_values_ms": t_tk,
                "bind_ms": t_bind,
                "total_median_ms": t_world["median"]
                + t_soft["median"]
                + t_tk["median"]
                + t_bind["median"],
            }
        )
    print(f"\nper-map precompute, milliseconds (median of {reps}; min in brackets)")

    def cell(t: dict[str, float]) -> str:
        return f"{t['median']:.2f} ({t['min']:.2f})"

    C.print_table(
        [
            "map",
            "size",
            "states",
            "goals",
            "world",
            "soft_values",
            "takeover_values",
            "bind",
            "total",
        ],
        [
            [
                r["map"],
                f"{r['width']}x{r['height']}",
                r["states"],
                r["goals"],
                cell(r["world_ms"]),
                cell(r["soft_values_ms"]),
                cell(r["takeover_values_ms"]),
                cell(r["bind_ms"]),
                r["total_median_ms"],
            ]
            for r in results
        ],
        digits=2,
    )
    C.write_json(
        args.json,
        {
            "benchmark": "values",
            "quick": args.quick,
            "machine": info,
            "reps": reps,
            "results": results,
        },
    )


if __name__ == "__main__":
    main()
