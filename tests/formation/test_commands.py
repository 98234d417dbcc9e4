"""`companion plan` / `simulate` on the ready formation configs, run as a user would."""

import json
from dataclasses import replace

import pytest

from companion.config import load
from companion.guidance.formation import plan_formation
from companion.offline.formation_cli import formation_tracks, simulate_formation, specs_of

from .conftest import CONFIGS, ROOT, companion

PLAN_KEYS = {
    "y_final", "k", "k_min", "k_min_heading", "k_min_curvature", "engagement_time",
    "engagement_time_min", "feasible_k", "feasible_engagement_time", "kv_min",
    "initial_heading_deg", "max_curvature", "leader_x0_min", "leader_x0_max", "warnings",
}
SIM_KEYS = {
    "model", "k", "engagement_time", "reached", "engagement_time_actual",
    "engagement_time_error_s", "engagement_time_error_pct", "terminal_distance", "max_curvature",
    "max_turn_rate_deg_s", "min_speed", "max_speed", "min_obstacle_clearance",
}
FORMATION_KEYS = {
    "feasible_engagement_time", "separation_feasible", "min_separation", "arrival_spread_s",
}


def _json(p):
    assert p.stdout.count("\n") == 1, p.stdout  # exactly one JSON object
    return json.loads(p.stdout)


def test_plan_v4_json_keeps_the_one_follower_keys_and_adds_followers_and_formation():
    p = companion("plan", CONFIGS / "v4.toml", "--json")
    assert p.returncode == 0, p.stderr
    out = _json(p)
    assert PLAN_KEYS <= out.keys()
    assert [f["sysid"] for f in out["followers"]] == [2, 3, 4, 5]
    assert all(PLAN_KEYS <= f.keys() for f in out["followers"])
    case2 = _json(companion("plan", ROOT / "configs/paper/case2.toml", "--json"))
    assert out["k"] == case2["k"]  # the first follower is the paper's Case 2 one
    fm = out["formation"]
    assert FORMATION_KEYS <= fm.keys()
    assert fm["feasible"] and fm["engagement_time"] == 100.0
    assert fm["feasible_engagement_time"][0][1] is None
    assert fm["min_separation"]["distance"] >= 15.0
    assert {"distance", "pair", "time"} <= fm["min_separation"].keys()
    assert fm["arrival_spread_s"] == 0.0


def test_crossing_is_refused_naming_the_pair_exit_3():
    p = companion("plan", CONFIGS / "crossing.toml", "--json")
    assert p.returncode == 3
    out = _json(p)
    fm = out["formation"]
    assert not out["feasible"] and not fm["feasible"]
    assert fm["binding"] == ["follower 2", "follower 4"]
    assert fm["min_separation"]["pair"] == ["follower 2", "follower 4"]
    assert fm["min_separation"]["distance"] < 15.0
    line = p.stderr.strip().splitlines()[-1]
    assert "follower 2 and follower 4 come within" in line and " at t = " in line and "near (" in line
    assert companion("simulate", CONFIGS / "crossing.toml").returncode == 3


def test_auto_assignment_solves_the_crossing():
    p = companion("plan", CONFIGS / "crossing-auto.toml", "--json")
    assert p.returncode == 0, p.stderr
    fm = _json(p)["formation"]
    slots = {a["sysid"]: (a["forward_clearance"], a["lateral_clearance"]) for a in fm["assignment"]}
    assert slots[2] == (25.0, 25.0) and slots[4] == (25.0, -25.0)
    assert fm["min_separation"]["distance"] >= 15.0


@pytest.mark.parametrize("model,bound_pct", [("ideal", 1e-6), ("kinematic", 0.5)])
def test_v4_simulated_arrives_together_and_separated(model, bound_pct):
    p = companion("simulate", CONFIGS / "v4.toml", "--model", model, "--json")
    assert p.returncode == 0, p.stderr
    out = _json(p)
    assert SIM_KEYS <= out.keys() and out["model"] == model
    assert len(out["followers"]) == 4
    for f in out["followers"]:
        assert SIM_KEYS <= f.keys()
        assert f["reached"], f
        assert abs(f["engagement_time_error_pct"]) <= bound_pct, f
    fm = out["formation"]
    assert fm["min_separation"]["source"] == "measured"
    assert fm["min_separation"]["distance"] >= 15.0
    assert fm["arrival_spread_s"] <= 0.01


