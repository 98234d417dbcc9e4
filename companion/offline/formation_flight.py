"""A formation flown offline through the live coordinator (guidance.md sections 11-12).

`fly_formation` is what `companion run` does with `[[followers]]`, without the network: one
`fleet.Fleet` (the pure coordinator the service drives) fed on one telemetry timeline, every
follower the stub's Beard-McLain fixed-wing model (sitl_stub/models/fixed_wing.py) flying the
Fleet's setpoints, the leader the scripted `[leader] turns` (guidance/leader.py, the stub's own
key and meaning). So a formation through a leader turn is reproducible offline: the slots
rotating with the leader's course, every manoeuvre re-plan made for the whole formation with
its separation re-checked (Fleet `_formation_replan`), the slip if any, and the separation
measured on the flown tracks, not taken from the plan.

Pure: no sockets, no clocks; the only time is the simulated one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from companion.core.engagement import (
    EngagementSettings,
    FollowerFix,
    FollowerMode,
    FollowerWind,
    LeaderFix,
    ModeCommand,
    Notice,
    Setpoint,
)
from companion.core.estimator import Fix
from companion.core.fleet import Fleet, FleetState, Member, Replanned, Reposition
from companion.guidance.formation import LEADER, FollowerSpec, FormationSettings
from companion.guidance.frame import EngagementFrame
from companion.guidance.leader import LeaderTrack
from companion.guidance.scenario import Scenario
from companion.guidance.separation import SeparationReport, Track, separation
from sitl_stub.models.fixed_wing import (
    CourseReference,
    FixedWingCommand,
    FixedWingParams,
    FixedWingState,
    step,
)

PHYSICS_DT = 0.01  # s, the stub's physics step
HOLD_AFTER_ARRIVAL = 10.0  # s of station keeping flown after the last arrival
ALTITUDE = 100.0  # m, every vehicle (separation is planar)


@dataclass(frozen=True)
class FlownFollower:
    """One follower's flight in the formation frame (X along the leader's initial course)."""

    sysid: int
    name: str
    x: np.ndarray
    y: np.ndarray
    slot_x: np.ndarray  # its slot, rotating with the leader's course (slot_frame = "leader")
    slot_y: np.ndarray
    arrival: float | None  # s from the start (the core's own arrival test)
    summary: dict  # the core's summary (the run/demo keys)

    @property
    def slot_error(self) -> np.ndarray:
        return np.hypot(self.slot_x - self.x, self.slot_y - self.y)


@dataclass(frozen=True)
class FormationFlight:
    t: np.ndarray
    leader_x: np.ndarray
    leader_y: np.ndarray
    leader_course_deg: np.ndarray  # relative to the initial course, clockwise
    followers: tuple[FlownFollower, ...]
    separation: SeparationReport  # measured on the flown tracks, every pair and the leader
    arrival_due: float | None  # the common absolute instant at the end (after any slip)
    requested_arrival: float | None  # the instant the start plan asked for
    replans: tuple[Replanned, ...]
    notices: tuple[tuple[int | None, Notice], ...]
    summary: dict  # Fleet.summary()

    def tracks(self) -> list[Track]:
        return [Track(LEADER, self.leader_x, self.leader_y)] + [
            Track(f.name, f.x, f.y) for f in self.followers
        ]

    def slot_error_after_arrival(self) -> dict[int, tuple[float, float]]:
        """(RMS, max) of each follower's error to its rotating slot after its arrival."""
        out = {}
        for f in self.followers:
            if f.arrival is None:
                continue
            e = f.slot_error[self.t >= f.arrival]
            if e.size:
                out[f.sysid] = (float(np.sqrt(np.mean(e * e))), float(np.max(e)))
        return out


def _orbit(state: FixedWingState, centre: tuple[float, float], radius: float,
           heading_gain: float) -> float:
    """Course for a loiter round `centre` (clockwise, as ArduPlane's default): the tangent,
    led by what the first-order course hold lags on the circle (turn rate v / R times its
    time constant 1 / b), plus a correction on the distance to the circle."""
    dn, de = state.north - centre[0], state.east - centre[1]
    d = math.hypot(dn, de)
    bearing_out = math.atan2(de, dn)
    r = max(radius, 1.0)
    lead = state.airspeed / r / heading_gain
    return bearing_out + math.pi / 2.0 + lead + math.atan(2.0 * (d - radius) / r)


