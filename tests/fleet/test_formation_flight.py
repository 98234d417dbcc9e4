"""Issue 11 over MAVLink: a formation flown by one service against the stub, on loopback; every
figure checked from the tlog (not from the service's own summary alone)."""

import json
import subprocess
import sys

import pytest

from companion.config import load

from .harness import (
    CROSSING,
    FORMATION,
    ROOT,
    events,
    fly,
    formation_config,
    send_to_vehicle,
    slot_distance,
    tracks3d_from,
    tracks_from,
)

LEADER = 1
# The fault flights run the stub at 10x: five vehicles in one stub process, four of them
# commanded, at 20x on a 2-core machine shared with other work, make the stub fall behind and
# every link lag past max_telemetry_lag (a failsafe that is the machine's, not the test's).
# The demo runs at 20x, as issue 11 asks.
FAULT_SPEEDUP = 10.0


def _engagements(evs):
    return {e["follower"]: e for e in evs if e["kind"] == "engagement"}


def _arrivals(summary):
    return {f["sysid"]: f for f in summary["followers"]}


# Issue 11's targets for the demo at 20x: |e_t| <= 0.2 % for every follower, arrival spread
# <= 0.2 s. What used to scatter the arrivals by +-0.2 % (up to +3 % for one follower) was the
# demo's geometry, not the link: followers 2 and 3 flew at their track line until the release,
# which comes later on a loaded host, and k came out 260-2300 m, where 1 mm of position is
# 0.1-0.8 s of arrival (configs/demo/formation.toml); the 3 s line fit read the closing gap
# short, 0.04 s early (estimator.line_fit_reading); and on the last tick before t_f the
# re-anchored k' could collapse to 1e-4 m, +3 to +11 % late (engagement.REANCHOR_HOLD_S).
# Measured since, on a quiet host: e_t -0.189 to +0.056 %, spread 0.061-0.177 s (8 runs). A run on a host short of CPU
# can still end on a lag failsafe (leader telemetry lost, telemetry lag) before arriving: that
# is the machine's, not the accuracy's, and fails `reached == 4` whatever these bounds.
E_T_BOUND_PCT, SPREAD_BOUND_S = 0.2, 0.2
# The fault flights (10x): a follower lost or switched away; the others' arrival, with the
# disturbance of a link cut or a mode change next to them, is held to the former 0.5 %.
FAULT_E_T_BOUND_PCT = 0.5


