"""configs/systemd/companion@.service parses and says what configs/systemd/README.md says."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "configs" / "systemd" / "companion@.service"
INSTALLED_PROGRAM = "/opt/companion/venv/bin/companion"


def _sections(text: str) -> dict[str, dict[str, list[str]]]:
    """systemd's unit syntax: [Section], Key=Value (a key may repeat), # and ; comments."""
    out: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = out.setdefault(line[1:-1], {})
            continue
        assert current is not None and "=" in line, f"line {n}: {raw!r}"
        key, value = line.split("=", 1)
        current.setdefault(key.strip(), []).append(value.strip())
    return out


def test_unit_keys() -> None:
    s = _sections(UNIT.read_text(encoding="utf-8"))
    assert set(s) == {"Unit", "Service"}  # no [Install]: it cannot be enabled at boot
    svc = s["Service"]
    one = {k: v[-1] for k, v in svc.items()}
    assert one["User"] == "companion" and one["User"] != "root"
    assert "dialout" in one["SupplementaryGroups"].split()
    assert one["Restart"] == "no"
    assert one["ExecStart"].split() == [INSTALLED_PROGRAM, "run", "/etc/companion/%i.toml",
                                        "--json"]
    assert one["ConfigurationDirectory"] == "companion"  # /etc/companion
    assert one["StateDirectory"] == "companion"  # /var/lib/companion
    assert one["WorkingDirectory"] == "/var/lib/companion"
    assert one["StandardOutput"] == one["StandardError"] == "journal"
    assert one["KillSignal"] == "SIGTERM"
    assert s["Unit"]["ConditionPathExists"] == ["/etc/companion/%i.toml"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd not installed")
def test_systemd_analyze_verify(tmp_path: Path) -> None:
    """systemd's own parser, on an instance of the template. verify also checks that the
    program exists, so the copy points at this interpreter's `companion` script (the same
    program, installed elsewhere); every other line is the unit as shipped."""
    program = Path(sys.executable).parent / "companion"
    if not program.exists():
        pytest.skip(f"{program} not installed")
    text = UNIT.read_text(encoding="utf-8")
    assert text.count(INSTALLED_PROGRAM) == 1
    unit = tmp_path / "companion@sortie.service"
    unit.write_text(text.replace(INSTALLED_PROGRAM, str(program)), encoding="utf-8")
    p = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True,
                       timeout=60, cwd=tmp_path)
    # verify exits 0 even for a key it ignores; any diagnostic about the unit is a failure
    assert p.returncode == 0, p.stderr
    assert unit.name not in p.stderr and "companion@" not in p.stderr, p.stderr
