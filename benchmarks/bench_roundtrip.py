"""Web round trip of a keypress: headless bots against a real `assistlab serve`.

Starts ``assistlab serve`` itself (one uvicorn process, a fresh SQLite file; and, with
``--postgres-url``, a second server on a fresh PostgreSQL database
``assistlab_bench_<hex>``, created with AUTOCOMMIT and dropped afterwards), then runs
1, 50 and 200 concurrent bots (``--quick``: 1 and 5) through the whole flow (preview,
join, consent, practice + 2 trials on the ``open`` map under ``timeopt`` / ``prior``,
survey, submit). The round trip of a key is the bot's time from sending the ``key``
frame to reading its ``step`` frame: websocket, server loop and the engine's decision
(since issue 8 the ``step`` is sent before the key is stored; its ``ack`` follows the
writer's commit: benchmarks/load.py times both).

Two paces: ``human`` bots wait ``--think-ms`` (default 150 ms) between keys, about the
fastest a person presses; ``flat-out`` bots press the next key as soon as they have the
answer to the last, which measures the server at saturation. The server runs with
``ASSISTLAB_MIN_KEY_INTERVAL_MS=0`` so neither pace is refused.

On Linux the bots (this process) are pinned to core 0 and the server to core 1 (a
2-core machine: the two share it, and PostgreSQL runs on both); ``--no-pin`` pins
neither. ``--workers N`` runs N app processes (``assistlab serve --workers N``; nothing
is pinned then, so that they can use every core: compare with a ``--no-pin`` run of one
process). Before the measured runs, 3 bots per process warm the engine caches
(excluded).

Usage: python benchmarks/bench_roundtrip.py [--quick] [--json PATH] [--workers N]
       [--postgres-url postgresql://postgres@127.0.0.1:5432/test] [--think-ms MS]
"""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as C  # noqa: E402  (pins to one core before numpy loads)

from server.bots import run_bots  # noqa: E402
from server.bots.local import local_server  # noqa: E402
from server.db import fresh_postgres_database  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
STUDY = """
id = "bench-roundtrip"
name = "round-trip benchmark"
maps = ["open"]
conditions = ["timeopt", "prior"]
trials_per_participant = 2
practice_trials = 1
"""
POPULATION = "boltzmann"


@contextmanager
def serve(database_url: str, tmp: Path, *, pin: bool, workers: int = 1) -> Iterator[str]:
    """``assistlab serve`` on a free loopback port (pinned to core 1 if ``pin``) with
    ``workers`` app processes; yields its URL."""
    study = tmp / "study.toml"
    study.write_text(STUDY)
    log_path = tmp / f"server-{len(list(tmp.glob('server-*.log')))}.log"
    cores = os.cpu_count() or 1

    def pin_server() -> None:  # runs in the child before exec
        if pin and cores > 1 and hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, {1})
        elif hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, set(range(cores)))

    settings = {"ASSISTLAB_MIN_KEY_INTERVAL_MS": "0", "ASSISTLAB_WORKERS": str(workers)}
    with local_server(
        study, database_url, log_path, settings=settings, preexec_fn=pin_server
    ) as url:
        yield url
    tracebacks = log_path.read_text().count("Traceback")
    if tracebacks:
        print(f"note: the server logged {tracebacks} traceback(s) ({log_path})")


def measure(
    url: str, backend: str, sizes: list[int], think_ms: float, workers: int
) -> list[dict[str, Any]]:
    warm = 3 * workers  # each process warms its own engine caches
    run_bots(url, warm, POPULATION, concurrency=warm, seed=999)  # warm-up, not reported
    rows = []
    for pace, ms in (("human", think_ms), ("flat-out", 0.0)):
        for n in sizes:
            s = run_bots(url, n, POPULATION, concurrency=n, seed=n, think_ms=ms, timeout_s=300)
            s.update(backend=backend, pace=pace, think_ms=ms, bots=n, workers=workers)
            rows.append(s)
            print(
                f"  {backend} {pace:8s} {n:4d} bots: p50 {s['rtt_ms_p50']} ms, "
                f"p99 {s['rtt_ms_p99']} ms, {s['keys_per_s']} keys/s, errors {s['errors']}",
                flush=True,
            )
    return rows


def main() -> int:
    p = C.parser(__doc__.splitlines()[0])
    p.add_argument("--postgres-url", metavar="URL", help="also run on a fresh database here")
    p.add_argument("--think-ms", type=float, default=150.0, help="pause of 'human' bots")
    p.add_argument("--workers", type=int, default=1, help="app processes (default: 1)")
    args = p.parse_args()
    if args.workers < 1:
        p.error(f"--workers must be >= 1, got {args.workers}")
    info = C.machine_info()
    C.print_machine(info)
    sizes = [1, 5] if args.quick else [1, 50, 200]
    workers = args.workers
    pin = not args.no_pin and workers == 1
    processes = "one uvicorn process" if workers == 1 else f"{workers} uvicorn processes"
    print(
        f"{processes} ({'pinned to core 1' if pin else 'not pinned'}), bots in this "
        f"process ({'core 0' if pin else 'not pinned'}); population {POPULATION}, map open, "
        "3 episodes per bot (practice + timeopt/prior trials), human pace "
        f"{args.think_ms:g} ms between keys"
    )
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench-roundtrip-") as d:
        tmp = Path(d)
        with serve(f"sqlite:///{tmp / 'bench.db'}", tmp, pin=pin, workers=workers) as url:
            rows += measure(url, "sqlite", sizes, args.think_ms, workers)
        if args.postgres_url:
            with fresh_postgres_database(args.postgres_url, "assistlab_bench") as db_url:
                with serve(db_url, tmp, pin=pin, workers=workers) as url:
                    rows += measure(url, "postgresql", sizes, args.think_ms, workers)
    print("\nkeypress round trip, ms (send key -> its step frame), and throughput")
    C.print_table(
        [
            "backend",
            "procs",
            "pace",
            "bots",
            "keys",
            "p50",
            "p90",
            "p99",
            "max",
            "keys/s",
            "completed",
            "lost",
            "errors",
            "seconds",
        ],
        [
            [
                r["backend"],
                r["workers"],
                r["pace"],
                r["bots"],
                r["keys_sent"],
                r["rtt_ms_p50"],
                r["rtt_ms_p90"],
                r["rtt_ms_p99"],
                r["rtt_ms_max"],
                r["keys_per_s"],
                f"{r['completed']}/{r['bots']}",
                r["lost_steps"],
                r["errors"],
                r["seconds"],
            ]
            for r in rows
        ],
        digits=[0, 0, 0, 0, 0, 1, 1, 1, 1, 0, 0, 0, 0, 1],
    )
    for r in rows:
        if r["error_samples"]:
            head = f"{r['backend']} {r['pace']} {r['bots']} bots"
            print(f"{head}, first errors: {r['error_samples']}")
    C.write_json(
        args.json,
        {
            "benchmark": "roundtrip",
            "quick": args.quick,
            "machine": info,
            "think_ms": args.think_ms,
            "workers": workers,
            "rows": rows,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
