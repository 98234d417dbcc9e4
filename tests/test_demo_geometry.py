"""`companion demo` engages at the paper's Case 2 geometry (leader at (30, 100) m from the
follower, so y_f = 75 m), measured where the engagement really starts: the "engagement" event
the service writes when it leaves READY, after its start-up fixes and the GUIDED takeover."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from companion.config import load
from companion.guidance.plan import make_plan

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "configs" / "demo"
PAPER_X0, PAPER_Y0, PAPER_Y_FINAL, PAPER_K = 30.0, 100.0, 75.0, 135.049
# The start is ~1 s of telemetry after the stub's (the follower's next HEARTBEAT in GUIDED):
# the leader is placed for that, and the stall bound [38] (x_l0 >= 23.4 m) keeps it from
# starting further back, so x_l0 lands ~2.3 m ahead of the paper's; y is placed exactly.
# Where along the track it starts also depends on the takeover's round trip in *wall* time
# (at 10x, 10 ms of a busy host is 1.2 m of the leader's flight): hence 6 m in x, 1 m in y.
TOL_X, TOL_Y = 6.0, 1.0


def engagement_event(out: Path) -> dict:
    events = [json.loads(line) for line in (out / "demo.events.jsonl").read_text().splitlines()]
    return next(e for e in events if e["kind"] == "engagement")


@pytest.mark.parametrize("config", ["case2.toml", "case2-arduplane.toml"])
def test_demo_engages_at_the_papers_case2_geometry(tmp_path, config):
    # 10x rather than 20x: the takeover's round trip must fit in the ~0.75 s of telemetry time
    # before the stub's next HEARTBEAT even on a loaded machine.
    p = subprocess.run(
        [sys.executable, "-m", "companion", "demo", str(DEMO / config), "--speedup", "10",
         "--out", str(tmp_path), "--json"],
        capture_output=True, text=True, timeout=180, cwd=ROOT,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    ev = engagement_event(tmp_path)
    assert abs(ev["leader_x0"] - PAPER_X0) <= TOL_X, ev
    assert abs(ev["leader_y0"] - PAPER_Y0) <= TOL_Y, ev
    assert abs(ev["y_final"] - PAPER_Y_FINAL) <= TOL_Y, ev
    # k is the paper's geometry's k at the demo's tolerances (eps_p = 0.25 m, see the config)
    cfg = load(DEMO / config)
    at_paper = make_plan(replace(cfg.scenario, leader_x0=PAPER_X0, leader_y0=PAPER_Y0))
    assert ev["k"] == pytest.approx(at_paper.k, rel=0.01)
    assert json.loads(p.stdout)["reached"]


def test_the_demo_k_differs_from_the_papers_only_by_its_tolerances():
    cfg = load(DEMO / "case2.toml")
    g = replace(cfg.scenario.guidance, position_tolerance=0.01, heading_tolerance_deg=0.01,
                speed_tolerance=0.01)
    s = replace(cfg.scenario, leader_x0=PAPER_X0, leader_y0=PAPER_Y0, guidance=g)
    assert make_plan(s).k == pytest.approx(PAPER_K, abs=1e-3)
