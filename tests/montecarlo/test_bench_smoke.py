"""Every benchmark script runs (tiny sizes): CI exercises them; no timing is asserted."""

import subprocess
import sys

import pytest

from .conftest import ROOT

BENCH = ROOT / "tests" / "benchmarks"


@pytest.mark.parametrize(
    "script",
    ["bench_guidance.py", "bench_montecarlo.py"],
)
def test_benchmark_runs_and_prints_a_table(script):
    p = subprocess.run(
        [sys.executable, str(BENCH / script), "--quick"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert p.returncode == 0, p.stdout + p.stderr
    assert "benchmark" in p.stdout and "figure" in p.stdout and "target" in p.stdout
    assert "CPUs" in p.stdout  # the machine line
