"""Shared helpers for the formation tests (guidance.md section 11)."""

import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs" / "formation"


def companion(*args, timeout=300):
    """The CLI as a user runs it (a subprocess), bounded against a hang."""
    return subprocess.run(
        [sys.executable, "-m", "companion", *map(str, args)], capture_output=True, text=True,
        timeout=timeout, cwd=ROOT,
    )


def raw(name: str) -> dict:
    """A ready formation config as a parsed TOML document, to vary in a test."""
    return tomllib.loads((CONFIGS / name).read_text())
