"""The scale benchmark runs (--quick: tiny sizes, a LocalCluster on loopback it stops itself);
no timing is asserted, only that it ran, printed its table and its agreement row passed."""

import subprocess
import sys

import pytest

from .conftest import ROOT

pytest.importorskip("distributed")


def test_scale_benchmark_quick_runs_and_prints_a_table():
    p = subprocess.run(
        [sys.executable, str(ROOT / "tests/benchmarks/bench_montecarlo_scale.py"), "--quick"],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert p.returncode == 0, p.stdout + p.stderr
    out = p.stdout
    assert "benchmark" in out and "figure" in out and "target" in out and "CPUs" in out
    agreement = next(line for line in out.splitlines() if "subsample agrees" in line)
    assert agreement.rstrip().endswith("PASS")
    assert "LocalCluster 2 workers" in out and "peak RSS of each worker" in out
