"""bench_tlog.py and bench_replay.py run (--quick) and print their tables; no timing asserted.

What is checked is what the figures rest on: both readers yielded the same messages, and the
replay read every record of the file it generated."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "tests" / "benchmarks"


def _quick(script: str) -> str:
    p = subprocess.run([sys.executable, str(BENCH / script), "--quick"], capture_output=True,
                       text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "machine:" in p.stdout and "benchmark" in p.stdout and "msgs/s" in p.stdout
    return p.stdout


def test_bench_tlog_quick():
    out = _quick("bench_tlog.py")
    assert "WARNING" not in out  # TlogReader and recv_match yielded the same counts
    rows = re.findall(r"^(TlogReader|recv_match), .* ([\d,]+) *(\d+\.\d+x)?$", out, re.M)
    assert len(rows) == 4, out
    assert {r[0] for r in rows if r[2]} == {"TlogReader"}  # the ratio is on our rows
    assert [r[1] for r in rows] == ["4,000", "4,000", "20,000", "20,000"]


def test_bench_replay_quick():
    out = _quick("bench_replay.py")
    assert "replay: 20,000 messages" in out and "bad frames 0" in out
    assert "ratio vs recv_match of the same types" in out
    assert "ratio vs recv_match of every type" in out and "target (1M messages)" in out
