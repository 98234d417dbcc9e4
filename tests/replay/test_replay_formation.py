"""Issue 11: `companion replay` reads formation tlogs -- every follower's track, its arrival,
and the re-run for each -- and the recording holds the whole formation in one tlog, with
events naming the follower they concern.

One short formation flight is recorded once (`companion demo` at 10x, two followers: one on
ArduCopter's face, one on ArduPlane's, t_f 40 s, 2 s of station keeping); every figure the
replay reports is checked against values computed here from the tlog with pymavlink's own
reader (not companion's TlogReader nor the replay's tracks).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from companion.geo import LocalFrame
from companion.offline.replay_formation import VehicleTrack, held_arrival

from .conftest import run_replay

LEADER, FOLLOWERS = 1, (2, 4)
COMPANION = 191
# A two-follower V from configs/demo/formation.toml (its followers 2 and 4), shortened.
CONFIG = """
[scenario]
leader_x0 = 24.0
leader_y0 = 109.0
leader_speed = 12.0
leader_course_deg = 90.0

[formation]
engagement_time = 40.0
min_separation = 15.0
assign = "fixed"

[follower]
min_turn_radius = 25.0
stall_speed = 8.0
max_speed = 30.0

[guidance]
speed_advantage = 10.0
kv = 1.0
position_tolerance = 0.25
heading_tolerance_deg = 0.25
speed_tolerance = 0.25
lead_distance = 30.0

[wind]
north = 1.0
east = 2.0

[mavlink]
leader = "udpin:127.0.0.1:14550"
follower = "udpin:127.0.0.1:14551"
leader_sysid = 1
rate_hz = 20
output = "velocity"
takeover = true
failsafe_action = "LOITER"
hold_after_arrival = 2.0

[[followers]]
sysid = 2
forward_clearance = 25.0
lateral_clearance = 25.0
initial_heading_deg = 20.0
initial_speed = 10.0
output = "velocity"

