"""The offline simulator flies the stub's multirotor (issue 13): `follower.model = "multirotor"`.

The multirotor (sitl_stub/models/multirotor.py) is fed the velocity setpoints the `velocity`
output sends ArduCopter GUIDED; it holds them within AC_WPNav's acceleration limit and can slow
down to a hover, which a fixed wing cannot.
"""

import json
import math
import subprocess
import sys
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.config import ConfigError, from_dict
from companion.guidance.plan import make_plan
from companion.offline.airframe import Multirotor, airframe_for
from companion.offline.montecarlo.campaign import vectorised_cover
from companion.offline.simulate import simulate, simulate_kinematic
from sitl_stub.models.multirotor import MultirotorParams

ROOT = Path(__file__).resolve().parents[2]
CASE2 = ROOT / "configs" / "paper" / "case2.toml"
MAX_ACCEL = MultirotorParams().max_accel  # WPNAV_ACCEL default, as the stub's multirotor
# Stated tolerance of the arrival time on Case 2: 0.05 % of t_f = 100 s (the fixed wing's
# target is 0.2 %; the multirotor holds its velocity demand more tightly than the fixed wing
# holds a course, measured 0.0005 %).
ARRIVAL_TOLERANCE_S = 0.05


def _case2(**follower) -> dict:
    raw = tomllib.loads(CASE2.read_text())
    raw["follower"].update(follower)
    return raw


@pytest.fixture(scope="module")
def case2_multirotor():
    cfg = from_dict(_case2(model="multirotor"))
    plan = make_plan(cfg.scenario)
    return plan, simulate_kinematic(plan)


def test_the_key_takes_the_stubs_model_names():
    from companion.guidance.scenario import AIRFRAMES
    from sitl_stub.config import MODELS

    assert set(AIRFRAMES) == set(MODELS)


def test_the_config_key_selects_the_airframe():
    assert from_dict(_case2()).scenario.follower.model == "fixed_wing"  # as before
    f = from_dict(_case2(model="multirotor")).scenario.follower
    assert f.model == "multirotor"
    assert isinstance(airframe_for(f, from_dict({}).scenario.guidance), Multirotor)
    with pytest.raises(ConfigError) as err:
        from_dict(_case2(model="quadplane"))
    assert err.value.key == "follower.model" and "multirotor" in err.value.allowed


def test_case2_multirotor_reaches_formation_at_the_planned_time(case2_multirotor):
    plan, res = case2_multirotor
    assert plan.k == pytest.approx(135.05, abs=0.01)  # the same plan as the fixed wing's
    assert res.airframe == "multirotor" and res.summary()["airframe"] == "multirotor"
    assert res.reached
    assert abs(res.engagement_time_error_s) <= ARRIVAL_TOLERANCE_S


def test_case2_multirotor_keeps_station_after_arrival(case2_multirotor):
    _, res = case2_multirotor
    t = res.trace
    after = t.t > res.engagement_time_actual + 1.0
    assert after.any() and np.max(t.closing_distance[after]) < 0.05


def test_case2_multirotor_stays_within_its_speed_and_acceleration_limits(case2_multirotor):
    plan, res = case2_multirotor
    t = res.trace
    assert np.all(t.speed <= plan.scenario.follower.max_speed + 1e-9)
    # the velocity over each 50 ms sample changes by at most a_max * 50 ms (the model's
    # acceleration limit; in wind the airspeed differs from this ground velocity)
    vx = t.speed * np.sin(np.radians(t.heading_deg))
    vy = t.speed * np.cos(np.radians(t.heading_deg))
    accel = np.hypot(np.diff(vx), np.diff(vy)) / np.diff(t.t)
    assert np.max(accel) <= MAX_ACCEL * (1 + 1e-6)
    assert np.max(accel) > 0.5 * MAX_ACCEL  # the turn-in uses it: the bound is not idle
    # its turn is the course's rate (its yaw only faces the travel): at most a_max / v
    assert res.max_turn_rate_deg_s <= math.degrees(MAX_ACCEL / res.min_speed) * 1.01


def test_fixed_wing_case2_is_unchanged_by_the_key():
    plan = make_plan(from_dict(_case2(model="fixed_wing")).scenario)
    res = simulate_kinematic(plan)
    assert res.airframe == "fixed_wing" and res.reached
    assert abs(res.engagement_time_error_pct) <= 0.2
    assert np.min(res.trace.extra["airspeed"]) >= plan.scenario.follower.stall_speed - 1e-9


def test_a_multirotor_has_no_stall_speed_unless_given():
    assert from_dict(_case2(model="multirotor")).scenario.follower.stall_speed == 8.0  # given
    raw = _case2(model="multirotor")
    del raw["follower"]["stall_speed"]
    assert from_dict(raw).scenario.follower.stall_speed == 0.0
    del raw["follower"]["model"]
    assert from_dict(raw).scenario.follower.stall_speed == 8.0  # the fixed wing's default


