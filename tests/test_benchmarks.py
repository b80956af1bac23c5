"""The benchmarks still run (their --quick smoke mode); they assert nothing themselves."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
@pytest.mark.parametrize(
    ("script", "needle"),
    [
        ("bench_decision.py", "contract p99"),
        ("bench_values.py", "soft_values"),
        ("bench_fit.py", "merged rows"),
        ("bench_roundtrip.py", "keypress round trip"),
        ("bench_trainer.py", "hot-swap delay"),
        ("bench_export.py", "rows/s"),
        ("bench_metrics.py", "per-key metric cost"),
        ("bench_planned.py", "planned / plain, median per key"),
    ],
)
def test_benchmark_quick_run_prints_figures(script: str, needle: str, tmp_path: Path) -> None:
    out = tmp_path / "figures.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), "--quick", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert needle in proc.stdout
    assert json.loads(out.read_text())["quick"] is True


FINAL_LINE = re.compile(
    r"clients=(?P<clients>\d+) keys_per_s=(?P<keys>\d+\.\d) step_p99_ms=\d+\.\d "
    r"ack_p99_ms=\d+\.\d lost_steps=(?P<lost>\d+) doubled_steps=(?P<doubled>\d+) "
    r"echo_ratio=\d+\.\d{3}"
)


@pytest.mark.slow
def test_load_quick_run_loses_and_doubles_nothing(tmp_path: Path) -> None:
    """benchmarks/load.py --quick: a few clients for a few seconds against a real app
    process and the echo server, with the pause probe and a setting. Asserts the final
    line's format, that the database check found no lost and no doubled key, and that
    the probe reported from both servers; not the timings."""
    out = tmp_path / "load.json"
    proc = subprocess.run(
        [
            *(sys.executable, str(ROOT / "benchmarks" / "load.py"), "--quick", "--json", str(out)),
            *("--pauses", "--set", "write_batch_ms=4"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        check=False,
    )
    last = proc.stdout.rstrip("\n").rsplit("\n", 1)[-1]
    match = FINAL_LINE.fullmatch(last)
    assert match is not None, f"final line {last!r}\n{proc.stdout[-3000:]}\n{proc.stderr[-2000:]}"
    assert (match["lost"], match["doubled"]) == ("0", "0")
    assert proc.returncode == 0, proc.stdout[-3000:]  # 1: lost, doubled, or no key played
    figures = json.loads(out.read_text())
    assert figures["quick"] is True
    assert int(match["clients"]) == figures["plan"]["clients"]
    for server in ("assistlab", "echo"):
        assert figures[server]["errors"] == 0, figures[server]["error_samples"]
    assert figures["database"]["keys_acked"] > 0
    assert figures["plan"]["settings"] == [["write_batch_ms", "4"]]
    for server in ("assistlab", "echo"):  # --pauses: the probe ran in both servers
        paused = figures[server]["pauses"]
        assert paused["probe_lines"] >= 1
        assert set(paused["gc"]) == {"0", "1", "2"}
    assert "assistlab pauses in the window:" in proc.stdout


@pytest.mark.slow
def test_load_quick_run_through_a_delayed_link(tmp_path: Path) -> None:
    """benchmarks/load.py --rtt-ms: every client's frames wait half the round trip each
    way, so no step comes back sooner than the round trip; nothing is lost or doubled."""
    out = tmp_path / "load.json"
    proc = subprocess.run(
        [
            *(sys.executable, str(ROOT / "benchmarks" / "load.py"), "--quick", "--no-echo"),
            *("--rtt-ms", "120", "--json", str(out)),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    figures = json.loads(out.read_text())
    assert figures["plan"]["rtt_ms"] == 120.0
    steps = figures["assistlab"]["step_ms"]
    assert steps["n"] > 0
    assert steps["p50"] >= 120.0
    assert figures["database"]["lost"] == figures["database"]["doubled"] == 0
    assert "every client 120 ms away" in proc.stdout
