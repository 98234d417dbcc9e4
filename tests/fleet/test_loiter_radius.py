"""Issue 11: the separated loiter failsafe uses each follower's own WP_LOITER_RAD, read from the
vehicle when its link is up (PARAM_REQUEST_READ, as MAVProxy's `param fetch` does), and the
configured formation.loiter_radius, with a warning, for a follower that does not answer."""

import itertools
import math
from dataclasses import replace

import pytest

from companion.core.fleet import PARAM_ATTEMPTS, LoiterRadiusReads, ParamFallback, ParamRead

from .harness import events, fly, formation_config

SPEEDUP = 10.0
STUB_RADIUS = 90.0  # the stub vehicles' WP_LOITER_RAD (ArduPlane's default is 60 m)
CONFIG_RADIUS = 75.0  # formation.loiter_radius: what a silent follower is assumed to fly
SILENT = 3  # its PARAM_VALUE answers are dropped on the way


def _stub_with_radius(text: str, radius: float) -> str:
    return text.replace('role = "follower"\n', f'role = "follower"\nloiter_radius = {radius!r}\n')


def test_loiter_centres_follow_the_vehicles_wp_loiter_rad(tmp_path):
    cfg, stub, proxies = formation_config(
        tmp_path, proxied=(1, SILENT), speedup=SPEEDUP,
        formation={"loiter_radius": CONFIG_RADIUS})
    # The failsafe is what is shown: the leader goes silent early, the flight ends soon after.
    cfg = replace(cfg, mavlink=replace(cfg.mavlink, duration=40.0))
    stub = _stub_with_radius(stub, STUB_RADIUS)
    assert stub.count(f"loiter_radius = {STUB_RADIUS!r}") == 4
    proxies[SILENT].set_faults("up", loss=1.0, msg_ids=["PARAM_VALUE"])

    def silence_leader(proxies, tmp):
        proxies[1].cut("both")

    report, service = fly(tmp_path, cfg, stub, [(20.0, silence_leader)], proxies)
    evs = events(tmp_path / "flight.events.jsonl")
    reported = {e["follower"]: e["loiter_radius"] for e in evs if e["kind"] == "param"}
    assert reported == {2: STUB_RADIUS, 4: STUB_RADIUS, 5: STUB_RADIUS}
    asked = [e for e in evs if e["kind"] == "param_request" and e["follower"] == SILENT]
    assert [e["attempt"] for e in asked] == list(range(1, PARAM_ATTEMPTS + 1))
    warned = [e for e in evs if e["kind"] == "notice" and e.get("follower") == SILENT
              and "WP_LOITER_RAD not reported" in e["text"]]
    assert warned and f"{CONFIG_RADIUS:g} m" in warned[0]["text"]

    loiters = {e["follower"]: e for e in evs
               if e["kind"] == "mode_command" and e["mode"] == "GUIDED loiter"}
    assert set(loiters) == {2, 3, 4, 5}, report.summary
    radii = {s: e["radius"] for s, e in loiters.items()}
    assert radii == {2: STUB_RADIUS, 3: CONFIG_RADIUS, 4: STUB_RADIUS, 5: STUB_RADIUS}
    # The centres are pushed apart for the largest circle: every two at least
    # 2 R + min_separation apart, and the binding pair at exactly that (the least push).
    # With ArduPlane's default 60 m they would be 135 m apart, not 195 m.
    need = 2.0 * STUB_RADIUS + cfg.formation.min_separation
    gaps = [math.hypot(a["north"] - b["north"], a["east"] - b["east"])
            for a, b in itertools.combinations(loiters.values(), 2)]
    assert min(gaps) >= need - 1e-6
    assert min(gaps) == pytest.approx(need, abs=0.5)
    acks = {e["follower"] for e in evs if e["kind"] == "mode_ack" and e["mode"] == "reposition"
            and e["result"] == "MAV_RESULT_ACCEPTED"}
    assert acks == {2, 3, 4, 5}


def test_reads_are_repeated_then_fall_back_and_a_late_answer_still_counts():
    """The pure reader: one request per follower heard, again every PARAM_RETRY_S, the
    fallback after PARAM_ATTEMPTS; a negative WP_LOITER_RAD (ArduPlane: counter-clockwise)
    is its magnitude; 0 and other names are not a radius."""
    r = LoiterRadiusReads([2, 3], fallback=CONFIG_RADIUS)
    assert r.due(0.0, {1}) == []  # neither heard yet
    assert r.due(0.0, {2}) == [ParamRead(0.0, 2, 1)]
    assert r.due(0.5, {2, 3}) == [ParamRead(0.5, 3, 1)]  # 2 asked 0.5 s ago: not yet again
    assert r.answered(2, "WP_LOITER_RAD", -80.0) == 80.0
    assert r.answered(3, "WP_RADIUS", 90.0) is None
    assert r.answered(3, "WP_LOITER_RAD", 0.0) is None
    out = []
    for i in range(1, 3 * PARAM_ATTEMPTS):
        out += r.due(0.5 + i * 1.0, {2, 3})
    assert [o.attempt for o in out if isinstance(o, ParamRead)] == list(
        range(2, PARAM_ATTEMPTS + 1))
    assert {o.sysid for o in out} == {3}
    assert [o for o in out if isinstance(o, ParamFallback)] == [
        ParamFallback(0.5 + PARAM_ATTEMPTS * 1.0, 3, CONFIG_RADIUS)]
    assert r.answered(3, "WP_LOITER_RAD", 120.0) == 120.0  # late, still used
    assert r.radius == {2: 80.0, 3: 120.0} and not r.fell_back
