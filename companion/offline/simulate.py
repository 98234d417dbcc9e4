"""Offline closed-loop simulation: no network, no clock but the simulated one.

Three followers:
- `ideal`: the ideal dynamics [22]-[23], integrated in closed form (speed.error_after is the
  exact solution), with the spatial path [1] followed exactly;
- `kinematic`: the airframe `follower.model` names (companion/offline/airframe.py): sitl_stub's
  Beard-McLain fixed-wing model (the very model the stub flies over MAVLink) fed course and
  airspeed, or its multirotor fed the velocity setpoints, steered by the service's engagement
  core with wind, [39]-[50];
- `lee`: the comparison method of Lee et al. (constant speed, heading from cross-track error,
  proportional heading-rate loop), on the same airframe model.

Arrival (closing distance < eps_p) is located inside the step, never on the sample grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.config import ConfigError
from companion.core.engagement import (
    Engagement,
    EngagementSettings,
    FollowerFix,
    FollowerMode,
    FollowerWind,
    LeaderFix,
    Notice,
    Setpoint,
    Transition,
)
from companion.core.estimator import Fix
from companion.guidance.frame import EngagementFrame
from companion.guidance.law import TrackPath, airspeed_for_ground_velocity, track_command
from companion.guidance.leader import LeaderTrack
from companion.guidance.path import curvature, lateral, slope
from companion.guidance.plan import Plan
from companion.guidance.roots import brent_root
from companion.guidance.speed import along_track_speed, error_after, path_speed
from companion.offline.airframe import Multirotor, airframe_for
from sitl_stub.models.fixed_wing import CourseReference, FixedWingCommand

PHYSICS_DT = 0.01  # s; the stub's physics step too
HOLD_AFTER_ARRIVAL = 10.0  # s of station keeping simulated after arrival


@dataclass(frozen=True)
class Trace:
    """Time series in the engagement frame (un-mirrored), one row per sample."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    leader_x: np.ndarray
    leader_y: np.ndarray
    heading_deg: np.ndarray  # psi in the frame, clockwise from +Y
    speed: np.ndarray  # follower ground speed
    v_fx: np.ndarray
    along_track_error: np.ndarray
    curvature: np.ndarray
    turn_rate_deg_s: np.ndarray
    lateral_accel: np.ndarray
    longitudinal_accel: np.ndarray
    closing_distance: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class SimulationResult:
    model: str
    guidance: str
    k: float | None
    engagement_time: float | None
    reached: bool
    engagement_time_actual: float | None
    terminal_distance: float
    max_curvature: float
    max_turn_rate_deg_s: float
    min_speed: float
    max_speed: float
    min_obstacle_clearance: float | None
    trace: Trace
    track_line_time: float | None = None  # first |y_f - y| < eps_p (Lee has no slot control)
    events: tuple = ()  # the engagement core's Transitions and Notices (kinematic model)
    core: dict | None = None  # the engagement core's own summary (kinematic model)
    airframe: str | None = None  # follower.model flown by the kinematic model; None: ideal

    @property
    def engagement_time_error_s(self) -> float | None:
        if self.engagement_time_actual is None or self.engagement_time is None:
            return None
        return self.engagement_time_actual - self.engagement_time

    @property
    def engagement_time_error_pct(self) -> float | None:
        """e_t = 100 (t_f,actual - t_f) / t_f [50]."""
        err = self.engagement_time_error_s
        if err is None or not self.engagement_time:
            return None
        return 100.0 * err / self.engagement_time

    def summary(self) -> dict:
        def num(v):
            return None if v is None or not math.isfinite(v) else float(v)

        return {
            "model": self.model,
            "guidance": self.guidance,
            "airframe": self.airframe,
            "k": num(self.k),
            "engagement_time": num(self.engagement_time),
            "reached": self.reached,
            "engagement_time_actual": num(self.engagement_time_actual),
            "engagement_time_error_s": num(self.engagement_time_error_s),
            "engagement_time_error_pct": num(self.engagement_time_error_pct),
            "terminal_distance": num(self.terminal_distance),
            "max_curvature": num(self.max_curvature),
            "max_turn_rate_deg_s": num(self.max_turn_rate_deg_s),
            "min_speed": num(self.min_speed),
            "max_speed": num(self.max_speed),
            "min_obstacle_clearance": num(self.min_obstacle_clearance),
            "track_line_time": num(self.track_line_time),
            # A manoeuvring leader (guidance.md section 12): the core's re-plans and slip, and
            # its own slot error after arrival (the trace's closing_distance is the simulator's)
            "arrival_slip_s": num(self.core["arrival_slip_s"]) if self.core else None,
            "replans": self.core["replans"] if self.core else None,
            "slot_error_rms": num(self.core["slot_error_rms"]) if self.core else None,
            "slot_error_max": num(self.core["slot_error_max"]) if self.core else None,
            "slot_limit": self.core["slot_limit"] if self.core else None,
        }


