"""Fit time of the learned user model for 100k and 1M user steps.

Data: real simulated episodes, no replication. ``StubbornUser`` participants (beta 3,
rho 0.8, one trial each, goal drawn uniformly) play the bundled ``maze`` map under a
``prior`` Assistant (QMDP, H = 2, p_me with beta = 1 and the world's weights) with
``run_episode``, until the pool holds at least the largest step count; each size is
the pool's first episodes up to that many steps (``episode_id`` = index, so the 4 CV
folds are ``id % 4``). Generation is not part of the fit and is reported separately.

Timed, each once (wall clock, ``time.perf_counter``), for each size:
  (a) build   ``build_tilt_data(model, episodes)``: contexts, features, merging of
              identical (fold, goal, state, context, confident) rows
  (b) fit     ``MinCrossEntropy().fit(data)``: lambda chosen by 4-fold held-out NLL over
              the 5 default lambdas (20 L-BFGS solves), then the final fit
  (c) fit1    ``MinCrossEntropy().fit_lambda(data, 1e-3)``: one L-BFGS solve
Peak memory: a second, untimed pass of each step under ``tracemalloc`` (Python and
numpy allocations made by that step); the process's ru_maxrss at the end.

Usage: python benchmarks/bench_fit.py [--quick] [--json PATH]
"""

from __future__ import annotations

import gc
import os
import resource
import sys
import time
import tracemalloc
from collections.abc import Callable
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as C  # noqa: E402  (pins to one core before numpy loads)
import numpy as np  # noqa: E402

from server.engine import (  # noqa: E402
    Assistant,
    EpisodeLog,
    MinCrossEntropy,
    UserModel,
    World,
    build_tilt_data,
    load_map,
    make_user,
    run_episode,
    soft_values,
)

MAP = "maze"
FIXED_LAMBDA = 1e-3
GOAL_SECONDS_1M = 10.0


def generate(world: World, n_steps: int, seed: int) -> tuple[list[EpisodeLog], float]:
    model = UserModel(world, soft_values(world))
    assistant = Assistant(world, "prior", model=model, horizon=2)
    logs: list[EpisodeLog] = []
    total = 0
    t0 = time.perf_counter()
    while total < n_steps:
        i = len(logs)
        rng = np.random.default_rng(np.random.SeedSequence([seed, i]))
        goal = int(rng.integers(world.n_goals))
        log = run_episode(world, make_user("stubborn"), goal, assistant, model, rng)
        log.episode_id = i
        logs.append(log)
        total += log.n_steps
    return logs, time.perf_counter() - t0


def first_steps(logs: list[EpisodeLog], n_steps: int) -> list[EpisodeLog]:
    out, total = [], 0
    for log in logs:
        if total >= n_steps:
            break
        out.append(log)
        total += log.n_steps
    return out


def timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    gc.collect()
    t0 = time.perf_counter()
    res = fn()
    return time.perf_counter() - t0, res


def peak_mb(fn: Callable[[], Any]) -> float:
    gc.collect()
    tracemalloc.start()
    try:
        fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak / 2**20


def main() -> None:
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=None,
        help="step counts (default 100000 1000000; --quick 5000 20000)",
    )
    ap.add_argument("--no-mem", action="store_true", help="skip the tracemalloc passes")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    info = C.machine_info()
    C.print_machine(info)
    sizes = sorted(args.sizes or ([5_000, 20_000] if args.quick else [100_000, 1_000_000]))

    world = World(load_map(MAP))
    model = UserModel(world, soft_values(world))  # the prior model, as Dagger.refit uses
    _ = model.bound_features
    pool, gen_s = generate(world, sizes[-1], args.seed)
    n_pool = sum(e.n_steps for e in pool)
    print(
        f"generated {len(pool):,} episodes, {n_pool:,} steps on {MAP} in {gen_s:.1f} s "
        f"(stubborn users under a prior H=2 assistant, run_episode)"
    )

    results = []
    for n in sizes:
        eps = first_steps(pool, n)
        steps = sum(e.n_steps for e in eps)
        t_build, data = timed(lambda e=eps: build_tilt_data(model, e))
        t_fit, est = timed(lambda d=data: MinCrossEntropy().fit(d))
        t_fit1, _ = timed(lambda d=data: MinCrossEntropy().fit_lambda(d, FIXED_LAMBDA))
        row: dict[str, Any] = {
            "target_steps": n,
            "episodes": len(eps),
            "steps": steps,
            "rows": int(data.logp0.shape[0]),
            "features": data.n_features,
            "build_s": t_build,
            "fit_cv_s": t_fit,
            "fit_single_s": t_fit1,
            "build_plus_fit_s": t_build + t_fit,
            "lambda": est.lambda_,
            "converged": est.converged_,
            "train_nll": est.train_nll_,
        }
        if not args.no_mem:
            row["build_peak_mb"] = peak_mb(lambda e=eps: build_tilt_data(model, e))
            row["fit_cv_peak_mb"] = peak_mb(lambda d=data: MinCrossEntropy().fit(d))
            row["fit_single_peak_mb"] = peak_mb(
                lambda d=data: MinCrossEntropy().fit_lambda(d, FIXED_LAMBDA)
            )
        results.append(row)
        del data
    maxrss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    print("\nfit time, seconds (peak: tracemalloc MB of that step)")
    headers = [
        "steps",
        "episodes",
        "merged rows",
        "build s",
        "fit (CV) s",
        "fit 1 lambda s",
        "build+fit s",
        "lambda",
        "build peak",
        "fit peak",
        "fit1 peak",
    ]
    C.print_table(
        headers,
        [
            [
                r["steps"],
                r["episodes"],
                r["rows"],
                r["build_s"],
                r["fit_cv_s"],
                r["fit_single_s"],
                r["build_plus_fit_s"],
                f"{r['lambda']:g}",
                r.get("build_peak_mb", float("nan")),
                r.get("fit_cv_peak_mb", float("nan")),
                r.get("fit_single_peak_mb", float("nan")),
            ]
            for r in results
        ],
        digits=[0, 0, 0, 2, 2, 2, 2, 0, 1, 1, 1],
    )
    print(f"process ru_maxrss {maxrss_mb:.0f} MB (includes the episode pool)")
    big = [r for r in results if r["target_steps"] == 1_000_000]
    if big:
        t = big[0]["build_plus_fit_s"]
        print(
            f"goal 1M steps <= {GOAL_SECONDS_1M:.0f} s (build + CV fit): {t:.2f} s -> "
            f"{'met' if t <= GOAL_SECONDS_1M else 'NOT met'}"
        )
    C.write_json(
        args.json,
        {
            "benchmark": "fit",
            "quick": args.quick,
            "machine": info,
            "map": MAP,
            "generation": {
                "episodes": len(pool),
                "steps": n_pool,
                "seconds": gen_s,
                "user": "stubborn",
                "assistant": "prior H=2",
            },
            "fixed_lambda": FIXED_LAMBDA,
            "maxrss_mb": maxrss_mb,
            "results": results,
        },
    )


if __name__ == "__main__":
    main()
