"""The documentation beside the code stays true to it: every option of every command is in
companion/README.md, and the method's README cites the paper's equations it explains."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from companion.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "companion" / "README.md"
METHOD = ROOT / "companion" / "guidance" / "README.md"
COMMANDS = ("plan", "simulate", "run", "demo", "replay", "montecarlo")


def options(command: str) -> set[str]:
    parser = build_parser([command])
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {o for a in sub.choices[command]._actions for o in a.option_strings
            if o.startswith("--") and o != "--help"}


@pytest.mark.parametrize("command", COMMANDS)
def test_every_option_is_in_the_interface_reference(command):
    text = REFERENCE.read_text()
    assert f"companion {command} " in text
    missing = sorted(o for o in options(command) if f"`{o}" not in text)
    assert not missing, f"{command}: {missing} not in {REFERENCE.name}"


def test_reference_names_every_exit_code_and_links_what_exists():
    text = REFERENCE.read_text()
    for code in ("| 0 |", "| 1 |", "| 2 |", "| 3 |"):
        assert code in text
    for link in re.findall(r"\]\(([^)#]+)\)", text):
        assert (REFERENCE.parent / link).is_file(), link


def test_method_readme_cites_the_equations_and_the_extensions():
    text = METHOD.read_text()
    for eq in ("[1]", "[7]", "[13]", "[18]", "[19]", "[21]", "[23]", "[32]", "[33]", "[34]",
               "[38]", "[50]", "[52]", "[54]", "[59]"):
        assert eq in text, eq
    assert "replan = true" in text and "reanchored_k" in text  # section 10, re-anchoring
    assert '"square"' in text and '"exact"' in text  # both obstacle tests
    for module in re.findall(r"`(\w+)\.py`", text):
        assert (METHOD.parent / f"{module}.py").is_file() or module in ("engagement", "simulate",
                                                                        "fixed_wing"), module