def _obstacle_clearance(plan: Plan, x: np.ndarray, y: np.ndarray) -> float | None:
    obstacles = plan.scenario.obstacles
    if not obstacles:
        return None
    return float(min(np.min(np.hypot(x - o.x, y - o.y)) - o.radius for o in obstacles))


def _first_crossing(t: np.ndarray, d: np.ndarray, eps: float, refine) -> float | None:
    """First time d < eps: bracketed on the samples, then solved inside that step."""
    below = np.nonzero(d < eps)[0]
    if below.size == 0:
        return None
    i = int(below[0])
    if i == 0:
        return float(t[0])
    return refine(float(t[i - 1]), float(t[i]))


# ----------------------------------------------------------------------------- ideal


def simulate_ideal(
    plan: Plan, sample_dt: float = 0.01, t_end: float | None = None
) -> SimulationResult:
    """The ideal follower of [22]-[23]: x from the exact error solution, y = y(x) from [1]."""
    s, g = plan.scenario, plan.scenario.guidance
    leader = plan.leader
    eps, fc, y_f = g.position_tolerance, s.forward_clearance, plan.y_final
    r, kv = g.speed_advantage, g.kv
    k = plan.k if plan.k is not None else math.inf
    e0 = s.leader_x0 - fc
    t_plan = plan.engagement_time or 0.0
    horizon = t_end if t_end is not None else t_plan + HOLD_AFTER_ARRIVAL

    def state(t):
        travel = leader.x(t) - leader.x0
        e = error_after(e0, travel, r, kv)
        x = leader.x(t) - fc - e
        y = lateral(x, k, y_f) if math.isfinite(k) else np.full_like(np.asarray(x), y_f)
        return e, x, y

    def closing(t: float) -> float:
        e, _, y = state(t)
        return float(np.hypot(e, y_f - y))

    n = int(math.ceil(horizon / sample_dt)) + 1
    t = np.linspace(0.0, horizon, n)
    e, x, y = state(t)
    d = np.hypot(e, y_f - y)
    arrival = _first_crossing(
        t, d, eps, lambda a, b: brent_root(lambda tt: closing(tt) - eps, a, b, xtol=1e-13)
    )
    v_l = leader.velocity(t)
    v_fx = along_track_speed(e, v_l, r, kv)
    dydx = slope(x, k, y_f) if math.isfinite(k) else np.zeros_like(x)
    speed = path_speed(v_fx, dydx)
    kappa = curvature(x, k, y_f) if math.isfinite(k) else np.zeros_like(x)
    # psi' = (y'/k) v_fx / (1 + y'^2): the path angle's rate as the follower runs along x.
    turn = (dydx / k) * v_fx / (1.0 + dydx**2) if math.isfinite(k) else np.zeros_like(x)
    heading = 90.0 - np.degrees(np.arctan(dydx))
    trace = Trace(
        t=t,
        x=x,
        y=y,
        leader_x=leader.x(t),
        leader_y=np.full_like(t, s.leader_y0),
        heading_deg=heading,
        speed=speed,
        v_fx=v_fx,
        along_track_error=e,
        curvature=kappa,
        turn_rate_deg_s=np.degrees(turn),
        lateral_accel=speed * turn,
        longitudinal_accel=np.gradient(speed, t),
        closing_distance=d,
    )
    # Curvature is a property of the path over x in [0, x_end]: sample it densely there.
    x_dense = np.linspace(0.0, float(x[-1]), 20001)
    c_dense = curvature(x_dense, k, y_f) if math.isfinite(k) else np.zeros(1)
    return SimulationResult(
        model="ideal",
        guidance="track",
        k=plan.k,
        engagement_time=plan.engagement_time,
        reached=arrival is not None,
        engagement_time_actual=arrival,
        terminal_distance=float(d[-1]) if arrival is None else closing(arrival),
        max_curvature=float(np.max(c_dense)),
        max_turn_rate_deg_s=float(np.max(np.abs(np.degrees(turn)))),
        min_speed=float(np.min(speed)),
        max_speed=float(np.max(speed)),
        min_obstacle_clearance=_obstacle_clearance(plan, x, y),
        trace=trace,
    )


