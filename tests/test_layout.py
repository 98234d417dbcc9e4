"""The README's Layout section is the tree, and the imports follow its arrows.

A newcomer reads the layout to learn where the live service ends and the offline tools begin;
a listing that drifts from the tree, or an import against the flow (the pure core reaching
into the service, say), would teach the wrong architecture."""

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PKG = REPO / "companion"
# Packages the README lists module by module; the others are listed as a folder.
LISTED_BY_MODULE = ("", "core", "service", "offline", "figures")
# What each package may import from companion (besides itself): the one-way flow
# link -> telemetry -> engagement -> setpoint -> link, with the tools around it.
ALLOWED = {
    "guidance": set(),
    "link": set(),
    "core": {"guidance", "link", "geo"},
    "service": {"core", "guidance", "link", "geo", "config", "figures"},
    "offline": {"core", "guidance", "link", "geo", "config", "figures", "cli"},
    "figures": {"guidance", "offline"},
    "testing": {"link"},
}


def _layout_entries() -> set[str]:
    text = (REPO / "README.md").read_text()
    block = re.search(r"## Layout\n.*?```\n(.*?)```", text, re.S)
    assert block, "README.md has no Layout code block"
    entries, stack = set(), []
    for line in block.group(1).splitlines():
        m = re.match(r"( *)(\S+)", line)
        if not m or not re.fullmatch(r"[\w.]+/|[\w.]+\.py", m.group(2)):
            continue  # a continuation line of a description
        depth = len(m.group(1)) // 2
        stack[depth:] = [m.group(2)]
        entries.add("".join(stack))
    return entries


def test_every_listed_path_exists():
    missing = sorted(e for e in _layout_entries() if not (REPO / e).exists())
    assert not missing, f"README Layout lists paths that are not in the tree: {missing}"


def test_every_module_and_package_is_listed():
    entries = _layout_entries()
    unlisted = []
    for sub in LISTED_BY_MODULE:
        d = PKG / sub if sub else PKG
        for p in sorted(d.iterdir()):
            rel = p.relative_to(REPO).as_posix()
            if p.is_dir() and (p / "__init__.py").exists() and rel + "/" not in entries:
                unlisted.append(rel + "/")
            elif p.suffix == ".py" and p.stem not in ("__init__", "__main__") and rel not in entries:
                unlisted.append(rel)
    assert not unlisted, f"modules or packages missing from README's Layout: {unlisted}"


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_imports_follow_the_flow(package):
    wrong = []
    for path in sorted((PKG / package).rglob("*.py")):
        for name in _imports(path):
            parts = name.split(".")
            if parts[0] != "companion" or len(parts) < 2 or parts[1] == package:
                continue
            if parts[1] not in ALLOWED[package]:
                wrong.append(f"{path.relative_to(REPO)} imports {name}")
    assert not wrong, f"imports against the layout's flow: {wrong}"


def test_pymavlink_only_at_the_link_edge():
    outside = sorted(
        str(p.relative_to(REPO)) for p in PKG.rglob("*.py")
        if p.parent.name not in ("link", "testing")
        and any(n.split(".")[0] == "pymavlink" for n in _imports(p))
    )
    assert not outside, f"pymavlink imported outside companion/link and companion/testing: {outside}"


def test_the_listing_would_catch_a_missing_module(tmp_path, monkeypatch):
    """The check itself can fail: an entry the tree lacks is reported."""
    readme = tmp_path / "README.md"
    readme.write_text("## Layout\n\n```\ncompanion/\n  nowhere.py  gone\n```\n")
    monkeypatch.setattr(f"{__name__}.REPO", tmp_path)
    assert "companion/nowhere.py" in _layout_entries()
    with pytest.raises(AssertionError, match="nowhere.py"):
        test_every_listed_path_exists()