# The demo at 20x runs five vehicles in one stub and the service for four followers: the two
# cores, about one of them busy. Beside the CPU-bound tests (pass 1, niced) 1 run in 7 ended on
# a follower link's lag failsafe (a 50 ms wall stall is 1 s of telemetry), so this module runs
# alone, in CI's serial pass (EXCLUSIVE_MODULES in tests/conftest.py).
def test_demo_formation_at_20x(tmp_path):
    """companion demo configs/demo/formation.toml: four followers (two ArduCopter faces, two
    ArduPlane faces) each |e_t| <= 0.2 %, arrival spread <= 0.2 s (see E_T_BOUND_PCT), and
    from the tlog: the same for the arrivals measured on the recorded tracks (companion
    replay), every follower within 2 eps_p of its slot at the common planned instant,
    and the minimum separation (every pair and the leader, the whole recording) >=
    min_separation.

    The ArduPlane faces used to arrive +0.15 to +0.27 % late: the arduplane profile held its
    heading and speed commands until they moved by 0.01 deg / 5 mm/s, and on the exponential's
    tail a held command is millimetres off the path, a tenth of a second each
    (companion/core/outputs.py; tests/fleet/test_arduplane_profile.py)."""
    p = subprocess.run(
        [sys.executable, "-m", "companion", "demo", str(FORMATION), "--json", "--out",
         str(tmp_path)],
        capture_output=True, text=True, timeout=240, cwd=ROOT,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout)
    form = out["formation"]
    assert form["reached"] == 4
    for f in out["followers"]:
        assert abs(f["engagement_time_error_pct"]) <= E_T_BOUND_PCT, f
    assert form["arrival_spread_s"] <= SPREAD_BOUND_S, [
        (f["sysid"], f["engagement_time_error_pct"]) for f in out["followers"]]
    evs = events(tmp_path / "demo.events.jsonl")
    # One tlog for the whole formation; the events name the follower they concern.
    tracks = tracks_from(tmp_path / "demo.tlog", evs, master=2)
    assert set(tracks.tracks) == {1, 2, 3, 4, 5}
    engs = _engagements(evs)
    assert set(engs) == {2, 3, 4, 5}
    due = {e["arrival_due"] for e in engs.values()}
    assert max(due) - min(due) < 1e-6  # one arrival instant for all
    t_due = due.pop()
    eps = load(FORMATION).scenario.guidance.position_tolerance
    for sysid, eng in engs.items():
        # At the common planned arrival instant each follower is in its slot (from the tlog):
        # within the arrival test's own hold bound, 2 eps_p (telemetry resolves about 1 cm).
        assert slot_distance(tracks, eng, sysid, LEADER, t_due) <= 2.0 * eps, sysid
    t_start = min(e["t0"] for e in engs.values())
    d, pair, _ = tracks.closest_approach(t_start, float("inf"))
    assert d >= 15.0, (d, pair)
    # The service's own monitor agrees with the tlog to within a metre.
    measured = form["min_separation"]["measured"]
    assert measured["distance"] == pytest.approx(d, abs=1.0)
    # The arrivals from the tlog: `companion replay` runs the core's held-arrival test on each
    # follower's recorded track against the leader's (replay_formation.held_arrival), not on
    # the service's own numbers.
    r = subprocess.run(
        [sys.executable, "-m", "companion", "replay", str(tmp_path / "demo.tlog"), "--json"],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    replayed = json.loads(r.stdout)
    arrivals = []
    for f in replayed["followers"]:
        eng = engs[f["sysid"]]
        actual = f["engagement_time_actual_tracks"]
        assert actual is not None, f["sysid"]
        e_t = 100.0 * (actual - eng["engagement_time"]) / eng["engagement_time"]
        assert abs(e_t) <= E_T_BOUND_PCT, (f["sysid"], e_t)
        arrivals.append(f["arrival_time_tracks"])
    assert max(arrivals) - min(arrivals) <= SPREAD_BOUND_S
    figures = {p.split("/")[-1] for p in out["figures"]}
    assert "demo-formation.png" in figures and "demo-f2_tracks.png" in figures


def test_crossing_config_is_refused_naming_the_pair(tmp_path):
    """The crossing assignment: refused before anything is commanded, exit 3, the pair named."""
    cfg, stub, _ = formation_config(tmp_path, CROSSING)
    report, service = fly(tmp_path, cfg, stub)
    assert report.exit_code == 3
    form = report.summary["formation"]
    assert form["refusal"] and set(form["binding"]) == {"follower 2", "follower 4"}
    evs = events(tmp_path / "flight.events.jsonl")
    assert not [e for e in evs if e["kind"] == "mode_command"]
    assert not [e for e in evs if e["kind"] == "engagement"]


def test_forced_crossing_flight_is_seen_by_the_monitor(tmp_path):
    """With the separation check off (test-only FormationSettings.check_separation=False) the
    crossing flies: the closest approach measured from the tlog is below min_separation, and
    the service's monitor warned naming that pair."""
    cfg, stub, _ = formation_config(tmp_path, CROSSING, formation={"check_separation": False},
                                    failsafe_action="none", speedup=FAULT_SPEEDUP)
    report, service = fly(tmp_path, cfg, stub)
    evs = events(tmp_path / "flight.events.jsonl")
    engs = _engagements(evs)
    assert engs, "nothing engaged"
    tracks = tracks_from(tmp_path, evs, master=2)
    t_start = min(e["t0"] for e in engs.values())
    d, pair, t = tracks.closest_approach(t_start, float("inf"), sysids=[2, 3, 4, 5])
    assert d < cfg.formation.min_separation
    warned = [e for e in evs if e["kind"] == "notice" and e["text"].startswith("separation ")]
    assert warned
    assert any(f"follower {pair[0]}" in e["text"] and f"follower {pair[1]}" in e["text"]
               for e in warned), (pair, [e["text"] for e in warned])


def test_one_followers_link_cut_the_others_arrive_on_time(tmp_path):
    cfg, stub, proxies = formation_config(tmp_path, proxied=(3,), speedup=FAULT_SPEEDUP)

    def cut_follower_3(proxies, tmp):
        proxies[3].cut("both")  # its radio goes out of range

    report, service = fly(tmp_path, cfg, stub, [(40.0, cut_follower_3)], proxies)
    per = _arrivals(report.summary)
    assert not per[3]["reached"] and "follower telemetry lost" in per[3]["end_reason"]
    assert per[3]["stopped_alone"]
    evs = events(tmp_path / "flight.events.jsonl")
    tracks = tracks_from(tmp_path, evs, master=2)
    engs = _engagements(evs)
    for sysid in (2, 4, 5):
        assert per[sysid]["reached"], per[sysid]["end_reason"]
        assert abs(per[sysid]["engagement_time_error_pct"]) <= FAULT_E_T_BOUND_PCT
        eng = engs[sysid]
        assert slot_distance(tracks, eng, sysid, LEADER, eng["arrival_due"]) <= 1.0
    notes = [e for e in evs if e["kind"] == "notice" and e.get("follower") == 3]
    assert any("lost" in e["text"] for e in notes)


def test_a_follower_switched_to_loiter_stops_alone(tmp_path):
    cfg, stub, _ = formation_config(tmp_path, speedup=FAULT_SPEEDUP)

    def loiter_4(proxies, tmp):
        # Follower 4 is on ArduPlane's face: LOITER is custom mode 12 (ArduPlane).
        send_to_vehicle(tmp, 4, lambda mav: mav.command_long_encode(
            4, 1, 176, 0, 1, 12, 0, 0, 0, 0, 0))

    report, service = fly(tmp_path, cfg, stub, [(30.0, loiter_4)])
    per = _arrivals(report.summary)
    assert "left GUIDED" in per[4]["end_reason"] and not per[4]["reached"]
    for sysid in (2, 3, 5):
        assert per[sysid]["reached"], per[sysid]["end_reason"]
    evs = events(tmp_path / "flight.events.jsonl")
    # It is never taken back, and no one else was sent anywhere because of it.
    assert not [e for e in evs if e["kind"] == "mode_command" and e["follower"] == 4
                and e["mode"] == "GUIDED"][1:]
    assert not report.summary["formation"]["aborted"]


@pytest.mark.parametrize("step", [0.0, 20.0], ids=["no-layers", "layers-20m"])
def test_leader_lost_every_follower_loiters_separated(tmp_path, step):
    """A leader-link cut: every follower in failsafe, each loitering round a centre pushed out
    along its slot offset, with failsafe_altitude_step > 0 on its own altitude layer too. The
    separation is measured from the tlog alone, in space: every follower's GLOBAL_POSITION_INT
    (latitude, longitude and altitude) interpolated at the same instants, from the leader's
    last recorded fix (so the dead-reckoned hold, the flight onto the circles and the circles
    flown for the watch time are all in it) to the end of the recording; it stays >=
    min_separation."""
    cfg, stub, proxies = formation_config(tmp_path, proxied=(1,), speedup=FAULT_SPEEDUP,
                                          formation={"failsafe_altitude_step": step})

    def silence_leader(proxies, tmp):
        proxies[1].cut("both")

    report, service = fly(tmp_path, cfg, stub, [(60.0, silence_leader)], proxies)
    per = _arrivals(report.summary)
    assert all(f["state"] == "failsafe" for f in per.values()), per
    evs = events(tmp_path / "flight.events.jsonl")
    loiters = {e["follower"]: e for e in evs
               if e["kind"] == "mode_command" and e["mode"] == "GUIDED loiter"}
    assert set(loiters) == {2, 3, 4, 5}
    acks = {e["follower"] for e in evs if e["kind"] == "mode_ack" and e["mode"] == "reposition"
            and e["result"] == "MAV_RESULT_ACCEPTED"}
    assert acks == {2, 3, 4, 5}
    tracks = tracks3d_from(tmp_path, evs, master=2)
    t_cut = tracks.tracks[LEADER][0][-1]  # the leader's last fix the service recorded
    t_failsafe = min(e["time"] for e in evs
                     if e["kind"] == "transition" and e["new"] == "failsafe")
    # the window holds the hold before the failsafe, and the transit; a failsafe before the
    # cut names its reason (a lag failsafe on a squeezed host, not the leader's loss)
    assert t_cut < t_failsafe, [(e.get("follower"), e["time"], e["reason"]) for e in evs
                                if e["kind"] == "transition" and e["new"] == "failsafe"]
    d, pair, t = tracks.closest_approach_3d(t_cut, float("inf"), sysids=[2, 3, 4, 5])
    assert d >= cfg.formation.min_separation, (d, pair, t)
    # The circles were flown: at least 30 s of every follower's telemetry after the failsafe.
    assert min(tracks.tracks[s][0][-1] for s in (2, 3, 4, 5)) - t_failsafe >= 30.0
    # The monitor said nothing was closer than separation_abort in the failsafe.
    assert not [e for e in evs if e["kind"] == "notice" and "in the failsafe" in e["text"]]
    if step > 0.0:
        # Every follower reached its layer (the recorded altitude), the layers step apart.
        alts = {s: e["alt"] for s, e in loiters.items()}
        for s, alt in alts.items():
            up_end = -tracks.down[s][-1] + tracks_origin_alt(evs)
            assert up_end == pytest.approx(alt, abs=2.0), (s, up_end, alt)
        ups = sorted(alts.values())
        assert all(b - a >= step - 1e-6 for a, b in zip(ups, ups[1:], strict=False))
    assert report.exit_code == 1


def tracks_origin_alt(evs) -> float:
    return next(e for e in evs if e["kind"] == "origin")["alt"]
