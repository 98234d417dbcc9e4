"""The commands and exit codes of companion/README.md, run as a user would (subprocess)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAPER = sorted((ROOT / "configs" / "paper").glob("*.toml"))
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


def companion(*args, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "companion", *map(str, args)], capture_output=True, text=True,
        timeout=timeout, cwd=ROOT,
    )


def test_plan_json_has_every_key_of_interfaces_md():
    p = companion("plan", ROOT / "configs/paper/case1-60.toml", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert PLAN_KEYS <= out.keys()
    assert out["k"] == pytest.approx(81.254, abs=5e-4)
    assert out["feasible_engagement_time"][0][1] is None  # +inf is null


def test_plan_infeasible_time_exits_3_and_lists_the_set():
    p = companion("plan", ROOT / "configs/paper/case3-one-obstacle.toml", "--engagement-time", "100")
    assert p.returncode == 3
    assert "[42.186 s, 69.699 s] U [169.995 s, inf)" in p.stderr


def test_plan_json_names_the_refusing_constraint_for_programs():
    ok = json.loads(companion("plan", ROOT / "configs/paper/case1-60.toml", "--json").stdout)
    assert ok["feasible"] and ok["refusal_code"] is None
    p = companion("plan", ROOT / "configs/paper/case3-one-obstacle.toml", "--engagement-time", "100",
                  "--json")
    assert p.returncode == 3
    out = json.loads(p.stdout)
    assert not out["feasible"] and out["refusal_code"] == "obstacles", out["refusal"]


def test_plan_bad_engagement_time_argument_exits_2():
    p = companion("plan", ROOT / "configs/paper/case1-60.toml", "--engagement-time", "soon")
    assert p.returncode == 2


@pytest.mark.parametrize(
    "body, key",
    [
        ("[formation]\nengagment_time = 60.0\n", "formation.engagment_time"),
        ("[guidance]\nkv = -1.0\n", "guidance.kv"),
        ("[guidance]\nobstacle_test = \"round\"\n", "guidance.obstacle_test"),
        ("[scenaro]\nleader_x0 = 1.0\n", "scenaro"),
        ("[[obstacles]]\nx = 1.0\ny = 2.0\n", "obstacles[0].radius"),
        ("[mavlink]\nrate_hz = \"fast\"\n", "mavlink.rate_hz"),
        ("this is not toml", "CONFIG"),
    ],
)
def test_invalid_config_exits_2_naming_the_key(tmp_path, body, key):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(body)
    p = companion("plan", cfg)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and "Traceback" not in p.stderr


def test_missing_config_file_exits_2(tmp_path):
    p = companion("plan", tmp_path / "nope.toml")
    assert p.returncode == 2 and "nope.toml" in p.stderr


@pytest.mark.parametrize("config", PAPER, ids=lambda p: p.stem)
def test_every_paper_config_plans_and_simulates(config):
    p = companion("plan", config, "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["feasible"]
    s = companion("simulate", config, "--model", "ideal", "--json")
    assert s.returncode == 0, s.stderr
    out = json.loads(s.stdout)
    assert SIM_KEYS <= out.keys() and out["reached"]


def test_simulate_kinematic_case2_json():
    s = companion("simulate", ROOT / "configs/paper/case2.toml", "--model", "kinematic", "--json")
    assert s.returncode == 0, s.stderr
    out = json.loads(s.stdout)
    assert SIM_KEYS <= out.keys()
    assert out["model"] == "kinematic" and out["reached"]
    assert abs(out["engagement_time_error_pct"]) <= 0.2


def test_simulate_lee_reports_side_by_side():
    s = companion("simulate", ROOT / "configs/paper/lee-comparison.toml", "--guidance", "lee", "--json")
    assert s.returncode == 0, s.stderr
    out = json.loads(s.stdout)
    assert len(out["comparison"]) == 3
    assert {"reached", "engagement_time_actual", "max_turn_rate_deg_s", "min_obstacle_clearance"} <= (
        out["comparison"][0].keys())


def test_simulate_human_output_is_a_result_line():
    s = companion("simulate", ROOT / "configs/paper/case1-100.toml")
    assert s.returncode == 0
    assert "reached formation at t = 100.000 s" in s.stdout


def test_simulate_compare_times_overlays_the_three_case1_runs(tmp_path):
    s = companion("simulate", ROOT / "configs/paper/case1-60.toml", "--compare-times", "60,100,150",
                  "--plot", tmp_path, "--json")
    assert s.returncode == 0, s.stderr
    rows = json.loads(s.stdout)["comparison"]
    assert [r["label"] for r in rows] == ["t_f = 60 s", "t_f = 100 s", "t_f = 150 s"]
    for r, t_f in zip(rows, (60.0, 100.0, 150.0), strict=True):
        assert abs(r["engagement_time_actual"] - t_f) < 1e-6
    assert (tmp_path / "engagement_times_trajectories.png").stat().st_size > 10_000
    assert companion("simulate", ROOT / "configs/paper/case1-60.toml", "--compare-times",
                     "10").returncode == 3


@pytest.mark.parametrize("config", ["case2.toml", "formation.toml"])
def test_run_on_a_port_taken_by_another_process_exits_1_naming_it(tmp_path, config):
    """`companion run` whose leader port another process holds: exit 1, one stderr line
    naming the cause, and a result line that says ERROR (not a formation of None followers)."""
    import socket

    from companion.service.commands import free_udp_ports

    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # no SO_REUSEADDR: exclusive
    taken.bind(("127.0.0.1", 0))
    try:
        busy = taken.getsockname()[1]
        (free,) = free_udp_ports(1)
        text = (ROOT / "configs" / "demo" / config).read_text()
        text = text.replace("udpin:127.0.0.1:14550", f"udpin:127.0.0.1:{busy}")
        text = text.replace("udpin:127.0.0.1:14551", f"udpin:127.0.0.1:{free}")
        assert f":{busy}" in text
        cfg = tmp_path / config
        cfg.write_text(text)
        p = companion("run", cfg, timeout=60)
    finally:
        taken.close()
    assert p.returncode == 1, p.stdout + p.stderr
    assert "companion: error: cannot open links:" in p.stderr
    assert f"udpin:127.0.0.1:{busy}: Address already in use" in p.stderr
    assert p.stdout.startswith("ERROR: cannot open links:"), p.stdout
