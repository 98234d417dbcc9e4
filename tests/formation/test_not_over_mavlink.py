"""Until the service flies several followers, `run` and `demo` refuse a formation config
(exit 2 naming the key) instead of silently flying the first follower only."""

import subprocess
import sys
from pathlib import Path

import pytest

V4 = Path(__file__).resolve().parents[2] / "configs" / "formation" / "v4.toml"


@pytest.mark.parametrize("command", ["run", "demo"])
def test_formation_configs_are_refused_over_mavlink(command, tmp_path):
    args = [sys.executable, "-m", "companion", command, str(V4)]
    if command == "demo":
        args += ["--out", str(tmp_path / "out")]
    p = subprocess.run(args, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "followers" in lines[0], p.stderr
