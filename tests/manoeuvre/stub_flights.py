"""Flights against the stub with a manoeuvring leader (the stub's own `turns`), and the slot
error measured from the tlog alone: leader and follower at the same instant, the slot rotated
with the leader's course (tests/service/harness.py's slot_distance_from_tlog is the fixed slot's
version of this)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from companion.geo import LocalFrame
from companion.link.tlog import TlogReader
from tests.service.harness import demo_config, events, fly

# The engagement starts about 1 s of stub time after the stub (start-up fixes, takeover): a
# turn "40 s into the engagement" is scheduled at stub time START + 40.
START = 1.0


def leader_turns_toml(turns: list[tuple[float, float]], rate: float) -> str:
    items = ", ".join(f"{{ time = {t!r}, course_change_deg = {a!r} }}" for t, a in turns)
    return f"turns = [{items}]\nturn_rate_deg_s = {rate!r}\n"


def manoeuvre_stub(stub_toml: str, turns: list[tuple[float, float]], rate: float) -> str:
    """The demo's stub config with the leader flying `turns` (stub time) and the follower on
    the fixed-wing model, said explicitly (a multirotor model may become the copter default)."""
    head, sep, rest = stub_toml.partition('role = "leader"\n')
    stub = head + sep + leader_turns_toml(turns, rate) + rest
    head, sep, follower = stub.partition('role = "follower"\n')
    lines = [ln for ln in follower.splitlines(keepends=True) if not ln.startswith("model =")]
    return head + sep + 'model = "fixed_wing"\n' + "".join(lines)


def fly_manoeuvre(tmp: Path, config: Path, turns, rate, duration=200.0, hold=None,
                  wall_limit=240.0, speedup=10.0):
    """`speedup` below the demo's 20x for the long flights: the lag failsafe (1 s of telemetry
    time) trips on a loaded machine at 20x, and a slower stub asks less of it."""
    cfg, stub = demo_config(tmp, config)
    if speedup is not None:
        stub = stub.replace("speedup = 20.0\n", f"speedup = {speedup!r}\n", 1)
        assert f"speedup = {speedup!r}" in stub
    m = replace(cfg.mavlink, duration=duration,
                hold_after_arrival=hold if hold is not None else cfg.mavlink.hold_after_arrival)
    cfg = replace(cfg, mavlink=m)
    report, _, _ = fly(tmp, cfg, manoeuvre_stub(stub, turns, rate), wall_limit=wall_limit)
    return report, events(tmp)


def _tracks(tlog: Path, evs: list[dict], follower=2, leader=1):
    eng = next(e for e in evs if e["kind"] == "engagement")
    data = {leader: [], follower: []}
    unix = {}
    with TlogReader(tlog, types=["GLOBAL_POSITION_INT", "SYSTEM_TIME"]) as reader:
        for _, m in reader:
            sid = m.get_srcSystem()
            if m.get_srcComponent() != 1 or sid not in data:
                continue
            if m.get_type() == "SYSTEM_TIME":
                unix[sid] = m.time_unix_usec / 1e6 - m.time_boot_ms / 1e3
            else:
                data[sid].append((m.time_boot_ms / 1e3, m.lat * 1e-7, m.lon * 1e-7,
                                  m.alt * 1e-3, m.vx * 0.01, m.vy * 0.01))
    frame = LocalFrame(eng["frame_lat0"], eng["frame_lon0"], eng["frame_alt0"])
    out = {}
    for sid, rows in data.items():
        a = np.array(sorted(rows))
        n, e, _ = frame.to_ned(a[:, 1], a[:, 2], a[:, 3])
        out[sid] = (a[:, 0], n, e, np.unwrap(np.arctan2(a[:, 5], a[:, 4])))
    # the leader's boot clock onto the follower's through SYSTEM_TIME, as the service does
    shift = unix[follower] - unix[leader]
    return eng, out[leader], out[follower], shift


def rotating_slot_errors(tlog: Path, evs: list[dict], t_from: float, t_to: float):
    """(times, slot errors) of the follower's recorded positions in [t_from, t_to] (follower
    boot time), the slot f_c behind and l_c right of the leader's recorded position at the
    same instant, rotated with the leader's recorded course over ground."""
    eng, (tl, ln, le, lc), (tf, fn, fe, _), shift = _tracks(tlog, evs)
    keep = (tf >= t_from) & (tf <= t_to) & (tf + shift >= tl[0]) & (tf + shift <= tl[-1])
    t = tf[keep]
    at = t + shift
    n, e, chi = np.interp(at, tl, ln), np.interp(at, tl, le), np.interp(at, tl, lc)
    fc, lat = eng["forward_clearance"], eng["lateral_clearance"]
    sn = n - fc * np.cos(chi) - lat * np.sin(chi)
    se = e - fc * np.sin(chi) + lat * np.cos(chi)
    return t, np.hypot(fn[keep] - sn, fe[keep] - se)


def first_arrival(tlog: Path, evs: list[dict], eps: float, hold: float = 1.0) -> float | None:
    """The arrival from the recorded positions (s after the engagement's start): the first
    crossing of eps by the distance to the rotating slot after which it stays below 2 eps for
    `hold` (the core's definition, engagement.py _arrival_test). The distance is averaged over
    1 s first: GLOBAL_POSITION_INT quantises positions to ~1 cm and the leader's velocity to
    1 cm/s (0.05 deg of course, 3 cm at the slot), and on the exponential's tail the distance
    shrinks by only a few cm/s."""
    eng = next(e for e in evs if e["kind"] == "engagement")
    t, d = rotating_slot_errors(tlog, evs, eng["t0"], math.inf)
    width = max(1, int(round(1.0 / float(np.median(np.diff(t))))))
    d = np.convolve(d, np.ones(width) / width, mode="same")
    for i in np.nonzero((d[1:] < eps) & (d[:-1] >= eps))[0] + 1:
        held = (t >= t[i]) & (t <= t[i] + hold)
        if t[-1] >= t[i] + hold and float(d[held].max()) <= 2.0 * eps:
            frac = (d[i - 1] - eps) / (d[i - 1] - d[i])
            return float(t[i - 1] + frac * (t[i] - t[i - 1]) - eng["t0"])
    return None


def slot_error_at(tlog: Path, evs: list[dict], after_start: float) -> float:
    """The recorded distance to the rotating slot `after_start` s after the engagement's start
    (averaged over the 1 s around it, for the quantisation)."""
    eng = next(e for e in evs if e["kind"] == "engagement")
    at = eng["t0"] + after_start
    t, d = rotating_slot_errors(tlog, evs, at - 0.5, at + 0.5)
    return float(d.mean())
