"""bench_formation_replan.py runs (--quick) and prints its table; no timing is asserted."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "tests" / "benchmarks" / "bench_formation_replan.py"


def test_bench_formation_replan_quick_runs_and_prints_its_table():
    p = subprocess.run([sys.executable, str(SCRIPT), "--quick"], capture_output=True, text=True,
                       timeout=300, cwd=ROOT)
    assert p.returncode == 0, p.stdout + p.stderr
    out = p.stdout
    assert "benchmark" in out and "target" in out and "result" in out and "CPUs" in out
    assert "v4-turn, 4 followers: kept re-plan median" in out
    assert "none made" not in out