def test_a_slot_that_needs_a_near_hover_is_refused_to_the_fixed_wing_and_flown_by_the_multirotor():
    """A 5 m/s leader 10 m ahead: the slot is 15 m behind the follower, which must wait for it
    (slow almost to a stop) and then fly at 5 m/s, below a fixed wing's 8 m/s stall speed."""
    raw = _case2(initial_speed=5.0)
    raw["scenario"].update(leader_speed=5.0, leader_x0=10.0)
    raw["formation"]["engagement_time"] = 120.0
    fixed = make_plan(from_dict(raw).scenario)
    assert not fixed.feasible
    bounds = {b.name: b for b in fixed.k_bounds}
    assert math.isinf(bounds["stall"].lo)  # refused by the stall speed, nothing else
    del raw["follower"]["stall_speed"]
    raw["follower"]["model"] = "multirotor"
    plan = make_plan(from_dict(raw).scenario)
    assert plan.feasible
    res = simulate_kinematic(plan)
    assert res.reached and abs(res.engagement_time_error_s) <= ARRIVAL_TOLERANCE_S
    assert res.min_speed < 1.0  # it nearly hovers while the slot comes to it


def test_lee_law_and_arduplane_output_are_refused_for_a_multirotor():
    plan = make_plan(from_dict(_case2(model="multirotor")).scenario)
    with pytest.raises(ConfigError) as err:
        simulate(plan, model="kinematic", guidance="lee")
    assert err.value.key == "follower.model"
    raw = _case2(model="multirotor")
    raw["mavlink"] = {"output": "arduplane"}
    with pytest.raises(ConfigError) as err:
        from_dict(raw)
    assert err.value.key == "follower.model" and "velocity" in err.value.allowed


def test_a_formation_refuses_the_multirotor_rather_than_fly_a_fixed_wing():
    raw = _case2(model="multirotor")
    raw["formation"] = {"engagement_time": 100.0}  # the clearances are per follower
    raw["followers"] = [{"sysid": 2, "forward_clearance": 25.0, "lateral_clearance": 25.0}]
    with pytest.raises(ConfigError) as err:
        from_dict(raw)
    assert err.value.key == "follower.model"
    raw["follower"]["model"] = "fixed_wing"
    assert from_dict(raw).followers[0].sysid == 2


def test_monte_carlo_flies_a_multirotor_on_the_scalar_path():
    # the vectorised loop is the fixed wing's RK4 over arrays: it hands a multirotor over
    cfg = from_dict(_case2(model="multirotor"))
    assert "multirotor" in vectorised_cover(cfg, "kinematic")
    assert vectorised_cover(from_dict(_case2()), "kinematic") is None
    from companion.offline.montecarlo.scalar import run_one

    s, f = cfg.scenario, cfg.scenario.follower
    nominal = {
        "leader_x0": s.leader_x0, "leader_y0": s.leader_y0, "leader_speed": s.leader_speed,
        "forward_clearance": s.forward_clearance, "lateral_clearance": s.lateral_clearance,
        "engagement_time": s.engagement_time, "initial_heading_deg": f.initial_heading_deg,
        "initial_speed": f.initial_speed, "wind_north": s.wind_north, "wind_east": s.wind_east,
    }
    row = run_one(cfg, {k: np.array([v]) for k, v in nominal.items()}, 0, "kinematic", 20.0)
    assert row["feasible"] and row["reached"]
    assert abs(row["engagement_time_actual"] - 100.0) <= ARRIVAL_TOLERANCE_S


def test_simulate_cli_flies_the_multirotor(tmp_path):
    text = CASE2.read_text().replace("[follower]\n", '[follower]\nmodel = "multirotor"\n')
    path = tmp_path / "case2-multirotor.toml"
    path.write_text(text)
    p = subprocess.run(
        [sys.executable, "-m", "companion", "simulate", str(path), "--model", "kinematic",
         "--json", "--no-sweep"], capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["model"] == "kinematic" and out["airframe"] == "multirotor" and out["reached"]
    assert abs(out["engagement_time_error_s"]) <= ARRIVAL_TOLERANCE_S
    bad = path.with_name("bad.toml")
    bad.write_text(text + '\n[mavlink]\noutput = "arduplane"\n')
    p = subprocess.run(
        [sys.executable, "-m", "companion", "simulate", str(bad), "--model", "kinematic"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )
    assert p.returncode == 2 and "follower.model" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_replace_keeps_the_model():
    # the Monte Carlo draws and the engagement's own copies replace other fields only
    f = from_dict(_case2(model="multirotor")).scenario.follower
    assert replace(f, max_speed=20.0).model == "multirotor"


def test_demo_stub_flies_the_same_airframe():
    # `companion demo` with the same config flies the stub's multirotor (its config parses)
    from companion.service.commands import stub_config_text
    from sitl_stub.config import parse_config

    raw = _case2(model="multirotor")
    del raw["follower"]["stall_speed"]
    stub = parse_config(tomllib.loads(stub_config_text(from_dict(raw), 14550, 14551, 20.0)))
    follower = next(v for v in stub.vehicles if v.role == "follower")
    assert follower.model == "multirotor" and follower.max_speed == 30.0
    stub = parse_config(tomllib.loads(stub_config_text(from_dict(_case2()), 14550, 14551, 20.0)))
    follower = next(v for v in stub.vehicles if v.role == "follower")
    assert follower.model == "fixed_wing" and follower.stall_speed == 8.0
