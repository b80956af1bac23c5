"""Export speed and memory: the step table through the API's stream and the whole study
through the command's writer, on SQLite and (with ``--postgres-url``) PostgreSQL.

Builds a database with ``--steps`` steps (default 200k; ``--quick``: 5k) in episodes of
200 steps, 2 per participant, inserted in bulk, plus a few events and answers. Then, for
each backend and format, one measurement per **child process**, so that each peak RSS
(``resource.getrusage``'s ``ru_maxrss``) is its own:

- ``api``: ``GET /admin/api/export/step.FORMAT`` through ``TestClient`` (the app in the
  same process), reading the streamed body chunk by chunk and counting its bytes;
- ``cli``: ``assistlab export --format FORMAT`` (every table, codebook, manifest, the
  SHA-256 of each file) into a fresh directory.

Printed per row: rows exported, seconds, rows/s, MB written, the child's peak RSS
(``ru_maxrss``) during the export and how much that is above the resident set just
before it started (the peak is reset there through ``/proc/self/clear_refs``, so the
imports' own peak does not count; a note says when that is not possible). Nothing is
asserted.

Usage: python benchmarks/bench_export.py [--quick] [--json PATH] [--steps N]
       [--postgres-url postgresql://postgres@127.0.0.1:5432/test]
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = os.path.dirname(os.path.abspath(__file__))
# This checkout's server package, not whichever one is installed (an editable install
# may point at another worktree), for the parent and its child processes alike.
sys.path[:0] = [HERE, os.path.dirname(HERE)]
import _common as C  # noqa: E402  (pins to one core before numpy loads)

STUDY_ID = "bench-export"
STUDY = f"""
id = "{STUDY_ID}"
name = "export benchmark"
maps = ["open"]
conditions = ["timeopt", "prior"]
trials_per_participant = 2
practice_trials = 0
"""
SECRET = "bench-export-" + "s" * 40
STEPS_PER_EPISODE = 200


def _peak_rss_kb() -> int:
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)  # KiB on Linux


def _reset_peak_rss() -> bool:
    """Reset the peak RSS to the current RSS (Linux >= 4.0: ``clear_refs`` 5 resets the
    high-water mark that ``ru_maxrss`` reports), so that the peak after an export is the
    export's, not the imports'."""
    try:
        with open("/proc/self/clear_refs", "w", encoding="ascii") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def _rss_now_kb() -> int:
    """The resident set now (VmRSS), KiB; the peak where /proc is missing."""
    try:
        with open("/proc/self/status", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass  # no /proc (not Linux): the peak below stands in
    return _peak_rss_kb()


def build(url: str, study_file: Path, n_steps: int) -> str:
    """Fill the database at ``url``; returns a read-scope API token."""
    from server.admin.tokens import create_token
    from server.db import make_engine, session_factory, upgrade
    from server.study.config import load_study
    from server.study.models.base import Base, utcnow
    from server.study.service import ensure_study

    upgrade(url)
    engine = make_engine(url)
    t = Base.metadata.tables
    n_episodes = max(1, -(-n_steps // STEPS_PER_EPISODE))
    now = utcnow()
    try:
        with session_factory(engine).begin() as s:
            ensure_study(s, load_study(study_file))
            token = create_token(s, "bench", "read")[1]
        with engine.begin() as conn:
            participants = [
                {
                    "id": f"p{i}",
                    "study_id": STUDY_ID,
                    "platform": "mturk",
                    "worker_id": f"W{i:06d}",
                    "assignment_id": f"A{i:06d}",
                    "hit_id": "HIT",
                    "condition": "timeopt" if i % 2 else "prior",
                    "status": "submitted",
                    "socket_claims": 1,
                    "created_at": now,
                    "updated_at": now,
                }
                for i in range((n_episodes + 1) // 2)
            ]
            conn.execute(t["participant"].insert(), participants)
            conn.execute(
                t["episode"].insert(),
                [
                    {
                        "id": f"e{j}",
                        "participant_id": f"p{j // 2}",
                        "study_id": STUDY_ID,
                        "trial_index": j % 2,
                        "attempt": 0,
                        "practice": False,
                        "condition": "timeopt" if (j // 2) % 2 else "prior",
                        "map_name": "open",
                        "map_digest": "0" * 64,
                        "goal": j % 3,
                        "model_version": 0,
                        "started_at": now,
                        "ended_at": now,
                        "outcome": "reached",
                        "n_steps": STEPS_PER_EPISODE,
                        "user_cost": 210.5,
                        "total_time": 200.0,
                        "n_inputs": STEPS_PER_EPISODE,
                        "n_switches": 3,
                        "n_fights": 1,
                    }
                    for j in range(n_episodes)
                ],
            )
            conn.execute(
                t["event"].insert(),
                [
                    {"participant_id": p["id"], "kind": "focus", "payload": {}, "created_at": now}
                    for p in participants
                ],
            )
            for start in range(0, n_steps, 10000):
                conn.execute(
                    t["step"].insert(),
                    [
                        {
                            "episode_id": f"e{i // STEPS_PER_EPISODE}",
                            "seq": i % STEPS_PER_EPISODE,
                            "t": i % STEPS_PER_EPISODE,
                            "state_before": (7 * i) % 1250,
                            "key": i % 5,
                            "effect": i % 4,
                            "state_input": (7 * i + 1) % 1250,
                            "action": int(i % 17 == 0),
                            "state_after": (7 * i + 2) % 1250,
                            "belief": [0.125, 0.375, 0.5],
                            "q_keep": 41.0 + (i % 13) / 8,
                            "q_switch": 43.0 + (i % 11) / 8,
                            "cost": 1.0,
                            "time": 1.0,
                            "decision_us": 18.0 + (i % 29),
                            "client_time_ms": 1.7e12 + 150.0 * i,
                            "received_at": now,
                        }
                        for i in range(start, min(n_steps, start + 10000))
                    ],
                )
    finally:
        engine.dispose()
    return token


def child(mode: str, fmt: str, url: str, study_file: str, token: str) -> dict[str, Any]:
    """One measurement (runs in its own process)."""
    os.environ["ASSISTLAB_SECRET_KEY"] = SECRET
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.cli import main
    from server.config import Settings

    if mode == "api":
        app = create_app(
            Settings(env="test", database_url=url, study_file=Path(study_file), secret_key=SECRET)
        )
        with TestClient(app) as client:
            headers = {"Authorization": f"Bearer {token}"}
            # warm up: lazy imports, the first connection, compiled statements
            client.get(f"/admin/api/export/study.{fmt}", headers=headers).raise_for_status()
            reset = _reset_peak_rss()
            before = _rss_now_kb()
            start = time.perf_counter()
            nbytes = lines = chunks = 0
            with client.stream("GET", f"/admin/api/export/step.{fmt}", headers=headers) as r:
                r.raise_for_status()
                for chunk in r.iter_raw():
                    nbytes += len(chunk)
                    lines += chunk.count(b"\n")
                    chunks += 1
            seconds = time.perf_counter() - start
        rows = lines - (1 if fmt == "csv" else 0)
    else:
        out = Path(tempfile.mkdtemp(prefix="bench-export-"))
        argv = ["export", "--out", str(out), "--format", fmt, "--database-url", url]
        argv += ["--study", study_file, "--no-progress"]
        import io
        from contextlib import redirect_stdout

        import server.admin.export_cli
        import server.admin.export_files  # noqa: F401  (imported before the peak is reset)

        reset = _reset_peak_rss()
        before = _rss_now_kb()
        start = time.perf_counter()
        with redirect_stdout(io.StringIO()):
            main(argv)
        seconds = time.perf_counter() - start
        manifest = json.loads((out / "manifest.json").read_text())
        rows = sum(f["rows"] for f in manifest["files"] if f["rows"] is not None)
        nbytes = sum(f["bytes"] for f in manifest["files"])
        chunks = 0
    peak = _peak_rss_kb()
    return {
        "mode": mode,
        "format": fmt,
        "rows": rows,
        "seconds": seconds,
        "rows_per_s": rows / seconds,
        "mb": nbytes / 1e6,
        "chunks": chunks,
        "rss_peak_mb": peak / 1024,
        "rss_growth_mb": (peak - before) / 1024,
        "peak_reset": reset,
    }


def measure(backend: str, url: str, study_file: Path, token: str) -> list[dict[str, Any]]:
    out = []
    runs = [("api", "csv"), ("api", "jsonl"), ("cli", "csv"), ("cli", "jsonl")]
    try:
        import pyarrow  # noqa: F401

        runs.append(("cli", "parquet"))
    except ImportError:
        pass  # pyarrow is an optional extra: no Parquet row without it
    for mode, fmt in runs:
        proc = subprocess.run(
            [sys.executable, __file__, "--child", mode, fmt, url, str(study_file), token],
            capture_output=True,
            text=True,
            check=False,
        )
        if proc.returncode != 0:
            print(f"note: {backend} {mode} {fmt} failed: {proc.stderr.strip().splitlines()[-1:]}")
            continue
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        if not row["peak_reset"]:
            print(f"note: {backend} {mode} {fmt}: the peak RSS could not be reset")
        out.append({"backend": backend, **row})
    return out


def main() -> None:
    if sys.argv[1:2] == ["--child"]:
        print(json.dumps(child(*sys.argv[2:7])))
        return
    p = C.parser(__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=200_000, help="steps in the database")
    p.add_argument("--postgres-url", metavar="URL", help="also on a fresh PostgreSQL database")
    args = p.parse_args()
    n_steps = 5000 if args.quick else args.steps
    info = C.machine_info()
    C.print_machine(info)
    print(f"{n_steps:,} steps in episodes of {STEPS_PER_EPISODE}; one child process per row")
    results: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench-export-") as tmp:
        study_file = Path(tmp) / "study.toml"
        study_file.write_text(STUDY)
        url = f"sqlite:///{Path(tmp) / 'export.db'}"
        start = time.perf_counter()
        token = build(url, study_file, n_steps)
        print(f"built the SQLite database in {time.perf_counter() - start:.1f} s")
        results += measure("sqlite", url, study_file, token)
        if args.postgres_url:
            from server.db import fresh_postgres_database

            with fresh_postgres_database(args.postgres_url, prefix="assistlab_bench") as pg:
                start = time.perf_counter()
                token = build(pg, study_file, n_steps)
                print(f"built the PostgreSQL database in {time.perf_counter() - start:.1f} s")
                results += measure("postgresql", pg, study_file, token)
    print("\nexport of the step table (api) and of the whole study (cli)")
    C.print_table(
        [
            "backend",
            "mode",
            "format",
            "rows",
            "seconds",
            "rows/s",
            "MB out",
            "peak RSS MB",
            "RSS growth MB",
        ],
        [
            (
                r["backend"],
                r["mode"],
                r["format"],
                r["rows"],
                r["seconds"],
                r["rows_per_s"],
                r["mb"],
                r["rss_peak_mb"],
                r["rss_growth_mb"],
            )
            for r in results
        ],
        digits=[0, 0, 0, 0, 2, 0, 1, 1, 1],
    )
    C.write_json(
        args.json, {"quick": args.quick, "steps": n_steps, "machine": info, "results": results}
    )


if __name__ == "__main__":
    main()
