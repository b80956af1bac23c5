"""The benchmarks still run (their --quick smoke mode); they assert nothing themselves."""

from __future__ import annotations

import json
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
