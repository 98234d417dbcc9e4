"""Manoeuvring-leader campaigns (issues 12 and 14): a random leader turn as a campaign range,
flown through the scalar kinematic path (the engagement core and its manoeuvre re-plan), said
so, per sample, deterministic for any chunk size."""

import json
import math

import numpy as np
import pytest

from companion.config import ConfigError, from_dict
from companion.guidance.plan import make_plan
from companion.offline.montecarlo.campaign import run_campaign, run_chunk, statistics
from companion.offline.montecarlo.settings import (
    RANGE_KEYS,
    draw,
    draw_chunks,
    load_campaign,
    parse_section,
    sample_scenario,
)
from companion.offline.simulate import simulate_kinematic

from .conftest import ROOT, companion

TURN = {
    "leader_turn_time": [8.0, 25.0],
    "leader_turn_deg": [-90.0, 90.0],
    "leader_turn_rate_deg_s": [3.0, 6.0],
}


def _short(case2_raw, **mc):
    """Case 2 with 45-55 s engagements (a scalar kinematic flight ~0.2 s of CPU)."""
    raw = {k: dict(v) for k, v in case2_raw.items()}
    base = dict(raw.pop("montecarlo"), engagement_time=[45.0, 55.0], leader_x0=[25.0, 40.0])
    return from_dict(raw), parse_section(dict(base, **mc))


def test_turn_draws_leave_every_earlier_draw_unchanged_and_split_into_any_chunks(case2_raw):
    cfg, straight = _short(case2_raw)
    _, turning = _short(case2_raw, **TURN)
    a, b = draw(cfg, straight, 60, seed=5), draw(cfg, turning, 60, seed=5)
    for key in RANGE_KEYS:  # the seed means what it meant before the turn keys existed
        assert np.array_equal(a[key.name], b[key.name], equal_nan=True), key.name
    assert np.isnan(a["leader_turn_time"]).all() and (a["leader_turn_deg"] == 0.0).all()
    lo, hi = TURN["leader_turn_deg"]
    assert ((b["leader_turn_deg"] >= lo) & (b["leader_turn_deg"] <= hi)).all()
    parts = list(draw_chunks(cfg, turning, 60, seed=5, size=7))
    for key, whole in b.items():
        assert np.array_equal(np.concatenate([p[key] for _, p in parts]), whole), key
    s = sample_scenario(cfg, b, 3)
    (turn,) = s.leader_turns
    assert (turn.time, turn.course_change_deg) == (b["leader_turn_time"][3], b["leader_turn_deg"][3])
    assert s.leader_turn_rate_deg_s == b["leader_turn_rate_deg_s"][3]


def test_turn_campaign_flies_the_core_per_sample_identically_for_any_chunk_size(case2_raw):
    cfg, campaign = _short(case2_raw, **TURN)
    n = 3
    one = run_campaign(cfg, campaign, n, seed=2, model="kinematic", workers=1, chunk_size=n)
    each = run_campaign(cfg, campaign, n, seed=2, model="kinematic", workers=1, chunk_size=2)
    assert one.scalar_samples == each.scalar_samples == n  # every sample turns: scalar path
    for name, values in one.arrays.items():
        assert np.array_equal(values, each.arrays[name], equal_nan=values.dtype.kind == "f"), name
    # Sample 0 flown directly by the engagement core: the campaign's row is that flight.
    s = sample_scenario(cfg, one.samples, 0)
    res = simulate_kinematic(make_plan(s), rate_hz=cfg.mavlink.rate_hz)
    slip = res.core["arrival_slip_s"]
    assert one.arrays["arrival_slip_s"][0] == slip
    assert one.arrays["engagement_time_actual"][0] == res.engagement_time_actual
    stats = statistics(one)
    assert stats["scalar_reason"] == "a turning leader (montecarlo.leader_turn_deg)"
    turn = stats["leader_turn"]
    slipped = one.arrays["feasible"] & (one.arrays["arrival_slip_s"] > 0.0)
    assert turn["slipped"] == int(slipped.sum())
    assert turn["slip_fraction"] == pytest.approx(slipped.sum() / one.arrays["feasible"].sum())
    # e_t against the reported instant is the arrival error less the slip the core reported.
    err = one.arrays["engagement_time_error_s"] - one.arrays["arrival_slip_s"]
    assert np.array_equal(one.arrays["arrival_error_reported_s"], err, equal_nan=True)
    json.dumps(stats)  # one JSON object


def test_a_sample_without_a_turn_stays_vectorised_in_a_turn_campaign(case2_raw):
    cfg, campaign = _short(case2_raw, **TURN)
    part = draw(cfg, campaign, 2, seed=9)
    part["leader_turn_deg"][0] = 0.0  # this one flies straight
    out = run_chunk(cfg, campaign, "kinematic", cfg.mavlink.rate_hz, part)
    assert out["scalar"].tolist() == [False, True]
    assert out["arrival_slip_s"][0] == 0.0 and math.isfinite(out["engagement_time_actual"][0])


def test_the_ideal_model_refuses_a_turning_leader(case2_raw):
    cfg, campaign = _short(case2_raw, **TURN)
    with pytest.raises(ConfigError, match="montecarlo.leader_turn_deg.*--model kinematic"):
        run_campaign(cfg, campaign, 3, seed=0, model="ideal")


def test_a_turn_needs_both_its_time_and_its_angle():
    with pytest.raises(ConfigError, match="montecarlo.leader_turn_time"):
        parse_section({"leader_turn_deg": [-30.0, 30.0]})
    with pytest.raises(ConfigError, match="montecarlo.leader_turn_deg"):
        parse_section({"leader_turn_time": 40.0})


def test_ready_config_through_the_cli(tmp_path):
    path = ROOT / "configs" / "montecarlo" / "leader-turn.toml"
    cfg, campaign = load_campaign(path)
    assert campaign.model == "kinematic" and campaign.ranges["leader_turn_deg"] is not None
    r = companion("montecarlo", path, "--n", "2", "--workers", "1", "--json", timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["scalar_samples"] == 2 and "leader_turn" in out
    assert "turning leader" in r.stderr and "scalar path" in r.stderr
    bad = companion("montecarlo", path, "--n", "2", "--model", "ideal")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    assert "leader_turn_deg" in bad.stderr


def test_a_config_whose_leader_turns_sends_the_whole_campaign_to_the_scalar_path(case2_raw):
    from companion.offline.montecarlo.campaign import vectorised_cover

    raw = {k: dict(v) for k, v in case2_raw.items() if k != "montecarlo"}
    raw["leader"] = {"turns": [{"time": 40.0, "course_change_deg": 45.0}], "turn_rate_deg_s": 3.0}
    assert vectorised_cover(from_dict(raw), "kinematic") == "a turning leader ([leader] turns)"
    raw.pop("leader")
    assert vectorised_cover(from_dict(raw), "kinematic") is None