# ------------------------------------------------------------------------- kinematic


def _crossing_in_step(p0: tuple[float, float], p1: tuple[float, float], eps: float) -> float:
    """Fraction s in [0, 1] where |p0 + s (p1 - p0)| = eps (relative position linear in-step)."""
    dx, dy = p1[0] - p0[0], p1[1] - p0[1]
    a = dx * dx + dy * dy
    b = 2.0 * (p0[0] * dx + p0[1] * dy)
    c = p0[0] ** 2 + p0[1] ** 2 - eps * eps
    if a <= 0.0:
        return 1.0
    disc = max(b * b - 4.0 * a * c, 0.0)
    return min(max((-b - math.sqrt(disc)) / (2.0 * a), 0.0), 1.0)


def simulate_kinematic(
    plan: Plan,
    rate_hz: float = 20.0,
    t_end: float | None = None,
    guidance: str = "track",
) -> SimulationResult:
    """Closed loop on the Beard-McLain model with wind [39]-[50], or on the multirotor.

    The guidance runs at rate_hz with its command held between ticks (as over MAVLink); the
    airframe (`follower.model`, companion/offline/airframe.py) integrates at PHYSICS_DT.
    `guidance="lee"` flies Lee et al.'s law instead (a heading law: the fixed wing only).
    """
    s, g, f = plan.scenario, plan.scenario.guidance, plan.scenario.follower
    leader = plan.leader
    eps, fc, y_f = g.position_tolerance, s.forward_clearance, plan.y_final
    lee = guidance == "lee"
    wind_n, wind_e = (0.0, 0.0) if lee else (s.wind_north, s.wind_east)
    frame = EngagementFrame(0.0, 0.0, math.radians(s.leader_course_deg))
    if lee and f.model != "fixed_wing":
        raise ConfigError("follower.model", f.model, 'Lee et al.\'s law flies "fixed_wing" only')
    airframe = airframe_for(f, g, g.lee_kp if lee else None)
    # The fixed wing is steered by airspeed, the multirotor by ground velocity: its start
    # speed is the ground speed the path needs, and it may be anything down to a hover.
    over_ground = isinstance(airframe, Multirotor)
    k = plan.k if plan.k is not None else 1e9
    path = TrackPath(k, y_f)
    t_plan = plan.engagement_time if plan.engagement_time is not None else 100.0
    horizon = t_end if t_end is not None else (2.0 * t_plan + 30.0 if lee else t_plan * 1.5 + 30.0)

    lee_speed = g.lee_speed if g.lee_speed is not None else s.leader_speed
    if lee:
        psi0 = math.pi / 2.0 - math.atan(y_f / g.lee_k)
        heading0 = frame.psi_to_geographic(psi0)
        speed0 = lee_speed
    else:
        psi_path = math.pi / 2.0 - math.atan(y_f / k)
        heading0 = (
            math.radians(f.initial_heading_deg)
            if f.initial_heading_deg is not None
            else frame.psi_to_geographic(psi_path)
        )
        if f.initial_speed is not None:
            speed0 = f.initial_speed
        else:
            cmd0 = track_command(
                path,
                0.0,
                0.0,
                leader.x0 - fc,
                s.leader_speed,
                g.speed_advantage,
                g.kv,
                g.lead_distance,
            )
            speed0 = cmd0.ground_speed if over_ground else airspeed_for_ground_velocity(
                cmd0.ground_speed, frame.psi_to_geographic(cmd0.course), wind_n, wind_e
            )
    state = airframe.start(heading0, speed0, 100.0)
    state0 = state
    speed0 = state.airspeed if not over_ground else math.hypot(*state.ground_velocity(0, 0))

    tick = 1.0 / rate_hz
    steps_per_tick = max(1, round(tick / PHYSICS_DT))
    dt = tick / steps_per_tick
    n_ticks = int(math.ceil(horizon / tick))
    rows: list[tuple] = []
    arrival = None
    track_line_time = None

    # A leader flying [leader] turns (guidance/leader.py, the stub's own schedule); without
    # turns the straight (or accelerating) line of the plan, exactly as before.
    track = (
        LeaderTrack(s.leader_x0, s.leader_y0, s.leader_speed, s.leader_turns,
                    s.leader_turn_rate_deg_s)
        if s.leader_turns and not lee
        else None
    )
    rotating = g.slot_frame == "leader"

    def leader_xy(t: float) -> tuple[float, float]:
        if track is None:
            return leader.x(t), s.leader_y0
        x_l, y_l, *_ = track.state(t)
        return x_l, y_l

    def slot_xy(t: float) -> tuple[float, float]:
        if track is None:
            return leader.x(t) - fc, y_f
        return track.slot(t, fc, s.lateral_clearance, rotating)

    def leader_fix(t: float) -> Fix:
        if track is None:
            n, e = frame.to_local(leader.x(t), s.leader_y0)
            vn, ve = frame.vector_to_local(leader.velocity(t), 0.0)
        else:
            x_l, y_l, v_x, v_y, _, _ = track.state(t)
            n, e = frame.to_local(x_l, y_l)
            vn, ve = frame.vector_to_local(v_x, v_y)
        return Fix(t, n, e, -100.0, vn, ve)

    def frame_state(st):
        x, y = frame.to_frame(st.north, st.east)
        vn, ve = st.ground_velocity(wind_n, wind_e)
        vx, vy = frame.vector_to_frame(vn, ve)
        return x, y, vx, vy

    events: list = []
    core = None
    if not lee:
        # The service's own engagement core, fed as the live service feeds it: the leader has
        # been flying for a second before the start, the follower is already in GUIDED.
        core = Engagement(
            s, EngagementSettings(rate_hz=rate_hz, leader_timeout=5.0, follower_timeout=5.0)
        )
        for i in range(-int(rate_hz), 0):
            core.handle(LeaderFix(leader_fix(i * tick)))
        core.handle(FollowerMode(-tick, "GUIDED", True))
        core.handle(FollowerWind(-tick, wind_n, wind_e))
    t = 0.0
    x, y, vx, vy = frame_state(state)
    command = None
    va_cmd = speed0
    vg_cmd = speed0
    course_cmd_psi = math.atan2(vx, vy)
    for i_tick in range(n_ticks):
        t = i_tick * tick
        x_d = leader.x(t) - fc
        if lee:
            gamma_c = math.atan((y_f - y) / g.lee_k)
            course_cmd_psi = math.pi / 2.0 - gamma_c
            command = FixedWingCommand(
                frame.psi_to_geographic(course_cmd_psi), lee_speed, 100.0, CourseReference.HEADING
            )
            vg_cmd, va_cmd, v_fx_cmd, err = lee_speed, lee_speed, lee_speed, x_d - x
        else:
            follower_fix = Fix(
                t, state.north, state.east, state.down, *state.ground_velocity(wind_n, wind_e)
            )
            outputs = core.handle(LeaderFix(leader_fix(t))) + core.handle(FollowerFix(follower_fix))
            for out in outputs:
                if isinstance(out, Setpoint):
                    course_geo = math.radians(out.course_deg)
                    course_cmd_psi = frame.geographic_to_psi(course_geo)
                    vg_cmd, va_cmd = out.ground_speed, out.airspeed
                    v_fx_cmd = vg_cmd * math.sin(course_cmd_psi)
                    err = out.along_track_error
                    command = airframe.command(out)
                elif isinstance(out, Transition | Notice):
                    events.append(out)
            if command is None:
                raise RuntimeError(f"the engagement core did not engage: {events}")
        for j in range(steps_per_tick):
            t0 = t + j * dt
            sx, sy = slot_xy(t0)
            prev = (sx - x, sy - y)
            prev_y = y
            state = airframe.step(state, command, dt, wind_n, wind_e)
            x, y, vx, vy = frame_state(state)
            t1 = t0 + dt
            sx, sy = slot_xy(t1)
            cur = (sx - x, sy - y)
            if track_line_time is None and track is None and abs(y_f - y) < eps:
                frac = (abs(y_f - prev_y) - eps) / max(abs(y_f - prev_y) - abs(y_f - y), 1e-300)
                track_line_time = t0 + min(max(frac, 0.0), 1.0) * dt
            if arrival is None and math.hypot(*cur) < eps:
                arrival = t0 + _crossing_in_step(prev, cur, eps) * dt
        slot_error = math.hypot(*cur)
        lx_now, ly_now = leader_xy(t + tick)
        rows.append(
            (
                t + tick,
                x,
                y,
                lx_now,
                math.atan2(vx, vy),
                math.hypot(vx, vy),
                vx,
                x_d - x,
                math.degrees(state.turn_rate),
                state.airspeed,
                va_cmd,
                vg_cmd,
                course_cmd_psi,
                v_fx_cmd,
                err,
                ly_now,
                slot_error,
            )
        )
        if arrival is not None and t + tick > arrival + HOLD_AFTER_ARRIVAL and t_end is None:
            break

    a = np.array(rows)
    t_arr = np.concatenate([[0.0], a[:, 0]])
    # The first row is the start state, before any command.
    x0, y0, vx0, vy0 = frame_state(state0)

    def col(i, first):
        return np.concatenate([[first], a[:, i]])

    xs, ys = col(1, 0.0), col(2, 0.0)
    lx = col(3, leader.x0)
    ly = col(15, s.leader_y0)
    course = np.unwrap(col(4, math.atan2(vx0, vy0)))
    vg = col(5, math.hypot(vx0, vy0))
    vfx = col(6, vx0)
    turn = col(8, 0.0)
    course_rate = np.gradient(course, t_arr)
    if over_ground:
        # A multirotor's heading is only where it faces (its yaw swings at up to 90 deg/s
        # while the path barely bends): its turn is the rate of its course over ground.
        turn = np.degrees(course_rate)
    kappa = np.abs(course_rate) / np.maximum(vg, 1e-6)
    d = np.hypot(lx - fc - xs, y_f - ys) if track is None else col(16, math.hypot(*slot_xy(0.0)))
    trace = Trace(
        t=t_arr,
        x=xs,
        y=ys,
        leader_x=lx,
        leader_y=ly,
        heading_deg=np.degrees(course),
        speed=vg,
        v_fx=vfx,
        along_track_error=lx - fc - xs if track is None else col(14, 0.0),
        curvature=kappa,
        turn_rate_deg_s=turn,
        lateral_accel=vg * course_rate,
        longitudinal_accel=np.gradient(vg, t_arr),
        closing_distance=d,
        extra={
            "airspeed": col(9, state0.airspeed),
            "airspeed_cmd": col(10, speed0),
            "groundspeed_cmd": col(11, vg[0]),
            "course_cmd_deg": np.degrees(col(12, course[0])),
            "v_fx_cmd": col(13, vfx[0]),
        },
    )
    return SimulationResult(
        model="kinematic",
        guidance=guidance,
        k=g.lee_k if lee else plan.k,
        engagement_time=None if lee else plan.engagement_time,
        reached=arrival is not None,
        engagement_time_actual=arrival,
        terminal_distance=float(d[-1]) if arrival is None else eps,
        max_curvature=float(np.max(kappa[1:])) if len(kappa) > 1 else 0.0,
        max_turn_rate_deg_s=float(np.max(np.abs(turn))),
        min_speed=float(np.min(vg)),
        max_speed=float(np.max(vg)),
        min_obstacle_clearance=_obstacle_clearance(plan, xs, ys),
        trace=trace,
        track_line_time=track_line_time,
        events=tuple(events),
        core=core.summary() if core is not None else None,
        airframe=airframe.name,
    )


def simulate(
    plan: Plan, model: str = "ideal", guidance: str = "track", rate_hz: float = 20.0
) -> SimulationResult:
    if plan.scenario.leader_turns and (model == "ideal" or guidance == "lee"):
        # The ideal follower and Lee's law fly a fixed line; a turning leader is followed by
        # the engagement core only (guidance.md section 12).
        raise ConfigError(
            "leader.turns",
            [[t.time, t.course_change_deg] for t in plan.scenario.leader_turns],
            "flown with --model kinematic and --guidance track only",
        )
    if guidance == "lee":
        return simulate_kinematic(plan, rate_hz=rate_hz, guidance="lee")
    if model == "ideal":
        return simulate_ideal(plan)
    return simulate_kinematic(plan, rate_hz=rate_hz)
