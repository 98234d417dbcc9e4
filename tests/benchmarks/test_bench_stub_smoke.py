"""bench_stub.py runs (2 simulated seconds) and prints its table; no timing is asserted."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "tests" / "benchmarks" / "bench_stub.py"


def test_bench_stub_short_run_prints_its_table():
    p = subprocess.run([sys.executable, str(SCRIPT), "--duration", "2"], capture_output=True,
                       text=True, timeout=180, cwd=ROOT)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "RTF" in p.stdout and "speedup" in p.stdout
    lines = [ln.split() for ln in p.stdout.splitlines() if ln.split()[:1] == ["2"]]
    assert [ln[1] for ln in lines] == ["20", "1000"]  # the paced run and the unpaced one
