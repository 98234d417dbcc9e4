"""Issue 10: plan on what the follower is doing, and a speed-up the stub cannot hold."""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys
import time

from companion.service.runner import Service
from sitl_stub.world import BackgroundWorld, World

from .harness import DEMO_PLANE, demo_config, events, slot_distance_from_tlog


def test_a_follower_already_circling_in_guided_is_planned_with_its_turn(tmp_path):
    """ArduPlane in GUIDED with no target circles. Started while the follower circles, the
    companion plans from its measured course (the turn onto the path first) and still arrives
    at the asked instant; before, it assumed a straight start (+9.9 %, 11.8 m off)."""
    cfg, stub = demo_config(tmp_path, DEMO_PLANE, takeover=False)
    # The follower starts in GUIDED: the stub's ArduPlane face circles its start point.
    head, sep, follower = stub.partition('role = "follower"')
    stub = head + sep + follower.replace('mode = "AUTO"', 'mode = "GUIDED"')
    (tmp_path / "stub.toml").write_text(stub)
    world = World.from_config(tmp_path / "stub.toml")
    with BackgroundWorld(world):
        plane = world.vehicle(2)
        start = plane.heading()
        deadline = time.monotonic() + 30.0
        # Wait (bounded) until it has turned well away from its start course.
        while abs(math.remainder(plane.heading() - start, 2 * math.pi)) < math.radians(120):
            assert time.monotonic() < deadline, "the follower does not circle in GUIDED"
            time.sleep(0.005)
        service = Service(cfg, status=None, install_signals=False)
        report = asyncio.run(asyncio.wait_for(service.run(), 90.0))
    s = report.summary
    assert report.exit_code == 0 and s["reached"], s["end_reason"]
    assert "measured course" in s["start"] and "turn of" in s["start"], s["start"]
    assert s["turn_in_s"] > 1.0
    assert abs(s["engagement_time_error_pct"]) < 0.5, s
    evs = events(tmp_path)
    assert slot_distance_from_tlog(tmp_path / "flight.tlog", evs) < 1.0


def test_a_speedup_the_stub_cannot_hold_is_named(tmp_path):
    """`demo --speedup 200` is beyond this stub (unpaced it runs about 70x here): the demo warns
    with the rate it measured, and either reaches formation for real or stops on stale data."""
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "companion", "demo", "--speedup", "200", "--out", str(out),
         "--json"],
        capture_output=True, text=True, timeout=180,
    )
    summary = json.loads(proc.stdout)
    notices = [json.loads(x) for x in (out / "demo.events.jsonl").read_text().splitlines()]
    slow = [e for e in notices if e["kind"] == "notice" and "below the 200x asked" in e["text"]]
    stale = proc.returncode != 0 and summary["end_reason"].startswith("failsafe:")
    # A run that stops on stale data within a fraction of a second of wall time may end before
    # the whole-run rate is measurable (its telemetry arrives in bursts): then the stop itself
    # is what names the problem. Otherwise the warning must be there.
    assert slow or stale, ("no warning that the simulator cannot keep up", summary["end_reason"])
    if proc.returncode != 0:
        # Stopped on stale data (the lag limit, or the leader's samples too late: lost), never
        # flown on it.
        assert summary["end_reason"].startswith("failsafe:"), summary["end_reason"]
        assert "lag" in summary["end_reason"] or "lost" in summary["end_reason"]
    else:
        # Reached for real: the held arrival test (engagement._arrival_test). At 200x a
        # telemetry burst can carry the follower through eps_p and out again before it holds
        # (seen once in CI beside the CPU-bound tests): that pass is reported, never counted,
        # and the arrival after it is the one held.
        assert summary["reached"], summary["end_reason"]
        assert summary["engagement_time_actual"] is not None
        if summary["passes_through_slot"]:
            notes = [e["text"] for e in notices if e["kind"] == "notice"]
            assert any("without holding formation: not an arrival" in t for t in notes)
