"""companion.figures.report: every figure function writes valid PNGs with the expected content.

Small plans and flights via make_plan + simulate (the ideal model is instant; one kinematic
run and one Lee run are shared by the module's fixtures).
"""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
from PIL import Image

from companion.figures import report
from companion.guidance.obstacles import Obstacle
from companion.guidance.plan import make_plan
from companion.guidance.scenario import FollowerLimits, Scenario
from companion.offline.simulate import simulate

W, H = round(report.SIZE[0] * report.DPI), round(report.SIZE[1] * report.DPI)
CASE2 = Scenario(
    engagement_time=100.0, follower=FollowerLimits(initial_heading_deg=20.0, initial_speed=10.0),
    wind_north=1.0, wind_east=2.0,
)
THREE = (Obstacle(125.0, 85.0, 8.0), Obstacle(200.0, 55.0, 10.0), Obstacle(400.0, 35.0, 15.0))


def assert_png(path: Path, size: tuple[int, int] | None = None) -> tuple[int, int]:
    assert path.is_file() and path.stat().st_size > 5000, path
    with Image.open(path) as im:
        assert im.format == "PNG"
        im.verify()
    with Image.open(path) as im:
        if size is not None:
            assert im.size == size, (path.name, im.size)
        # Not a blank canvas: a figure has many distinct colours.
        assert len(im.convert("RGB").getcolors(maxcolors=1 << 20) or []) > 20
        return im.size


@pytest.fixture(scope="module")
def ideal():
    plan = make_plan(Scenario(engagement_time=60.0))
    return plan, simulate(plan, "ideal")


@pytest.fixture(scope="module")
def kinematic():
    plan = make_plan(CASE2)
    return plan, simulate(plan, "kinematic")


@pytest.fixture(scope="module")
def three_obstacles():
    return make_plan(replace(CASE2, engagement_time=50.0, obstacles=THREE))


@pytest.fixture
def no_pyplot_figures():
    """The module must never register figures with pyplot (no leaks, no windows)."""
    import matplotlib.pyplot as plt

    before = set(plt.get_fignums())
    yield
    assert set(plt.get_fignums()) == before


def _trajectory_axes(monkeypatch, call):
    """Run `call` and return the axes of the first figure saved (the trajectories)."""
    saved = []
    original = report._save

    def spy(fig, path):
        if not saved:
            ax = fig.axes[0]
            saved.append({
                "labels": [ln.get_label() for ln in ax.get_lines()],
                "patches": len(ax.patches),
                "legend": [t.get_text() for t in ax.get_legend().get_texts()]
                if ax.get_legend() else [],
                "title": fig.get_suptitle(),
            })
        return original(fig, path)

    monkeypatch.setattr(report, "_save", spy)
    result = call()
    return result, saved[0]


# ------------------------------------------------------------------------------ flights


def test_flight_figures_ideal(tmp_path, ideal, monkeypatch, no_pyplot_figures):
    plan, result = ideal
    paths, traj = _trajectory_axes(
        monkeypatch, lambda: report.write_flight_figures(tmp_path / "out", plan, result, "case1")
    )
    names = [p.name for p in paths]
    assert names == [f"case1_{w}.png" for w in (
        "trajectories", "heading", "speed", "vfx_vs_error", "curvature", "acceleration",
        "closing_distance")]
    for p in paths:
        assert p.parent == tmp_path / "out"
        assert_png(p, (W, H) if p.name != "case1_acceleration.png" else None)
    assert sorted(x.name for x in (tmp_path / "out").iterdir()) == sorted(names)
    # leader, follower, planned path, track line, two start markers, leader at arrival, slot
    assert {"leader", "follower", "planned path y(x) [1]", "slot at arrival"} <= set(
        traj["labels"])
    assert any(lbl.startswith("track line") for lbl in traj["labels"])
    assert len(traj["labels"]) == 8
    assert traj["patches"] == 0  # no obstacles
    assert traj["title"].startswith("case1")