def test_obstacle_formation_flies_clear_of_it_at_the_shared_time(tmp_path):
    p = companion(
        "simulate", CONFIGS / "obstacle.toml", "--model", "kinematic", "--json", "--plot", tmp_path
    )
    assert p.returncode == 0, p.stderr
    out = _json(p)
    assert out["formation"]["feasible_engagement_time"] == [
        [pytest.approx(63.062, abs=1e-3), pytest.approx(69.699, abs=1e-3)],
        [pytest.approx(169.995, abs=1e-3), None],
    ]
    for f in out["followers"]:
        assert f["reached"] and abs(f["engagement_time_error_pct"]) <= 1.0
        assert f["min_obstacle_clearance"] > 0.0
    assert out["formation"]["min_separation"]["distance"] >= 15.0
    for name in ("formation_tracks", "formation_separation", "formation_closing"):
        data = (tmp_path / f"{name}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_plan_plot_draws_the_planned_formation(tmp_path):
    p = companion("plan", CONFIGS / "v4.toml", "--plot", tmp_path)
    assert p.returncode == 0, p.stderr
    assert sorted(f.name for f in tmp_path.iterdir()) == [
        "formation_closing.png", "formation_separation.png", "formation_tracks.png",
    ]


def test_forced_crossing_flight_shows_the_closest_approach_below_min_separation():
    """With the check off (test-only override) the crossing is flown, and the separation
    measured on the simulated tracks finds the pair the planner would have refused."""
    cfg = load(CONFIGS / "crossing.toml")
    forced = plan_formation(
        cfg.scenario, specs_of(cfg), replace(cfg.formation, check_separation=False)
    )
    assert forced.feasible
    sim = simulate_formation(forced, model="kinematic")
    c = sim.tracks.separation.closest
    assert c.pair == ("follower 2", "follower 4")
    assert c.distance < cfg.formation.min_separation
    assert sim.tracks.separation.breaches[0].first_breach is not None
    # and the planned ideal tracks put it at nearly the same instant
    planned = formation_tracks(forced).separation.closest
    assert planned.pair == c.pair and abs(planned.time - c.time) < 2.0


def test_formation_rejects_lee_guidance_exit_2():
    p = companion("simulate", CONFIGS / "v4.toml", "--guidance", "lee")
    assert p.returncode == 2 and "--guidance" in p.stderr


@pytest.mark.parametrize("t_f", ["100", "min"])
def test_eight_followers_plan_feasible_fixed_and_auto(t_f, tmp_path):
    text = (CONFIGS / "v8.toml").read_text()
    for assign in ("fixed", "auto"):
        path = tmp_path / f"v8-{assign}.toml"
        path.write_text(text.replace('assign = "fixed"', f'assign = "{assign}"'))
        p = companion("plan", path, "--engagement-time", t_f, "--json")
        assert p.returncode == 0, p.stderr
        out = _json(p)
        assert len(out["followers"]) == 8
        fm = out["formation"]
        assert fm["min_separation"]["distance"] >= 15.0
        assert [a["slot"] for a in fm["assignment"]] == list(range(8))  # the V is already best


def test_refused_crossing_is_still_drawn_at_the_refused_time(tmp_path):
    p = companion("plan", CONFIGS / "crossing.toml", "--plot", tmp_path)
    assert p.returncode == 3
    assert (tmp_path / "formation_separation.png").stat().st_size > 10_000
    cfg = load(CONFIGS / "crossing.toml")
    refused = plan_formation(cfg.scenario, specs_of(cfg), cfg.formation)
    tracks = formation_tracks(refused)  # what the figure draws
    assert tracks.engagement_time == 100.0
    assert tracks.separation.closest.pair == ("follower 2", "follower 4")
    assert tracks.separation.distance < 1.0
