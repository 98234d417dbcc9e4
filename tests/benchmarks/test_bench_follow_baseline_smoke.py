"""bench_follow_baseline.py runs (--quick) and prints both followers' figures; no timing or
figure is asserted."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "tests" / "benchmarks" / "bench_follow_baseline.py"


def test_bench_follow_baseline_quick_runs_and_prints_its_table():
    p = subprocess.run([sys.executable, str(SCRIPT), "--quick"], capture_output=True,
                       text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 0, p.stdout + p.stderr
    out = p.stdout
    assert "benchmark" in out and "result" in out and "target" in out
    assert out.count(" ours ") == 2 and out.count("AP_Follow P=0.1") == 2
    assert "nan" not in out
