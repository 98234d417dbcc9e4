"""bench_formation.py runs (--quick) and prints its table; no timing is asserted."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "tests" / "benchmarks" / "bench_formation.py"


def test_bench_formation_quick_runs_and_prints_its_table():
    p = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert p.returncode == 0, p.stdout + p.stderr
    out = p.stdout
    assert "benchmark" in out and "target" in out and "result" in out
    assert "plan_formation 4 followers" in out and "plan_formation 8 followers" in out
    assert "REFUSED" not in out  # every timed plan is a feasible formation
    assert "whole process" in out and "CPUs" in out
