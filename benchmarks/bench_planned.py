"""What planned steps cost per key (docs/protocol.md, "Planned steps").

``LiveEpisode.step`` with and without ``predict``, on the same keys of the same
episodes, in one run: a planned episode also decides, after every key, what the
assistant would do after each next key that moves or rotates the robot (up to four
decisions) and takes the planned decision for the key that comes. The keys are a
boltzmann user's against ``timeopt`` on the maze; the assistant's caches are warmed by
``--warmup`` episodes first, as in a long-running server. Each key is timed on its own
(``perf_counter_ns``); the table gives per-key percentiles in microseconds and the ratio
of the medians.

Usage: python benchmarks/bench_planned.py [--quick] [--json PATH]
"""

from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as C  # noqa: E402  (pins to one core before numpy loads)
import numpy as np  # noqa: E402

from server.engine import Assistant, UserModel, World, load_map, make_user, soft_values  # noqa: E402
from server.engine.live import LiveEpisode  # noqa: E402


def episodes_keys(world: World, model: UserModel, n: int, seed: int) -> list[tuple[int, list[int]]]:
    """(goal, keys) of ``n`` episodes of a boltzmann user against timeopt."""
    out = []
    rng = np.random.default_rng(seed)
    assistant = Assistant(world, "timeopt", model=model)
    for _ in range(n):
        goal = int(rng.integers(world.n_goals))
        user = make_user("boltzmann")
        user.begin_trial(world, goal)
        live = LiveEpisode(world, goal, assistant, model)
        keys = []
        while not live.done:
            u = user.act(live.observation(), rng)
            keys.append(u)
            live.step(u)
        out.append((goal, keys))
    return out


def timed(
    world: World, model: UserModel, played: list[tuple[int, list[int]]], predict: bool
) -> list[float]:
    assistant = Assistant(world, "timeopt", model=model)
    us: list[float] = []
    for goal, keys in played:
        live = LiveEpisode(world, goal, assistant, model, predict=predict)
        for u in keys:
            t0 = time.perf_counter_ns()
            live.step(u)
            us.append((time.perf_counter_ns() - t0) / 1000.0)
    return us


def main() -> None:
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--warmup", type=int, default=None, help="episodes before timing")
    ap.add_argument("--measure", type=int, default=None, help="episodes timed")
    args = ap.parse_args()
    warmup = args.warmup if args.warmup is not None else (2 if args.quick else 20)
    measure = args.measure if args.measure is not None else (3 if args.quick else 40)
    info = C.machine_info()
    C.print_machine(info)
    world = World(load_map("maze"))
    model = UserModel(world, soft_values(world))
    played = episodes_keys(world, model, warmup + measure, seed=0)
    rows, figures = [], {}
    for predict in (False, True):
        timed(world, model, played[:warmup], predict)  # warm the caches
        us = timed(world, model, played[warmup:], predict)
        p = C.percentiles(us)
        name = "planned" if predict else "plain"
        figures[name] = p
        rows.append([name, p["n"], p["p50"], p["p90"], p["p99"], p["max"]])
    C.print_table(["step", "keys", "p50 us", "p90 us", "p99 us", "max us"], rows)
    ratio = figures["planned"]["p50"] / figures["plain"]["p50"]
    print(f"planned / plain, median per key: {ratio:.2f}x")
    payload = {"quick": args.quick, "machine": info, "figures": figures, "ratio_p50": ratio}
    C.write_json(args.json, payload)


if __name__ == "__main__":
    main()
