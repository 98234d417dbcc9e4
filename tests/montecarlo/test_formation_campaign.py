"""Formation campaigns (issue 14): per-pair minimum separation, arrival spread and the fraction
of draws refused for separation, over random formation engagements (configs/formation/v4's V)."""

import json
from dataclasses import replace

import numpy as np
import pytest

from companion.config import ConfigError
from companion.guidance.formation import plan_formation
from companion.offline.formation_cli import simulate_formation, specs_of
from companion.offline.montecarlo.formation import (
    SEPARATION,
    pair_column,
    run_formation_campaign,
    statistics,
)
from companion.offline.montecarlo.settings import RANGE_KEYS, draw, load_campaign, parse_section

from .conftest import ROOT, companion

CONFIG = ROOT / "configs" / "montecarlo" / "formation-v4.toml"


@pytest.fixture(scope="module")
def v4():
    return load_campaign(CONFIG)


def test_formation_campaign_is_identical_for_any_chunk_size(v4):
    cfg, campaign = v4
    one = run_formation_campaign(cfg, campaign, 8, seed=0, model="ideal", chunk_size=8)
    each = run_formation_campaign(cfg, campaign, 8, seed=0, model="ideal", chunk_size=3)
    for name, values in one.arrays.items():
        same = np.array_equal(values, each.arrays[name], equal_nan=values.dtype.kind == "f")
        assert same, name
    for name, values in one.samples.items():
        assert np.array_equal(values, each.samples[name], equal_nan=True), name
    # The leader's draws are the first stream's, as for one follower; the starts their own.
    single = draw(cfg, campaign, 8, seed=0)
    for key in RANGE_KEYS:
        assert np.array_equal(one.samples[key.name], single[key.name], equal_nan=True)
    jitter = campaign.start_jitter
    offsets = np.concatenate([one.samples[f"start_dx_{i}"] for i in range(4)])
    assert jitter > 0 and np.all(np.abs(offsets) <= jitter) and offsets.std() > jitter / 4


def test_statistics_are_those_of_the_formation_planner_and_simulation(v4):
    cfg, campaign = v4
    res = run_formation_campaign(cfg, campaign, 8, seed=0, model="ideal")
    a = res.arrays
    stats = statistics(res)
    refused_sep = np.nonzero(a["refused"] == SEPARATION)[0]
    flown = np.nonzero(a["feasible"])[0]
    assert refused_sep.size >= 1 and flown.size >= 1  # seed 0 has both (checked below)
    assert stats["refused_separation"] == refused_sep.size
    assert stats["refused_separation_fraction"] == refused_sep.size / 8
    json.dumps(stats)

    def direct(i):
        s = res.samples
        base = replace(
            cfg.scenario,
            leader_x0=float(s["leader_x0"][i]),
            leader_y0=float(s["leader_y0"][i]),
            leader_speed=float(s["leader_speed"][i]),
            wind_north=float(s["wind_north"][i]),
            wind_east=float(s["wind_east"][i]),
        )
        t_f = float(s["engagement_time"][i])
        specs = [
            replace(sp, x0=sp.x0 + s[f"start_dx_{j}"][i], y0=sp.y0 + s[f"start_dy_{j}"][i])
            for j, sp in enumerate(specs_of(cfg))
        ]
        return plan_formation(
            replace(base, engagement_time=t_f), specs, replace(cfg.formation, engagement_time=t_f)
        )

    fp = direct(int(refused_sep[0]))
    assert not fp.feasible and len(fp.binding) == 2 and "min_separation" in fp.refusal
    i = int(flown[0])
    fp = direct(i)
    rep = simulate_formation(fp, "ideal", cfg.mavlink.rate_hz).tracks.separation
    for p in rep.pairs:
        assert a[pair_column(p.a, p.b)][i] == p.distance
    # A plan the planner accepted keeps every pair apart in flight (ideal model), one t_f for all.
    assert np.all(a["min_separation"][flown] >= cfg.formation.min_separation)
    assert stats["separation_breached"] == 0
    assert np.all(a["arrival_spread_s"][flown] < 1e-6)


def test_single_follower_keys_are_refused_in_a_formation_campaign(v4):
    cfg, _ = v4
    campaign = parse_section({"lateral_clearance": [20.0, 30.0]})
    with pytest.raises(ConfigError, match="montecarlo.lateral_clearance"):
        run_formation_campaign(cfg, campaign, 2, seed=0, model="ideal")


def test_ready_config_through_the_cli(tmp_path):
    out = tmp_path / "mc"
    r = companion("montecarlo", CONFIG, "--n", "6", "--workers", "1", "--json", "--out", out)
    assert r.returncode == 0, r.stderr
    stats = json.loads(r.stdout)
    assert stats["n"] == 6 and stats["formation"]["followers"] == 4
    assert set(stats["pairs"]) >= {"leader / follower 2", "follower 2 / follower 3"}
    assert 0.0 <= stats["refused_separation_fraction"] <= 1.0
    import pyarrow.parquet as pq

    table = pq.read_table(out / "samples.parquet")
    assert table.num_rows == 6 and "sep_follower2_follower3" in table.column_names
    for name in ("mc_formation_min_separation.png", "summary.json", "samples.csv"):
        assert (out / name).stat().st_size > 0


def test_kinematic_formation_sample_is_flown_through_the_core(v4):
    cfg, campaign = v4
    res = run_formation_campaign(cfg, campaign, 1, seed=1, model="kinematic")
    a = res.arrays
    assert a["feasible"][0] and a["reached"][0]  # seed 1's first draw is a feasible formation
    pair_min = min(a[pair_column(p, q)][0] for p, q in res.pairs)
    assert a["min_separation"][0] == pair_min
    # The kinematic airframe does not fly the planned ideal trajectories exactly.
    assert a["min_separation"][0] != a["planned_min_separation"][0]
    assert 0.0 <= a["arrival_spread_s"][0] < 1.0
