"""setpoint_digest.py runs, and the engagement core is deterministic: two runs of the same
flight give the same digest of every output (what the bit-identity check of a speed-up rests
on), and a changed reference is reported as different."""

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parent / "setpoint_digest.py"


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_digest_is_reproducible_and_a_difference_shows(tmp_path):
    ref = tmp_path / "ref.json"
    first = run("--out", str(ref))
    assert first.returncode == 0, first.stdout + first.stderr
    (name, (digest, setpoints)), = json.loads(ref.read_text()).items()
    assert setpoints > 100 and len(digest) == 64
    again = run("--compare", str(ref))
    assert again.returncode == 0 and "IDENTICAL" in again.stdout, again.stdout + again.stderr
    ref.write_text(json.dumps({name: ["0" * 64, setpoints]}))
    changed = run("--compare", str(ref))
    assert changed.returncode == 1 and f"DIFFERENT: {name}" in changed.stdout
