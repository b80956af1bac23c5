"""What observability costs: the per-key metric work of the hot path, and how long the
/healthz write check holds SQLite's write lock (docs/monitoring.md).

Per key the game does ``KEYS_APPLIED.inc()``, queues ``(seq, arrival)`` on the socket,
moves it to the ack list when the writer reports it stored, and observes the ack
latency once the ack is sent (server/study/game.py, ws.py). This times exactly those
calls, in memory (one process) and with prometheus-client's multiprocess mode (values
in mmap'ed files; ``--workers N``), each in a fresh interpreter.

    python benchmarks/bench_metrics.py [--keys N] [--checks N] [--postgres URL] [--json F]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections import deque
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def per_key_ns(keys: int) -> dict[str, float]:
    """ns per key of the metric calls (the best of 5 runs), and of an empty loop."""
    from server.observability import KEYS_APPLIED, observe_acks

    def metric_loop() -> float:
        unacked: deque[tuple[int, float]] = deque()
        acking: list[float] = []
        t0 = time.perf_counter_ns()
        for seq in range(keys):
            KEYS_APPLIED.inc()  # Game.key
            unacked.append((seq, time.perf_counter()))
            while unacked and unacked[0][0] <= seq:  # Game.stored
                acking.append(unacked.popleft()[1])
            if acking:  # ws._serve, after the send
                observe_acks(acking)
        return (time.perf_counter_ns() - t0) / keys

    def empty_loop() -> float:
        t0 = time.perf_counter_ns()
        for _seq in range(keys):
            pass
        return (time.perf_counter_ns() - t0) / keys

    metric = min(metric_loop() for _ in range(5))
    empty = min(empty_loop() for _ in range(5))
    return {"metric_ns": metric, "empty_loop_ns": empty, "per_key_ns": metric - empty}


def _child(mode: str, keys: int) -> dict[str, float]:
    env = {k: v for k, v in os.environ.items() if k != "PROMETHEUS_MULTIPROC_DIR"}
    with tempfile.TemporaryDirectory() as directory:
        if mode == "multiprocess":
            env["PROMETHEUS_MULTIPROC_DIR"] = directory
        out = subprocess.run(
            [sys.executable, __file__, "--child", "--keys", str(keys)],
            env=env,
            capture_output=True,
            text=True,
            check=True,
            cwd=ROOT,
        ).stdout
    result: dict[str, float] = json.loads(out.strip().splitlines()[-1])
    return result


def write_checks(url: str, n: int) -> dict[str, float | None]:
    """``n`` write checks (INSERT into study, rolled back): their time and, on SQLite,
    how long each held the process's write lock (median, p99, max; ms)."""
    from server.db import Database, upgrade
    from server.health import _write_check

    upgrade(url)
    db = Database(url)
    try:
        _write_check(db)  # the first connection
        results = [_write_check(db) for _ in range(n)]
    finally:
        db.dispose()
    assert all(r.ok for r in results), results[0]
    total = sorted(r.ms for r in results)
    held = sorted(r.lock_held_ms for r in results if r.lock_held_ms is not None)

    def q(values: list[float], p: float) -> float | None:
        return values[min(len(values) - 1, int(p * len(values)))] if values else None

    return {
        "check_ms_median": statistics.median(total),
        "check_ms_p99": q(total, 0.99),
        "lock_held_ms_median": statistics.median(held) if held else None,
        "lock_held_ms_p99": q(held, 0.99),
        "lock_held_ms_max": held[-1] if held else None,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--keys", type=int, default=200_000)
    p.add_argument("--checks", type=int, default=300)
    p.add_argument("--postgres", metavar="URL", help="also time the write check on PostgreSQL")
    p.add_argument("--quick", action="store_true", help="a few keys and checks (a smoke run)")
    p.add_argument("--json", type=Path, metavar="PATH")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(per_key_ns(args.keys)))
        return 0
    keys, checks = (2_000, 20) if args.quick else (args.keys, args.checks)
    figures: dict[str, Any] = {"quick": args.quick, "keys": keys, "checks": checks}
    for mode in ("in_memory", "multiprocess"):
        figures[mode] = _child(mode, keys)
        f = figures[mode]
        print(
            f"per-key metric cost ({mode}): {f['per_key_ns'] / 1000:.2f} us "
            f"(loop {f['metric_ns']:.0f} ns, empty loop {f['empty_loop_ns']:.0f} ns)"
        )
    with tempfile.TemporaryDirectory() as tmp:
        figures["sqlite"] = write_checks(f"sqlite:///{tmp}/bench.db", checks)
    if args.postgres:
        from server.db import fresh_postgres_database

        with fresh_postgres_database(args.postgres) as url:
            figures["postgresql"] = write_checks(url, checks)
    for backend in ("sqlite", "postgresql"):
        if backend in figures:
            f = figures[backend]
            held = (
                f"; write lock held median {f['lock_held_ms_median']:.3f} ms, p99 "
                f"{f['lock_held_ms_p99']:.3f} ms, max {f['lock_held_ms_max']:.3f} ms"
                if f["lock_held_ms_median"] is not None
                else ""
            )
            print(
                f"health write check ({backend}, {checks} checks): median "
                f"{f['check_ms_median']:.3f} ms, p99 {f['check_ms_p99']:.3f} ms{held}"
            )
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
