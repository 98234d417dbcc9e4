"""`--plot DIR`: the files written are exactly the ones counted in "wrote N figures", each
written once, the comparison runs flown once, and no doubled name."""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

import pytest

from companion.cli import main
from companion.figures import report
from companion.offline import analysis

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper"
# a name part repeated: limiting_paths_limiting_paths
DOUBLED = re.compile(r"(?:^|_)([a-z0-9]+(?:_[a-z0-9]+)*)_\1(?:_|$)")


@pytest.fixture
def saved(monkeypatch):
    """Every PNG the report module saves, in order (the real _save still writes it)."""
    paths: list[Path] = []
    original = report._save

    def spy(fig, path):
        paths.append(Path(path))
        return original(fig, path)

    monkeypatch.setattr(report, "_save", spy)
    return paths


@pytest.fixture
def lee_runs(monkeypatch):
    """How often the (real) Lee comparison is flown."""
    calls = []
    original = analysis.lee_comparison

    def counting(*a, **kw):
        calls.append(a)
        return original(*a, **kw)

    monkeypatch.setattr(analysis, "lee_comparison", counting)
    return calls


def wrote(err: str) -> int:
    m = re.search(r"wrote (\d+) figures to ", err)
    assert m, err
    return int(m.group(1))


def check(tmp_path: Path, saved: list[Path], err: str) -> set[str]:
    on_disk = {p.name for p in tmp_path.iterdir()}
    assert not [p for p, n in Counter(saved).items() if n > 1], "a figure written twice"
    assert {p.name for p in saved} == on_disk
    assert wrote(err) == len(on_disk)
    assert not [n for n in on_disk if DOUBLED.search(n.removesuffix(".png"))]
    return on_disk


def test_lee_plot_writes_each_overlay_once_and_counts_it(tmp_path, saved, lee_runs, capsys):
    rc = main(["simulate", str(PAPER / "lee-comparison.toml"), "--guidance", "lee",
               "--plot", str(tmp_path), "--json"])
    assert rc == 0
    names = check(tmp_path, saved, capsys.readouterr().err)
    assert len(lee_runs) == 1
    assert "ideal_limiting_paths.png" in names
    lee = {n for n in names if n.startswith("lee_comparison_")}
    assert "lee_comparison_trajectories.png" in lee and "lee_comparison_obstacles.png" in lee
    assert not [n for n in names if n.startswith("engagement_times_")]


def test_compare_times_plot_counts_the_overlays(tmp_path, saved, capsys):
    rc = main(["simulate", str(PAPER / "case1-60.toml"), "--compare-times", "60,100",
               "--plot", str(tmp_path), "--json"])
    assert rc == 0
    names = check(tmp_path, saved, capsys.readouterr().err)
    overlays = {n for n in names if n.startswith("engagement_times_")}
    assert {"engagement_times_trajectories.png", "engagement_times_speed.png"} <= overlays
    assert {n for n in names if n.startswith("ideal_")}  # the flight's own figures too


def test_plan_plot_names_the_limiting_paths_once(tmp_path, saved, capsys):
    rc = main(["plan", str(PAPER / "case3-one-obstacle.toml"), "--plot", str(tmp_path)])
    assert rc == 0
    names = {p.name for p in tmp_path.iterdir()}
    assert "plan_limiting_paths.png" in names
    assert not [n for n in names if "limiting_paths_limiting_paths" in n]
    assert wrote(capsys.readouterr().err) == len(names)


def test_lee_with_compare_times_is_refused(capsys):
    rc = main(["simulate", str(PAPER / "lee-comparison.toml"), "--guidance", "lee",
               "--compare-times", "60,100"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--compare-times" in err[0] and "--guidance lee" in err[0]
