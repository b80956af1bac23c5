"""Shared helpers of the benchmark scripts: machine description, core pinning,
percentiles, plain tables and the JSON dump. Not a benchmark itself.

Importing this module pins the process to core 0 (unless ``--no-pin`` is on the command
line) *before* numpy is imported: OpenBLAS sizes its thread pool from the affinity mask
when it loads, so pinning afterwards would leave a second BLAS thread competing for the
one core (on this 2-core machine that made the model fit 5-7x slower). It then imports
``server``, whose ``__init__`` sets ``OPENBLAS_NUM_THREADS=1`` (unless set) as the app
does, so that ``--no-pin`` runs see the app's BLAS configuration. Scripts must import
``_common`` before numpy.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Sequence
from typing import Any


def pin_to_one_core(core: int = 0) -> list[int] | None:
    """Pin this process to one core (Linux); returns the affinity now in force."""
    try:
        os.sched_setaffinity(0, {core})
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None


_NUMPY_ALREADY_LOADED = "numpy" in sys.modules
AFFINITY: list[int] | None = None if "--no-pin" in sys.argv[1:] else pin_to_one_core(0)

import numpy as np  # noqa: E402

import server  # noqa: E402,F401  (sets the app's BLAS thread defaults before numpy loads)


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def process_threads() -> int | None:
    try:
        with open("/proc/self/status", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("Threads:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def machine_info() -> dict[str, Any]:
    import scipy

    a = np.ones((4096, 16))
    _ = a @ np.ones(16)  # start the BLAS pool, if any, before counting threads
    return {
        "cpu": cpu_model(),
        "logical_cpus": os.cpu_count(),
        "affinity": AFFINITY,
        "pinned_before_numpy": AFFINITY is not None and not _NUMPY_ALREADY_LOADED,
        "process_threads": process_threads(),
        "python": platform.python_version(),
        "implementation": platform.python_implementation(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "platform": platform.platform(),
    }


def speed_check() -> float:
    """Seconds for a bare 10M-iteration Python loop (in a function: locals): how fast
    this (shared, virtual) machine is just now. Here it gave 0.39 to 0.74 s within one
    hour, so figures of runs with different speed checks are not comparable."""
    start = time.perf_counter()
    total = 0
    for i in range(10_000_000):
        total += i
    return time.perf_counter() - start


def print_machine(info: dict[str, Any]) -> None:
    affinity = info["affinity"]
    pinned = f"pinned to {affinity}" if affinity is not None else "not pinned"
    print(
        f"machine: {info['cpu']} ({info['logical_cpus']} logical CPUs, {pinned}, "
        f"{info['process_threads']} thread(s)); "
        f"{info['implementation']} {info['python']}, numpy {info['numpy']}, "
        f"scipy {info['scipy']}; {info['platform']}"
    )
    if info["affinity"] is not None and not info["pinned_before_numpy"]:
        print("note: numpy was loaded before pinning; BLAS may run more than one thread")


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="a small smoke run (seconds)")
    p.add_argument("--json", metavar="PATH", help="also write the figures as JSON to PATH")
    p.add_argument("--no-pin", action="store_true", help="do not pin to one core")
    return p


def percentiles(samples: Sequence[float] | np.ndarray) -> dict[str, float]:
    """n, mean, p50, p90, p99, max of a sample (NaN when empty)."""
    x = np.asarray(samples, dtype=np.float64)
    if x.size == 0:
        nan = float("nan")
        return {"n": 0, "mean": nan, "p50": nan, "p90": nan, "p99": nan, "max": nan}
    p50, p90, p99 = np.percentile(x, [50, 90, 99])
    return {
        "n": int(x.size),
        "mean": float(x.mean()),
        "p50": float(p50),
        "p90": float(p90),
        "p99": float(p99),
        "max": float(x.max()),
    }


def fmt(v: Any, digits: int = 1) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, (int, np.integer)):
        return f"{int(v):,}"
    if isinstance(v, (float, np.floating)):
        if not np.isfinite(v):
            return "-"
        return f"{float(v):,.{digits}f}"
    return str(v)


def print_table(
    headers: Sequence[str], rows: Sequence[Sequence[Any]], digits: int | Sequence[int] = 1
) -> None:
    """A plain fixed-width table (first column left-aligned, the rest right-aligned)."""
    dig = [digits] * len(headers) if isinstance(digits, int) else list(digits)
    cells = [[fmt(v, dig[i]) for i, v in enumerate(r)] for r in rows]
    widths = [
        max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(headers)
    ]

    def line(vals: Sequence[str]) -> str:
        out = [vals[0].ljust(widths[0])]
        out += [v.rjust(widths[i]) for i, v in enumerate(vals) if i > 0]
        return "  ".join(out).rstrip()

    print(line(list(headers)))
    print(line(["-" * w for w in widths]))
    for r in cells:
        print(line(r))
    sys.stdout.flush()


def write_json(path: str | None, payload: dict[str, Any]) -> None:
    if not path:
        return
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(payload, fh, indent=2, sort_keys=False, default=_default)
        fh.write("\n")
    print(f"wrote {path}")


def _default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
