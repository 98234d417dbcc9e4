"""Shared helpers for the Monte Carlo tests."""

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CASE2 = ROOT / "configs" / "montecarlo" / "case2.toml"


def companion(*args, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "companion", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


def write_toml(path: Path, raw: dict) -> Path:
    """A minimal TOML writer for the flat tables these tests use."""

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    lines = []
    for section, table in raw.items():
        if isinstance(table, list):
            for item in table:
                lines.append(f"[[{section}]]")
                lines += [f"{k} = {val(v)}" for k, v in item.items()]
        else:
            lines.append(f"[{section}]")
            lines += [f"{k} = {val(v)}" for k, v in table.items()]
        lines.append("")
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


@pytest.fixture
def case2_raw() -> dict:
    return tomllib.loads(CASE2.read_text(encoding="utf-8"))


@pytest.fixture
def short_kinematic(tmp_path, case2_raw) -> Path:
    """Case 2 with short engagements (t_f 45..55 s) so a kinematic run takes ~0.2 s."""
    raw = dict(case2_raw)
    raw["montecarlo"] = dict(
        raw["montecarlo"], engagement_time=[45.0, 55.0], leader_x0=[25.0, 40.0]
    )
    return write_toml(tmp_path / "short.toml", raw)
