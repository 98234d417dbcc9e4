"""`companion montecarlo` as a user runs it: JSON keys, exit codes, files written."""

import json

import pytest

from .conftest import CASE2, companion, write_toml

TOP_KEYS = {
    "model",
    "n",
    "seed",
    "config",
    "feasible",
    "reached",
    "failed",
    "failures",
    "infeasible_by",
    "limits",
    "engagement_time_error_pct",
    "terminal_error",
    "max_turn_rate_deg_s",
    "stall_margin",
    "statistics",
    "sampled_ranges",
    "timing",
}
STAT_KEYS = {"count", "mean", "std", "min", "p5", "p25", "p50", "p75", "p95", "max", "max_abs"}


def test_json_keys_and_one_object():
    p = companion("montecarlo", CASE2, "--n", "2000", "--seed", "1", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)  # exactly one JSON document on stdout
    assert TOP_KEYS <= out.keys()
    assert out["n"] == 2000 and out["model"] == "ideal" and out["seed"] == 1
    assert set(out["failures"]) == {"infeasible", "not_reached", "stall", "turn_rate"}
    for name in (
        "engagement_time_error_pct",
        "terminal_error",
        "max_turn_rate_deg_s",
        "stall_margin",
    ):
        assert STAT_KEYS <= out[name].keys()
    # Case 2's ranges start the leader behind x_l0,min: some plans are refused for stall.
    assert out["failures"]["infeasible"] == out["infeasible_by"].get("stall", 0) > 0
    assert out["reached"] == out["feasible"] > 0
    assert out["engagement_time_error_pct"]["max_abs"] < 1e-6  # the ideal model is exact
    assert "\r" not in p.stderr  # no progress bar with --json


def test_text_output_and_defaults_from_the_config():
    p = companion("montecarlo", CASE2, "--n", "300")
    assert p.returncode == 0, p.stderr
    assert "ideal model, N = 300, seed 0" in p.stdout
    assert "engagement_time_error_pct" in p.stdout


@pytest.mark.parametrize(
    ("key", "value", "needle"),
    [
        ("leader_x0", [60.0, 10.0], "montecarlo.leader_x0"),
        ("leader_speed", [0.0, 12.0], "montecarlo.leader_speed"),
        ("wind_speed", "strong", "montecarlo.wind_speed"),
        ("model", "dynamic", "montecarlo.model"),
        ("samples", 0, "montecarlo.samples"),
        ("leader_xo", 1.0, "montecarlo.leader_xo"),
        ("initial_speed", [9.0, 40.0], "montecarlo.initial_speed"),
    ],
)
def test_invalid_montecarlo_key_exits_2_naming_it(tmp_path, case2_raw, key, value, needle):
    raw = dict(case2_raw)
    raw["montecarlo"] = dict(raw["montecarlo"], **{key: value})
    cfg = write_toml(tmp_path / "bad.toml", raw)
    p = companion("montecarlo", cfg, "--n", "10", "--json")
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], p.stderr
    assert json.loads(p.stdout) == {"error": lines[0], "exit_code": 2}  # --json: one object


def test_invalid_other_section_still_validated(tmp_path, case2_raw):
    raw = dict(case2_raw)
    raw["guidance"] = dict(raw["guidance"], kv=-1.0)
    p = companion("montecarlo", write_toml(tmp_path / "bad.toml", raw), "--n", "10")
    assert p.returncode == 2 and "guidance.kv" in p.stderr


def test_bad_usage_exits_2():
    assert companion("montecarlo", CASE2, "--n", "0").returncode == 2
    assert companion("montecarlo", CASE2, "--model", "lee").returncode == 2


def test_nothing_feasible_exits_3(tmp_path, case2_raw):
    raw = dict(case2_raw)
    raw["montecarlo"] = dict(raw["montecarlo"], engagement_time=[10.0, 20.0])  # < t_f,min
    p = companion("montecarlo", write_toml(tmp_path / "fast.toml", raw), "--n", "50", "--json")
    assert p.returncode == 3, p.stderr
    out = json.loads(p.stdout)
    assert out["feasible"] == 0 and out["failures"]["infeasible"] == 50
    assert "no drawn engagement has a feasible plan" in p.stderr


def test_out_writes_plots_csv_and_summary(tmp_path):
    out = tmp_path / "mc"
    p = companion("montecarlo", CASE2, "--n", "400", "--json", "--out", out)
    assert p.returncode == 0, p.stderr
    for name in (
        "mc_et_hist.png",
        "mc_terminal_error_hist.png",
        "mc_et_vs_k.png",
        "mc_et_vs_wind.png",
    ):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    rows = (out / "samples.csv").read_text().splitlines()
    assert len(rows) == 401 and rows[0].startswith("index,leader_x0")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n"] == 400
    assert sorted(json.loads(p.stdout)["files"]) == sorted(str(f) for f in out.iterdir())
