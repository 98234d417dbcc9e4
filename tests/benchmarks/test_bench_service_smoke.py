"""bench_service.py runs (--quick) and prints its table; no timing is asserted."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "tests" / "benchmarks" / "bench_service.py"


def test_bench_service_quick_runs_and_prints_its_table():
    p = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick"],
        capture_output=True,
        text=True,
        timeout=180,
        cwd=ROOT,
    )
    assert p.returncode == 0, p.stdout + p.stderr
    out = p.stdout
    assert "benchmark" in out and "p50 ms" in out and "p99 ms" in out and "CPU %" in out
    assert "target" in out and "result" in out
    assert "floor: asyncio + pymavlink echo" in out
    assert "service: companion run latency" in out and "service: companion run CPU" in out
    # The formation, with its fixes in one burst and at independent phases, each beside a floor
    for tag in (", 1 leader + 8 followers latency",
                ", 1 leader + 8 followers, independent phases latency"):
        assert "service: companion run" + tag in out
    assert "floor: asyncio + pymavlink echo, 1 leader + 8 followers, independent phases" in out
    assert "CPUs" in out  # the machine line
    # Both servers answered: every run line shows matched setpoints, not "no setpoint".
    assert "no setpoint" not in out