def fly_formation(
    scenario: Scenario,
    specs: Sequence[FollowerSpec],
    formation: FormationSettings,
    rate_hz: float = 20.0,
    t_end: float | None = None,
) -> FormationFlight:
    """Fly the formation: the leader from (leader_x0, leader_y0) of `scenario`'s frame with
    its scripted turns, each follower from its (x0, y0) in that frame, heading
    initial_heading_deg (default: the leader's course) at initial_speed (default: the
    leader's), all through one `Fleet` with takeover (every follower switched together)."""
    s, g = scenario, scenario.guidance
    chi0 = math.radians(s.leader_course_deg)
    frame = EngagementFrame(0.0, 0.0, chi0)
    leader = LeaderTrack(s.leader_x0, s.leader_y0, s.leader_speed, s.leader_turns,
                         s.leader_turn_rate_deg_s)
    wind = (s.wind_north, s.wind_east)
    members = [Member(sp.sysid, sp.forward_clearance, sp.lateral_clearance, sp.limits)
               for sp in specs]
    settings = EngagementSettings(rate_hz=rate_hz, takeover=True, leader_timeout=5.0,
                                  follower_timeout=5.0)
    fleet = Fleet(s, members, formation, settings)
    states: dict[int, FixedWingState] = {}
    params: dict[int, FixedWingParams] = {}
    for sp in specs:
        n, e = frame.to_local(sp.x0, sp.y0)
        lim = sp.limits
        heading = math.radians(lim.initial_heading_deg) if lim.initial_heading_deg is not None \
            else chi0
        speed = lim.initial_speed if lim.initial_speed is not None else s.leader_speed
        speed = min(max(speed, lim.stall_speed), lim.max_speed)
        states[sp.sysid] = FixedWingState(n, e, -ALTITUDE, heading, speed)
        params[sp.sysid] = FixedWingParams(
            min_turn_radius=lim.min_turn_radius, stall_speed=lim.stall_speed,
            max_speed=lim.max_speed, heading_gain=g.heading_gain, airspeed_gain=g.airspeed_gain,
        )
    # Until the Fleet commands it, each follower holds what it was doing.
    commands = {
        sysid: FixedWingCommand(st.heading, st.airspeed, ALTITUDE, CourseReference.HEADING)
        for sysid, st in states.items()
    }
    loiters: dict[int, tuple[float, float, float]] = {}

    def leader_fix(t: float) -> Fix:
        x, y, vx, vy, _, _ = leader.state(t)
        n, e = frame.to_local(x, y)
        vn, ve = frame.vector_to_local(vx, vy)
        return Fix(t, n, e, -ALTITUDE, vn, ve)

    def follower_fix(sysid: int, t: float) -> Fix:
        st = states[sysid]
        return Fix(t, st.north, st.east, st.down, *st.ground_velocity(*wind))

    tick = 1.0 / rate_hz
    notices: list[tuple[int | None, Notice]] = []

    def act(outputs) -> None:
        for sysid, o in outputs:
            if isinstance(o, Setpoint) and sysid not in loiters:
                commands[sysid] = FixedWingCommand(math.radians(o.course_deg), o.airspeed,
                                                   ALTITUDE, CourseReference.COURSE)
            elif isinstance(o, Reposition):
                loiters[sysid] = (o.north, o.east, o.radius)
            elif isinstance(o, ModeCommand) and o.mode != "GUIDED":
                st = states[sysid]  # LOITER/RTL offline: circle where it is
                loiters.setdefault(sysid, (st.north, st.east, 60.0))
            elif isinstance(o, Notice):
                notices.append((sysid, o))

    # The leader has flown a second before the start; every follower is in AUTO until the
    # formation takes it over (Fleet: one plan, then every follower switched to GUIDED).
    for i in range(-int(rate_hz), 0):
        act(fleet.handle(LeaderFix(leader_fix(i * tick))))
    for sysid in states:
        act(fleet.follower(sysid, FollowerMode(-tick, "AUTO", True)))
        act(fleet.follower(sysid, FollowerWind(-tick, *wind)))
    horizon = t_end
    rows_t, rows_l, rows_f = [], [], {sysid: [] for sysid in states}
    steps = max(1, round(tick / PHYSICS_DT))
    dt = tick / steps
    i_tick = 0
    last_arrival = None
    while True:
        t = i_tick * tick
        act(fleet.handle(LeaderFix(leader_fix(t))))
        for sysid in states:
            act(fleet.follower(sysid, FollowerFix(follower_fix(sysid, t))))
        for sysid, mode in [(m, fleet.followers[m].mode) for m in states]:
            # The autopilot switches as asked (ACKed at once, as ArduPilot's DO_SET_MODE).
            if mode != "GUIDED" and fleet.state is FleetState.TAKEOVER:
                act(fleet.follower(sysid, FollowerMode(t, "GUIDED", True)))
        rows_t.append(t)
        x_l, y_l, *_rest, chi, _ = leader.state(t)
        rows_l.append((x_l, y_l, chi))
        for sysid, st in states.items():
            x, y = frame.to_frame(st.north, st.east)
            rows_f[sysid].append((x, y))
        for sysid in states:
            cmd = commands[sysid]
            if sysid in loiters:
                n0, e0, r = loiters[sysid]
                course = _orbit(states[sysid], (n0, e0), r, g.heading_gain)
                cmd = FixedWingCommand(course, states[sysid].airspeed, ALTITUDE,
                                       CourseReference.COURSE)
            for _ in range(steps):
                states[sysid] = step(states[sysid], cmd, params[sysid], dt, *wind)
        i_tick += 1
        arrivals = [f.core.engaged.arrival if f.core.engaged else None
                    for f in fleet.followers.values()]
        if horizon is None and fleet.arrival_due is not None:
            horizon = 2.0 * fleet.arrival_due + 60.0
        if all(a is not None for a in arrivals) and last_arrival is None:
            last_arrival = max(arrivals)
        t_next = i_tick * tick
        if last_arrival is not None and t_end is None and t_next > last_arrival + \
                HOLD_AFTER_ARRIVAL:
            break
        if fleet.done:
            break  # ended, and any separated loiters watched for LOITER_WATCH_S
        if horizon is not None and t_next > horizon:
            break
        if horizon is None and t_next > 600.0:
            break  # never planned (refused): nothing more to fly
    t = np.array(rows_t)
    lead = np.array(rows_l)
    followers = []
    for sp in specs:
        xy = np.array(rows_f[sp.sysid])
        core = fleet.followers[sp.sysid].core
        fc, lc = core.scenario.forward_clearance, core.scenario.lateral_clearance
        slots = np.array([leader.slot(ti, fc, lc, True) for ti in t])
        eng = core.engaged
        followers.append(FlownFollower(
            sp.sysid, sp.name, xy[:, 0], xy[:, 1], slots[:, 0], slots[:, 1],
            eng.arrival if eng is not None else None, core.summary(),
        ))
    tracks = [Track(LEADER, lead[:, 0], lead[:, 1])] + [Track(f.name, f.x, f.y)
                                                          for f in followers]
    # Before the formation is released every follower flies on as it came: that part is no
    # business of the formation's separation (the start plan is checked from the release on).
    start = fleet.release_time if fleet.release_time is not None else 0.0
    keep = t >= start
    rep = separation(t[keep], [replace(tr, x=tr.x[keep], y=tr.y[keep]) for tr in tracks],
                     formation.min_separation)
    requested = (fleet.release_time + fleet.engagement_time
                 if fleet.release_time is not None and fleet.engagement_time is not None
                 else None)
    return FormationFlight(
        t, lead[:, 0], lead[:, 1], np.degrees(lead[:, 2]), tuple(followers), rep,
        fleet.arrival_due, requested, tuple(fleet.replans), tuple(notices), fleet.summary(),
    )