def test_flight_figures_kinematic_adds_case2_figures(tmp_path, kinematic, no_pyplot_figures):
    plan, result = kinematic
    paths = report.write_flight_figures(tmp_path, plan, result, "case2")
    names = [p.name for p in paths]
    assert names[-3:] == ["case2_airspeed.png", "case2_groundspeed.png", "case2_course.png"]
    assert len(names) == 10 and len(set(names)) == 10
    for p in paths:
        assert_png(p)


def test_flight_figures_with_obstacles_draw_circles_squares_and_zoom(
    tmp_path, three_obstacles, monkeypatch
):
    plan = three_obstacles
    result = simulate(plan, "ideal")
    paths, traj = _trajectory_axes(
        monkeypatch, lambda: report.write_flight_figures(tmp_path, plan, result, "case3")
    )
    assert traj["patches"] == 2 * len(THREE)  # a circle and a bounding square each
    assert "obstacle" in traj["legend"] and "bounding square" in traj["legend"]
    assert paths[1].name == "case3_obstacles.png"
    assert_png(paths[1])


def test_flight_figures_when_slot_not_reached(tmp_path, ideal):
    """A result that never arrives still plots (the slot is drawn at the desired t_f)."""
    plan, result = ideal
    missed = replace(result, reached=False, engagement_time_actual=None)
    paths = report.write_flight_figures(tmp_path, plan, missed, "miss")
    assert len(paths) == 7 and all(p.is_file() for p in paths)


# -------------------------------------------------------------------------- comparisons


def test_comparison_case1(tmp_path, monkeypatch, no_pyplot_figures):
    runs = []
    for t_f in (60.0, 100.0, 150.0):
        plan = make_plan(Scenario(engagement_time=t_f))
        runs.append((f"t_f = {t_f:g} s", plan, simulate(plan, "ideal")))
    paths, traj = _trajectory_axes(
        monkeypatch, lambda: report.write_comparison_figure(tmp_path, runs[0][1], runs, "case1")
    )
    assert [p.name for p in paths] == [f"case1_{w}.png" for w in (
        "trajectories", "curvature", "speed", "heading", "turn_rate")]
    for p in paths:
        assert_png(p)
    run_lines = [lbl for lbl in traj["labels"] if lbl.startswith("t_f = ")]
    assert len(run_lines) == 3 and all("arrived" in lbl for lbl in run_lines)
    assert traj["labels"].count("leader") == 1


def test_comparison_lee_with_obstacle(tmp_path, monkeypatch):
    s = Scenario(engagement_time="min", obstacles=(Obstacle(200.0, 50.0, 20.0),))
    base = make_plan(s)
    lim = base.obstacle_limits[0]
    runs = []
    for side, k in (("k_l", lim.k_l), ("k_u", lim.k_u)):
        plan = make_plan(replace(s, guidance=replace(s.guidance, k=k)))
        runs.append((f"proposed {side}", plan, simulate(plan, "ideal")))
    runs.append(("Lee et al.", base, simulate(base, "kinematic", guidance="lee")))
    paths, traj = _trajectory_axes(
        monkeypatch, lambda: report.write_comparison_figure(tmp_path, base, runs, "lee")
    )
    assert [p.name for p in paths][:2] == ["lee_trajectories.png", "lee_obstacles.png"]
    assert len(paths) == 6
    for p in paths:
        assert_png(p)
    assert traj["patches"] == 2
    assert any(lbl.startswith("Lee et al.") for lbl in traj["labels"])


# ----------------------------------------------------------------------- limiting paths


def test_limiting_paths_three_obstacles(tmp_path, three_obstacles, monkeypatch):
    plan = three_obstacles
    path, traj = _trajectory_axes(
        monkeypatch, lambda: report.write_limiting_paths_figure(tmp_path / "lp", plan, "case3")
    )
    assert path == tmp_path / "lp" / "case3_limiting_paths.png"
    assert_png(path)
    # O1 lies beyond the track line (no hindrance); O2 and O3 give k_l and k_u, square and exact.
    hindering = [lim for lim in plan.obstacle_limits_square if lim.hindrance]
    assert len(hindering) == 2
    for lim in hindering:
        assert f"k_l = {lim.k_l:.2f} m (square)" in " ".join(traj["labels"])
        assert f"k_u = {lim.k_u:.2f} m (square)" in " ".join(traj["labels"])
    square = [lbl for lbl in traj["labels"] if lbl.endswith("(square)")]
    exact = [lbl for lbl in traj["labels"] if lbl.endswith("(exact)")]
    assert len(square) == 4 and len(exact) == 4
    assert traj["patches"] == 6
    assert "limiting paths" in traj["title"]