[[followers]]
sysid = 4
forward_clearance = 25.0
lateral_clearance = -25.0
x0 = 0.0
y0 = 210.0
initial_heading_deg = 110.0
initial_speed = 10.0
output = "arduplane"
"""


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> dict:
    """The flight (about 8 s wall) and its replay (--json --out, about 2 s). At 10x, not 20x:
    a formation at 20x on a machine loaded by other tests can lose the leader's telemetry
    (the stub falls behind), and this test is about the replay, not about load."""
    d = tmp_path_factory.mktemp("formation")
    cfg = d / "pair.toml"
    cfg.write_text(CONFIG)
    p = subprocess.run(
        [sys.executable, "-m", "companion", "demo", str(cfg), "--speedup", "10", "--json",
         "--out", str(d)],
        capture_output=True, text=True, timeout=180,
    )
    # the flight's own result line (stdout) says why when it fails (a loaded machine can
    # make a formation lose its leader's telemetry: re-run alone before concluding)
    assert p.returncode == 0, (p.stdout[-2000:], p.stderr[-2000:])
    from companion.cli import main  # the replay in this process: no second start-up

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(["replay", str(d / "demo.tlog"), "--json", "--out", str(d / "replay")])
    assert rc == 0, out.getvalue()[-2000:]
    lines = out.getvalue().strip().splitlines()
    assert len(lines) == 1  # exactly one JSON object
    events = [json.loads(x) for x in (d / "demo.events.jsonl").read_text().splitlines()]
    return {"dir": d, "tlog": d / "demo.tlog", "live": json.loads(p.stdout),
            "replay": json.loads(lines[0]), "events": events}


# ------------------------------------------------------------- the tlog, read here


class Recorded:
    """The tlog through pymavlink's mavlogfile: every vehicle's positions on the first
    follower's boot clock (SYSTEM_TIME), and the companion's frames by target."""

    def __init__(self, tlog: Path, frame: LocalFrame, master: int) -> None:
        fixes: dict[int, list] = {}
        unix: dict[int, float] = {}
        self.velocity: dict[int, list] = {}
        self.plane: dict[int, list] = {}
        mlog = mavutil.mavlink_connection(str(tlog))
        try:
            while True:
                m = mlog.recv_match(type=["GLOBAL_POSITION_INT", "SYSTEM_TIME",
                                          "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_INT"])
                if m is None:
                    break
                src, comp = m.get_srcSystem(), m.get_srcComponent()
                kind = m.get_type()
                if comp == COMPANION:
                    if kind == "SET_POSITION_TARGET_LOCAL_NED":
                        self.velocity.setdefault(m.target_system, []).append(m)
                    elif kind == "COMMAND_INT" and m.command in (43000, 43001, 43002):
                        self.plane.setdefault(m.target_system, []).append(m)
                elif kind == "SYSTEM_TIME" and m.time_unix_usec > 0:
                    unix.setdefault(src, m.time_unix_usec / 1e6 - m.time_boot_ms / 1e3)
                elif kind == "GLOBAL_POSITION_INT":
                    fixes.setdefault(src, []).append(
                        (m.time_boot_ms / 1e3, m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3))
        finally:
            mlog.close()
        self.tracks: dict[int, VehicleTrack] = {}
        for sid, rows in fixes.items():
            a = np.array(sorted(rows))
            t = a[:, 0] + unix[sid] - unix[master]
            n, e, _ = frame.to_ned(a[:, 1], a[:, 2], a[:, 3])
            z = np.zeros(len(t))
            self.tracks[sid] = VehicleTrack(t, np.asarray(n), np.asarray(e), z, z, "test")


@pytest.fixture(scope="module")
def recorded(flight) -> Recorded:
    origin = next(e for e in flight["events"] if e["kind"] == "origin")
    return Recorded(flight["tlog"], LocalFrame(origin["lat"], origin["lon"], origin["alt"]),
                    FOLLOWERS[0])


def _line_at(tr: VehicleTrack, t: float, window: float) -> tuple[float, float] | None:
    sel = (tr.t > t - window) & (tr.t <= t)
    if sel.sum() < 3:
        return None
    return (float(np.polyval(np.polyfit(tr.t[sel] - t, tr.north[sel], 1), 0.0)),
            float(np.polyval(np.polyfit(tr.t[sel] - t, tr.east[sel], 1), 0.0)))


def _slot_distance(rec: Recorded, eng: dict, sysid: int) -> tuple[np.ndarray, np.ndarray]:
    """The follower's distance to its slot at each of its fixes, in the engagement frame the
    event records (x along the leader's course from the origin, y to its left): the slot is
    f_c behind the leader on the track line y_final; near the slot both positions from line
    fits (3 s, 2 s), as the engagement core measures it."""
    f, lt = rec.tracks[sysid], rec.tracks[LEADER]
    c, s = math.cos(math.radians(eng["leader_course_deg"])), math.sin(
        math.radians(eng["leader_course_deg"]))

    def to_frame(n, e):
        dn, de = n - eng["origin_north"], e - eng["origin_east"]
        return dn * c + de * s, dn * s - de * c

    def distance(fn, fe, ln, le):
        x, y = to_frame(fn, fe)
        lx, _ = to_frame(ln, le)
        return np.hypot(lx - eng["forward_clearance"] - x, eng["y_final"] - y)

    d = distance(f.north, f.east, np.interp(f.t, lt.t, lt.north), np.interp(f.t, lt.t, lt.east))
    eps = eng["position_tolerance"]
    for k in np.nonzero(d < 10 * eps + 1)[0]:
        fp, lp = _line_at(f, f.t[k], 3.0), _line_at(lt, f.t[k], 2.0)
        if fp is not None and lp is not None:
            d[k] = distance(*fp, *lp)
    return f.t, d


# ------------------------------------------------------------------------ tests


def test_one_tlog_holds_the_formation_and_events_name_their_follower(flight, recorded):
    assert set(recorded.tracks) == {LEADER, *FOLLOWERS}
    evs = flight["events"]
    per_follower = [e for e in evs if e["kind"] in ("engagement", "mode_command", "mode_ack")]
    per_follower += [e for e in evs if e["kind"] == "transition"
                     and not e["reason"].startswith("formation")]
    assert per_follower
    assert all(e.get("follower") in FOLLOWERS for e in per_follower), per_follower
    for kind in ("engagement", "mode_ack"):
        assert {e["follower"] for e in evs if e["kind"] == kind} == set(FOLLOWERS), kind
    # the setpoints to each follower went to that follower only
    assert set(recorded.velocity) == {2} and set(recorded.plane) == {4}


def test_replay_reports_every_follower_and_reproduces_its_setpoints(flight, recorded):
    res, live = flight["replay"], flight["live"]
    assert res["config_source"] == "recorded" and res["engagement_source"] == "events"
    per = {f["sysid"]: f for f in res["followers"]}
    assert set(per) == set(FOLLOWERS)
    live_per = {f["sysid"]: f for f in live["followers"]}
    assert res["formation"]["release_time"] == live["formation"]["release_time"]
    for sysid, f in per.items():
        assert f["output"] == ("velocity" if sysid == 2 else "arduplane")
        n_rec = len(recorded.velocity.get(sysid, ())) + len(recorded.plane.get(sysid, ()))
        assert n_rec > 100
        assert f["setpoints_recorded"] == n_rec
        assert f["setpoints_computed"] == n_rec == f["setpoints_matched"], f
        assert f["setpoints_within_float32"] is True, f
        assert f["max_setpoint_difference"] is not None
        # the re-run is the live engagement: the same arrival, to the last bit
        assert f["reached"] and live_per[sysid]["reached"]
        assert f["engagement_time_actual"] == live_per[sysid]["engagement_time_actual"]
    assert res["setpoints_within_float32"] is True
    assert res["formation"]["setpoints_within_float32"] is True
    assert res["warnings"] == []


def test_the_recorded_run_not_the_files_defaults_is_re_run(flight, recorded, tmp_path,
                                                           capsys):
    """`companion demo` takes the followers over and ends the flight after hold_after_arrival
    whatever the file says; the recorded config is the file's text. Given a file without
    either, the re-run still flies what was flown (the events show the takeover and the end)."""
    cfg = tmp_path / "plain.toml"
    text = CONFIG.replace("takeover = true", "takeover = false")
    cfg.write_text(text.replace("hold_after_arrival = 2.0\n", ""))
    rc, res, err = run_replay(capsys, str(flight["tlog"]), "--config", str(cfg))
    assert rc == 0, err
    assert res["config_source"] == "argument"
    for f in res["followers"]:
        n_rec = len(recorded.velocity.get(f["sysid"], ())) + len(
            recorded.plane.get(f["sysid"], ()))
        assert f["setpoints_computed"] == n_rec == f["setpoints_matched"], f
        assert f["setpoints_within_float32"] is True, f
    assert res["formation"]["release_time"] == flight["live"]["formation"]["release_time"]


def test_replay_arrivals_and_spread_match_the_tlog(flight, recorded):
    res = flight["replay"]
    per = {f["sysid"]: f for f in res["followers"]}
    engs = {e["follower"]: e for e in flight["events"] if e["kind"] == "engagement"}
    hold = 1.0  # guidance.arrival_hold's default
    arrivals = {}
    for sysid in FOLLOWERS:
        eng = engs[sysid]
        t, d = _slot_distance(recorded, eng, sysid)
        eps = eng["position_tolerance"]
        # the held arrival: the first crossing of eps_p after which d stays <= 2 eps_p for
        # arrival_hold, with course and speed (lines through the fixes of the hold, and the
        # leader's last 2 s) within tolerance; else the window slides on
        f_tr, l_tr = recorded.tracks[sysid], recorded.tracks[LEADER]
        cand, win = None, []
        for k in np.nonzero(t >= eng["t0"])[0]:
            if cand is None:
                if d[k] < eps:
                    frac = (d[k - 1] - eps) / (d[k - 1] - d[k]) if d[k - 1] > d[k] else 1.0
                    cand, win = t[k - 1] + min(max(frac, 0.0), 1.0) * (t[k] - t[k - 1]), [k]
                continue
            win.append(k)
            if d[k] > 2 * eps:
                cand, win = None, []
            elif t[k] - cand >= hold:
                vf = [np.polyfit(t[win], y[win], 1)[0] for y in (f_tr.north, f_tr.east)]
                sel = (l_tr.t > t[k] - 2.0) & (l_tr.t <= t[k])
                vl = [np.polyfit(l_tr.t[sel], y[sel], 1)[0] for y in (l_tr.north, l_tr.east)]
                turn = math.degrees(math.atan2(vf[1], vf[0]) - math.atan2(vl[1], vl[0]))
                if (abs((turn + 180.0) % 360.0 - 180.0) <= 0.25
                        and abs(math.hypot(*vf) - math.hypot(*vl)) <= 0.25):
                    break
                win = win[1:]
                while win and d[win[0]] >= eps:
                    win.pop(0)
                cand = t[win[0]] if win else None
        else:
            cand = None
        assert cand is not None, sysid
        arrivals[sysid] = cand
        f = per[sysid]
        got = f["arrival_time_tracks"]
        assert f["engagement_time_actual_tracks"] == pytest.approx(got - eng["t0"], abs=1e-9)
        # Near the slot the approach is exponential, slow: a millimetre of difference in the
        # slot's line (the event records the plan at the start, the replay uses the one
        # flown after the turn-in) moves the crossing by tens of ms. So the replay's instant
        # is checked on the distance computed here: within eps_p there (to 1 cm,
        # GLOBAL_POSITION_INT's resolution), held within 2 eps_p for the hold.
        assert np.interp(got, t, d) <= eps + 0.01, sysid
        assert d[(t > got) & (t <= got + hold)].max() <= 2 * eps, sysid
        assert got == pytest.approx(cand, abs=0.25), sysid
        # the core's arrival (its leader estimate, not the raw fixes) is near the tlog's
        assert f["arrival_time"] == pytest.approx(cand, abs=0.5), sysid
    spread = max(arrivals.values()) - min(arrivals.values())
    form = res["formation"]
    assert form["reached"] == form["reached_tracks"] == len(FOLLOWERS)
    assert form["arrival_spread_s_tracks"] == pytest.approx(spread, abs=0.5)
    assert form["arrival_spread_s"] == pytest.approx(
        flight["live"]["formation"]["arrival_spread_s"], abs=1e-9)


def _closest(recorded: Recorded, t_from: float) -> tuple[float, list[str]]:
    """The closest pair at the first follower's fixes from t_from on, every vehicle
    interpolated there (within its own track)."""
    master = recorded.tracks[FOLLOWERS[0]]
    t = master.t[master.t >= t_from]
    names = {LEADER: "leader", **{s: f"follower {s}" for s in FOLLOWERS}}
    best = (math.inf, None)
    ids = sorted(recorded.tracks)
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            ta, tb = recorded.tracks[a], recorded.tracks[b]
            ok = (t >= max(ta.t[0], tb.t[0])) & (t <= min(ta.t[-1], tb.t[-1]))
            d = np.hypot(np.interp(t[ok], ta.t, ta.north) - np.interp(t[ok], tb.t, tb.north),
                         np.interp(t[ok], ta.t, ta.east) - np.interp(t[ok], tb.t, tb.east))
            if d.min() < best[0]:
                best = (float(d.min()), [names[a], names[b]])
    return best


def test_replay_min_separation_is_the_tlogs(flight, recorded):
    res = flight["replay"]
    release = next(e["time"] for e in flight["events"] if e["kind"] == "notice"
                   and e["text"].startswith("formation released"))
    best = _closest(recorded, release)
    m = res["formation"]["min_separation"]
    assert m["measured"]["distance"] == pytest.approx(best[0], abs=1e-3)
    assert m["measured"]["pair"] == best[1]
    assert m["limit"] == 15.0 and m["measured_below_limit"] is (best[0] < 15.0)
    # the live monitor (extrapolated fixes at each master fix) agrees to within a metre
    live = flight["live"]["formation"]["min_separation"]["measured"]
    assert m["measured"]["distance"] == pytest.approx(live["distance"], abs=1.0)


def test_a_formation_log_without_config_is_detected_from_its_setpoints(flight, recorded,
                                                                       tmp_path, capsys):
    bare = tmp_path / "bare.tlog"  # no events file beside it: no config, no engagement
    bare.write_bytes(flight["tlog"].read_bytes())
    rc, res, err = run_replay(capsys, str(bare))
    assert rc == 0, err
    assert res["sysid_source"] == "detected" and res["config_source"] is None
    form = res["formation"]
    assert (form["leader_sysid"], form["follower_sysids"]) == (LEADER, list(FOLLOWERS))
    per = {f["sysid"]: f for f in res["followers"]}
    assert per[2]["output"] == "velocity" and per[4]["output"] == "arduplane"
    for sysid in FOLLOWERS:
        n_rec = len(recorded.velocity.get(sysid, ())) + len(recorded.plane.get(sysid, ()))
        assert per[sysid]["setpoints_recorded"] == n_rec
    best = _closest(recorded, -math.inf)  # no release known: the whole log
    assert form["min_separation"]["measured"]["distance"] == pytest.approx(best[0], abs=1e-3)
    assert form["min_separation"]["measured"]["pair"] == best[1]
    assert any("no config" in w for w in res["warnings"])


def test_replay_writes_every_track_and_pair(flight):
    files = {Path(p).name for p in flight["replay"]["files"]}
    assert files >= {"replay_formation.csv", "replay_formation_tracks.png",
                     "replay_formation_separation.png", "replay_formation_closing.png"}
    header = (flight["dir"] / "replay" / "replay_formation.csv").read_text().splitlines()[0]
    for col in ("leader_north", "f2_north", "f4_east", "sep_leader_f2", "sep_leader_f4",
                "sep_f2_f4"):
        assert col in header.split(","), col


def test_replay_text_names_every_follower_and_the_formation(flight, capsys):
    from companion.cli import main

    assert main(["replay", str(flight["tlog"])]) == 0
    out = capsys.readouterr().out
    for sysid in FOLLOWERS:
        assert f"follower {sysid} [" in out
    assert "within float32 rounding" in out and "NOT within" not in out
    assert "minimum separation measured" in out and "arrival spread" in out


def test_replay_formation_refuses_the_pair_options(flight, capsys):
    rc, res, err = run_replay(capsys, str(flight["tlog"]), "--leader-sysid", "1")
    assert rc == 2 and res["exit_code"] == 2
    assert len(err.strip().splitlines()) == 1 and "--leader-sysid 1" in err


# ------------------------------------------------------------- the arrival rule


class _G:
    position_tolerance, arrival_hold = 0.25, 1.0
    heading_tolerance_deg, speed_tolerance = 0.25, 0.25


def _straight(t: np.ndarray, north0: float = 0.0) -> VehicleTrack:
    z = np.zeros(len(t))
    return VehicleTrack(t, z + north0, 12.0 * t, z, z + 12.0, "test")


def test_held_arrival_is_the_first_crossing_held_and_a_pass_is_none():
    t = np.arange(0.0, 10.0, 0.05)
    leader = _straight(t, 30.0)
    fol = _straight(t)
    d = np.maximum(2.0 - 0.5 * t, 0.1)  # crosses 0.25 at t = 3.5 and stays
    got = held_arrival(t, d, fol.north, fol.east, leader, 0.0, _G)
    assert got == pytest.approx(3.5, abs=1e-9)
    passing = d.copy()
    passing[t > 3.8] = 1.0  # leaves 2 eps_p before the hold is over: a pass
    assert held_arrival(t, passing, fol.north, fol.east, leader, 0.0, _G) is None
    slow = _straight(t)
    slow = VehicleTrack(t, slow.north, 11.0 * t, slow.v_north, slow.v_east, "test")
    # in position but 1 m/s slower than the leader: not in formation
    assert held_arrival(t, d, slow.north, slow.east, leader, 0.0, _G) is None
