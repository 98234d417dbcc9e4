"""Usage errors are one line on stderr naming the option, the value and what is allowed (exit
2); with --json every exit, the refusals included, prints exactly one JSON object on stdout."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CASE1 = ROOT / "configs" / "paper" / "case1-60.toml"
MC = ROOT / "configs" / "montecarlo" / "case2.toml"


def companion(*args, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "companion", *map(str, args)], capture_output=True, text=True,
        timeout=timeout, cwd=ROOT,
    )


def one_line(p: subprocess.CompletedProcess) -> str:
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert "Traceback" not in p.stderr
    return lines[0]


@pytest.mark.parametrize("model", ["ideal", "kinematic"])
@pytest.mark.parametrize("rate", ["0", "-5", "nan", "1000", "fast"])
def test_simulate_bad_rate_is_one_line_exit_2(model, rate):
    p = companion("simulate", CASE1, "--model", model, "--rate", rate)
    assert p.returncode == 2, p.stderr
    line = one_line(p)
    assert "--rate" in line and rate in line and ">= 1" in line and "<= 100" in line


def test_simulate_rate_inside_the_range_still_runs():
    p = companion("simulate", CASE1, "--model", "ideal", "--rate", "50", "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["reached"]


def test_other_argument_errors_are_one_line_too():
    line = one_line(companion("plan", CASE1, "--engagement-time", "soon"))
    assert "--engagement-time" in line and "soon" in line
    line = one_line(companion("simulate", CASE1, "--model", "quantum"))
    assert "--model" in line and "quantum" in line and "kinematic" in line


@pytest.mark.parametrize(
    "argv, option",
    [
        (["simulate", CASE1, "--plot"], "--plot"),
        (["plan", CASE1, "--plot"], "--plot"),
        (["demo", "--out"], "--out"),
        (["replay", "TLOG", "--out"], "--out"),
        (["montecarlo", MC, "--n", "4", "--out"], "--out"),
    ],
    ids=["simulate", "plan", "demo", "replay", "montecarlo"],
)
def test_out_naming_an_existing_file_is_one_line_exit_2(tmp_path, argv, option):
    existing = tmp_path / "taken"
    existing.write_text("not a directory\n")
    tlog = tmp_path / "x.tlog"
    tlog.write_bytes(b"")
    argv = [tlog if a == "TLOG" else a for a in argv]
    p = companion(*argv, existing)
    assert p.returncode == 2, p.stderr
    line = one_line(p)
    assert option in line and str(existing) in line and "directory" in line
    assert existing.read_text() == "not a directory\n"  # nothing written over it


def test_compare_times_refusal_with_json_prints_one_object():
    p = companion("simulate", CASE1, "--compare-times", "60,5", "--json")
    assert p.returncode == 3
    out = json.loads(p.stdout)  # exactly one object: json.loads refuses trailing data
    assert out["reached"] is False and out["refusal"]
    assert out["engagement_time"] == 5.0
    lo = out["feasible_engagement_time"][0][0]
    assert lo > 5.0


def test_plan_and_simulate_refusal_with_json_print_one_object():
    cfg = ROOT / "configs" / "paper" / "case3-one-obstacle.toml"
    for cmd in ("plan", "simulate"):
        p = companion(cmd, cfg, "--engagement-time", "100", "--json")
        assert p.returncode == 3
        out = json.loads(p.stdout)
        assert out["feasible"] is False if cmd == "plan" else out["reached"] is False
        assert out["refusal"]


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", CASE1, "--rate", "0"],
        ["plan", "NOPE.toml"],
        ["simulate", "NOPE.toml"],
        ["replay", "NOPE.tlog"],
    ],
    ids=["bad-option", "plan-missing-config", "simulate-missing-config", "replay-missing-tlog"],
)
def test_usage_errors_with_json_print_one_object(tmp_path, argv):
    argv = [tmp_path / a if isinstance(a, str) and a.startswith("NOPE") else a for a in argv]
    p = companion(*argv, "--json")
    assert p.returncode == 2, p.stderr
    out = json.loads(p.stdout)
    assert out["exit_code"] == 2 and out["error"] == one_line(p)