def test_limiting_paths_mirrored_geometry(tmp_path, monkeypatch):
    """Leader on the follower's right (y_f < 0): paths and obstacles are drawn un-mirrored."""
    s = Scenario(leader_y0=-100.0, lateral_clearance=-25.0, engagement_time="min",
                 obstacles=(Obstacle(200.0, -55.0, 10.0),))
    plan = make_plan(s)
    assert plan.y_final < 0.0
    captured = {}
    original = report._save

    def spy(fig, path):
        ax = fig.axes[0]
        ys = [y for ln in ax.get_lines() if ln.get_label().endswith("(square)")
              for y in ln.get_ydata()]
        captured["ys"] = ys
        return original(fig, path)

    monkeypatch.setattr(report, "_save", spy)
    assert_png(report.write_limiting_paths_figure(tmp_path, plan, "mirror"))
    assert captured["ys"] and max(captured["ys"]) <= 1e-9 and min(captured["ys"]) < -10.0


def test_limiting_paths_without_obstacles(tmp_path):
    plan = make_plan(Scenario(engagement_time=60.0))
    assert_png(report.write_limiting_paths_figure(tmp_path, plan, "none"))


# -------------------------------------------------------------------------------- sweep


def test_sweep_figure_marks_unreached(tmp_path, monkeypatch):
    ks = [60.0, 80.0, 100.0, 135.0, 200.0]
    errs = [None, 0.56, 0.34, 0.18, math.inf]
    seen = {}
    original = report._save

    def spy(fig, path):
        ax = fig.axes[0]
        seen.update({ln.get_label(): ln for ln in ax.get_lines()})
        return original(fig, path)

    monkeypatch.setattr(report, "_save", spy)
    path = report.write_sweep_figure(tmp_path, ks, errs, "case2")
    assert path.name == "case2_sweep.png"
    assert_png(path, (W, H))
    assert list(seen["slot not reached"].get_xdata()) == [60.0, 200.0]
    with pytest.raises(ValueError):
        report.write_sweep_figure(tmp_path, ks, errs[:-1], "bad")


# -------------------------------------------------------------------------- feasibility


def test_feasibility_figures(tmp_path, no_pyplot_figures):
    curves = {
        "r": [1.0, 2.0, 5.0, 10.0],
        "x_l0_max": [277.0, 191.0, 105.0, 65.0],
        "follower_max_speed": [39.4, 29.6, 23.7, 21.7],
        "x_l0_min_vs_r": [24.5, None, 23.6, math.inf],
        "v_stall": [4.0, 8.0, 12.0],
        "x_l0_min_vs_v_stall": [24.0, 24.2, 24.4],
        "params": {"y_final": 75.0, "forward_clearance": 25.0, "k": 57.3},
    }
    paths = report.write_feasibility_figures(tmp_path / "feas", curves)
    assert [p.name for p in paths] == ["fig7_leader_x0_max.png", "fig8_leader_x0_min.png"]
    for p in paths:
        w, h = assert_png(p)
        assert w > h  # two panels side by side


def test_feasibility_figures_tolerate_missing_curves(tmp_path):
    paths = report.write_feasibility_figures(tmp_path, {"r": [1.0, 2.0], "x_l0_max": [5.0, 4.0]})
    assert len(paths) == 2 and all(p.is_file() for p in paths)


# -------------------------------------------------------------------------------- import


def test_import_does_not_load_matplotlib():
    """`companion plan` must not pay for matplotlib: importing report must not import it."""
    code = (
        "import sys, companion.figures.report, companion.guidance.plan; "
        "print('matplotlib' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
