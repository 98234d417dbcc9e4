"""The engagement: a sans-I/O state machine, fed telemetry events, returning actions.

Like h11's Connection: no sockets, no clocks. Every input carries its telemetry time on the
master timeline (clock.py); every output is a value the caller turns into MAVLink. The same
object serves live flight, tlog replay (fed the recorded states) and sped-up simulation.

States (every transition is an Event with its reason):

    WAITING --fresh telemetry, plan feasible--> READY --follower in GUIDED--> ENGAGING
    ENGAGING --closing distance < eps_p--> IN_FORMATION (station keeping, same law)
    any active state --leader silent > leader_timeout--> dead reckoning (still ENGAGING or
        IN_FORMATION, the leader's last course and speed held); after failsafe_hold more
        --> FAILSAFE (failsafe_action commanded, nothing more sent)
    any --follower leaves GUIDED / stop / refused--> ENDED

Defaults, and why (ArduPilot / PX4 / MAVSDK precedent):
- leader_timeout 1 s: ArduPilot AP_Follow drops a target after 3 s (AP_FOLLOW_TIMEOUT_MS);
  PX4 FollowTarget after 2.5 s; we start dead reckoning sooner and give up at 1 + 3 s, which
  matches AP_Follow's total.
- follower_timeout 1 s: MAVSDK reports a system lost after 3 s without HEARTBEAT; we stop
  commanding faster because the setpoints depend on the follower's position.
- rate 20 Hz: above ArduCopter's 3 s GUID_TIMEOUT by a wide margin and PX4 offboard's 2 Hz
  minimum (COM_OF_LOSS_T 1 s), at the stream rate ArduPilot sends POSITION at (SRx_POSITION).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import NamedTuple

from companion.core.estimator import Fix, LineEstimate, LineFit, TurnFit, line_fit_reading
from companion.guidance.frame import EngagementFrame
from companion.guidance.law import (
    TrackPath,
    airspeed_for_ground_velocity,
    pursuit_corrected_k,
    track_command_on,
)
from companion.guidance.obstacles import Obstacle, reanchored_allowed
from companion.guidance.plan import Plan, make_plan
from companion.guidance.scenario import Scenario
from companion.guidance.slot import rotating_slot, slot_limits, station_keeping_velocity
from companion.guidance.turn_in import MIN_TURN_DEG, TurnIn, predict_turn, wrap


def earliest_after(times, t: float) -> float | None:
    """The earliest member of an interval set at or after t (else the latest before it)."""
    after = [max(lo, t) for lo, hi in times.intervals if hi >= t]
    if after:
        return min(after)
    best = times.nearest(t)
    return None if math.isnan(best) else best


def slip_target(achievable, earliest: float) -> float:
    """Where to aim when the arrival must slip to `earliest` (the earliest achievable instant
    after the one asked for): a path at its limits (k at a bound) is not flown to the second
    by an airframe with lag, so a little after it when that is achievable too."""
    later = earliest + max(SLIP_MARGIN_S, SLIP_MARGIN * earliest)
    return later if achievable.contains(later) else earliest


def _has_after(plan: Plan, t: float) -> bool:
    """Whether the plan's achievable set holds an instant at or after t."""
    return any(hi >= t for _, hi in plan.feasible_engagement_time.intervals)


def _geometry(plan: Plan) -> dict:
    """Where the leader was, seen from the follower at the start (engagement frame, m)."""
    sc = plan.scenario
    return {"leader_x0": sc.leader_x0, "leader_y0": sc.leader_y0, "y_final": plan.y_final,
            "k": plan.k, "leader_speed": sc.leader_speed}


def _held_velocity(fixes: list[Fix]) -> tuple[float, float] | None:
    """Least-squares ground velocity (north, east) through fixes; None for fewer than three
    or no time spread."""
    n = len(fixes)
    if n < 3:
        return None
    t0 = fixes[0].time
    st = stt = sn = se = stn = ste = 0.0
    for fx in fixes:
        t = fx.time - t0
        st += t
        stt += t * t
        sn += fx.north
        se += fx.east
        stn += t * fx.north
        ste += t * fx.east
    det = n * stt - st * st
    if det <= 1e-12:
        return None
    return (n * stn - st * sn) / det, (n * ste - st * se) / det


class State(Enum):
    WAITING = "waiting"
    READY = "ready"
    ENGAGING = "engaging"
    IN_FORMATION = "in_formation"
    FAILSAFE = "failsafe"
    ENDED = "ended"


ACTIVE = (State.ENGAGING, State.IN_FORMATION)

# Plausibility bounds on telemetry (what no small UAV reports). 300 m/s is beyond any airframe
# this tool drives; 1,000 km is far beyond any telemetry radio's range from the local origin;
# time_boot_ms is a uint32 of milliseconds (49.7 days), so |t| beyond 1e7 s is no boot time.
MAX_SPEED = 300.0  # m/s
MAX_RANGE = 1.0e6  # m from the local origin
MAX_TELEMETRY_TIME = 1.0e7  # s
MAX_WIND = 60.0  # m/s; ArduPilot's EKF wind states are limited well below this
JUMP_SLACK = 5.0  # m: GPS glitches and quantisation between two fixes
# When a manoeuvre makes the arrival instant unachievable, aim this much after the earliest
# achievable one (a path at its limits is not flown to the second by an airframe with lag).
SLIP_MARGIN_S = 1.0  # s
SLIP_MARGIN = 0.01  # of the time left
# At most two manoeuvre re-plans a second: a steady 3 deg/s turn crosses the 2 deg threshold
# every 0.67 s, and a noisy or hostile leader stream must not make every tick a re-plan.
MIN_REPLAN_INTERVAL_S = 0.5
SETTLING_REPLANS = 3  # re-plans, one fit window apart, once a leader manoeuvre has ended
# The re-anchored k' = run / ln(gap / eps_p) (guidance.md section 10) is 0 / 0 as t -> t_f:
# in the last second it is computed no more, and the last one is flown to the end.
REANCHOR_HOLD_S = 1.0  # telemetry seconds before t_f
HALF_PI = math.pi / 2.0
TWO_PI = 2.0 * math.pi


def implausible(who: str, fix: Fix, previous: Fix | None) -> str | None:
    """Why a fix is rejected, or None: what no aircraft reports (NaN/inf, positions beyond
    telemetry range, speeds and jumps faster than an aircraft flies). The jump test runs
    against the newest fix whichever way the time difference points: a late, duplicated or
    back-dated datagram is checked like any other, so no arbitrary position reaches the
    leader's line fit. Pure: a formation judges a leader fix once for all its cores."""
    t, north, east = fix.time, fix.north, fix.east
    # The usual case in one expression: every number in range, so finite (NaN fails every
    # comparison, and no speed with an inf or NaN component is <= MAX_SPEED). Else the
    # tests one by one, which name the reason.
    if not (
        -MAX_TELEMETRY_TIME <= t <= MAX_TELEMETRY_TIME
        and -MAX_RANGE <= north <= MAX_RANGE
        and -MAX_RANGE <= east <= MAX_RANGE
        and -MAX_RANGE <= fix.down <= MAX_RANGE
        and math.hypot(fix.v_north, fix.v_east, fix.v_down) <= MAX_SPEED
    ):
        why = _implausible_values(who, fix)
        if why is not None:
            return why
    if previous is not None:
        dt = abs(t - previous.time)
        jump = math.hypot(north - previous.north, east - previous.east)
        if jump > MAX_SPEED * dt + JUMP_SLACK:
            return f"{who}_jump"
    return None


def _implausible_values(who: str, fix: Fix) -> str | None:
    """implausible's value tests one by one: finite, in range, no faster than MAX_SPEED."""
    isfinite = math.isfinite
    if not (
        isfinite(fix.time)
        and isfinite(fix.north)
        and isfinite(fix.east)
        and isfinite(fix.down)
        and isfinite(fix.v_north)
        and isfinite(fix.v_east)
        and isfinite(fix.v_down)
    ):
        return f"{who}_not_finite"
    if (
        abs(fix.time) > MAX_TELEMETRY_TIME
        or max(abs(fix.north), abs(fix.east), abs(fix.down)) > MAX_RANGE
    ):
        return f"{who}_out_of_range"
    if math.hypot(fix.v_north, fix.v_east, fix.v_down) > MAX_SPEED:
        return f"{who}_speed"
    return None


@dataclass(frozen=True)
class EngagementSettings:
    rate_hz: float = 20.0
    takeover: bool = False
    leader_timeout: float = 1.0
    failsafe_hold: float = 3.0
    follower_timeout: float = 1.0
    failsafe_action: str = "LOITER"
    exit_action: str = "LOITER"
    altitude: float | None = None  # m up from the local origin; None: the follower's at start
    hold_after_arrival: float | None = None
    min_leader_fixes: int = 5
    altitude_gain: float = 0.5  # 1/s; ArduCopter's default position-z P gain is 1.0
    max_climb: float = 3.0  # m/s; ArduCopter WPNAV_SPEED_UP default 2.5 m/s
    max_telemetry_lag: float = math.inf  # s of telemetry time; beyond it nothing is commanded


def settings_from_config(cfg) -> EngagementSettings:
    """The core's settings from a Config's [mavlink] section (one place: service and replay)."""
    m = cfg.mavlink
    return EngagementSettings(
        rate_hz=m.rate_hz,
        takeover=m.takeover,
        leader_timeout=m.leader_timeout,
        failsafe_hold=m.failsafe_hold,
        follower_timeout=m.follower_timeout,
        failsafe_action=m.failsafe_action,
        exit_action=m.exit_action,
        altitude=m.altitude,
        hold_after_arrival=m.hold_after_arrival,
        max_telemetry_lag=m.max_telemetry_lag,
    )


# ---------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class LeaderFix:
    fix: Fix


@dataclass(frozen=True)
class SharedLeaderFix:
    """A leader fix already judged and added to a leader fit this core shares with others
    (fleet.Fleet: one estimate for the formation, fitted once per fix, not once per core).
    `rejected`: the reason it was refused (`implausible`), counted by every core as its own
    LeaderFix would have been; None: it is in the shared fit."""

    fix: Fix
    rejected: str | None = None


@dataclass(frozen=True)
class FollowerFix:
    fix: Fix


@dataclass(frozen=True)
class FollowerMode:
    time: float
    mode: str
    armed: bool


@dataclass(frozen=True)
class FollowerWind:
    time: float
    north: float  # air-mass velocity, m/s
    east: float


@dataclass(frozen=True)
class LinkLag:
    """How old the telemetry of one link is on arrival (telemetry seconds), measured by the
    I/O layer (TIMESYNC round trips); the core decides what that lag allows."""

    time: float
    link: str  # "leader" or "follower"
    lag: float


@dataclass(frozen=True)
class Tick:
    """Time passes without telemetry (a watchdog); `time` is the clock's estimate."""

    time: float


@dataclass(frozen=True)
class Stop:
    time: float
    reason: str


# --------------------------------------------------------------------------- outputs


class Setpoint(NamedTuple):
    """Desired motion of the follower, in both forms the output profiles need (a named tuple:
    one per tick, and cheaper to build than a frozen dataclass)."""

    time: float
    v_north: float
    v_east: float
    v_down: float
    course_deg: float  # over ground, geographic
    ground_speed: float
    airspeed: float  # from the wind triangle [47]-[48]
    altitude: float  # m up from the local origin
    along_track_error: float
    cross_track_error: float
    closing_distance: float


@dataclass(frozen=True)
class ModeCommand:
    time: float
    mode: str
    reason: str


@dataclass(frozen=True)
class Notice:
    """Something to tell the operator (console, event log, GCS STATUSTEXT)."""

    time: float
    severity: str  # "info", "warning", "critical" (MAV_SEVERITY names)
    text: str


@dataclass(frozen=True)
class Transition:
    time: float
    old: State
    new: State
    reason: str


Output = Setpoint | ModeCommand | Notice | Transition

# Setpoint(*fields) without the generated __new__'s Python frame (one per tick)
_new_setpoint = tuple.__new__


@dataclass(frozen=True)
class Status:
    """For the live status line and the final summary."""

    state: State
    time: float
    elapsed: float | None
    time_to_go: float | None
    closing_distance: float | None
    follower_speed: float | None
    leader_speed: float | None
    leader_dead_reckoning: bool


@dataclass(frozen=True)
class ReplanCandidate:
    """A manoeuvre re-plan made at `time` for `left` s to go, not yet flown."""

    time: float
    left: float
    plan: Plan
    frame: EngagementFrame
    scenario: Scenario  # what `plan` was made from (speed limits possibly relaxed)
    flat: bool  # the new track line passes through the follower: no path, the X axis
    notices: tuple = ()


class _TickConstants(NamedTuple):
    """What the guidance tick needs of one plan and its frame, computed once per re-plan."""

    plan: Plan
    frame: EngagementFrame
    origin_north: float
    origin_east: float
    cos: float  # of the frame's leader course (frame.to_frame's rotation)
    sin: float
    leader_course: float  # rad, the frame's
    plan_course: float  # rad, the plan's leader course (the manoeuvre test's reference)
    forward_clearance: float
    reanchor: bool  # guidance.replan with k not fixed by the operator
    obstacles: tuple[Obstacle, ...]
    exact: bool  # obstacle_test == "exact"


@dataclass
class _Engaged:
    t0: float  # the engagement's start instant; the arrival is due at t0 + engagement_time
    plan: Plan
    frame: EngagementFrame
    path: TrackPath
    altitude: float
    engagement_time: float  # s from t0: the planned path's t_f plus any turn-in
    turn: TurnIn | None = None  # flown first, from t0 to t0 + turn.duration
    path_start: float = 0.0  # when the path (plan, frame) takes over from the turn
    turn_duration: float = 0.0
    start_plan: Plan | None = None  # the plan from where the follower was at t0 (no turn)
    candidate: float | None = None  # first crossing of eps_p, not yet held
    hold_fixes: list[tuple[Fix, float]] = field(default_factory=list)  # (fix, distance)
    candidate_min: float = math.inf
    passes: int = 0  # crossings of the slot that did not hold
    arrival: float | None = None
    min_distance: float = math.inf
    distance_at_tf: float | None = None
    max_turn_rate: float = 0.0  # deg/s, of the follower's course over ground
    min_speed: float = math.inf
    max_speed: float = 0.0
    min_clearance: float = math.inf
    last_course: tuple[float, float] | None = None  # (time, rad)
    last_distance: tuple[float, float] | None = None  # (time, closing distance)
    slip: float = 0.0  # s the arrival moved past the instant asked for (re-plans)
    replans: int = 0  # plans made after the start (turn-in end, leader manoeuvres)
    last_manoeuvre: float = -math.inf  # when the manoeuvre test last fired
    manoeuvring: bool = False  # re-planned on a manoeuvre, not yet on its final course
    settling: int = 0  # re-plans made since the manoeuvre ended
    limits_noted: bool = False
    on_slot: bool = False  # station keeping on the rotating slot (the leader manoeuvred)
    k_ratio: float | None = None  # last tick's pursuit-corrected k' / k' (a warm start)
    reanchored_k: float | None = None  # the k last flown re-anchored (kept past t_f)
    slot_n: int = 0  # station keeping on the rotating slot: samples, sum of squares, max
    slot_sq: float = 0.0
    slot_max: float = 0.0
    slot_limit: str | None = None  # the first limit the slot's own motion broke
    slot_limited_max: float = 0.0  # the largest slot error while a limit was broken
    notices: list = field(default_factory=list)  # to emit with the next setpoint
    constants: _TickConstants | None = None  # the tick's per-plan numbers (Engagement._constants)


@dataclass
class Engagement:
    """Feed events with `handle`; act on what it returns."""

    scenario: Scenario
    settings: EngagementSettings = field(default_factory=EngagementSettings)

    def __post_init__(self) -> None:
        self.state = State.WAITING
        self.leader = TurnFit(window=2.0)  # a line while straight, an arc on a turn (section 12)
        # Arrival is judged on the follower's fitted track: GLOBAL_POSITION_INT is quantised to
        # 1e-7 deg (~1 cm), and the first dip of a noisy distance under eps_p comes early.
        # Deferred: its sums are brought up to date only when the fit is used (near the slot).
        self.follower_fit = LineFit(window=3.0, deferred=True)
        self.follower: Fix | None = None
        self.mode: str | None = None
        self.armed = False
        self.wind = (0.0, 0.0)
        self.engaged: _Engaged | None = None
        self.preview: Plan | None = None
        self.refusal: str | None = None
        self.end_reason: str | None = None
        self._last_setpoint = -math.inf
        self._dead_reckoning = False
        self._takeover_sent = False
        self._now = 0.0
        self.setpoints_sent = 0
        self.rejected: dict[str, int] = {}
        self.lag: dict[str, float] = {}
        self.max_lag: dict[str, float] = {}
        self._lag_warned = False
        self._lag_since: float | None = None
        self.start_notes: list[str] = []
        # Obstacles are given in the engagement frame at the start (guidance.md section 1);
        # every later frame (after the turn-in, after a leader manoeuvre) sees them moved.
        self._obstacle_frame: EngagementFrame | None = None
        # A formation (fleet.Fleet) makes every manoeuvre re-plan itself, all followers together
        # with their separation re-checked: replanner(core, now, why) -> outputs.
        self.replanner = None

    # ------------------------------------------------------------------ entry point

    def handle(self, event) -> list[Output]:
        out: list[Output] = []
        if isinstance(event, LeaderFix):
            fix, leader = event.fix, self.leader
            if self._plausible("leader", fix, leader.latest):
                leader.add(fix)
                if self._dead_reckoning and self.state in ACTIVE:
                    self._dead_reckoning = False
                    out.append(Notice(fix.time, "info", "leader telemetry regained"))
        elif isinstance(event, SharedLeaderFix):
            # Judged and added once for every core that shares self.leader: the same
            # counts and notice as the LeaderFix branch above, without the fit's work.
            if event.rejected is not None:
                self._reject(event.rejected)
            elif self._dead_reckoning and self.state in ACTIVE:
                self._dead_reckoning = False
                out.append(Notice(event.fix.time, "info", "leader telemetry regained"))
        elif isinstance(event, FollowerFix):
            fix, previous = event.fix, self.follower
            if not self._plausible("follower", fix, previous):
                return out
            if previous is not None and fix.time <= previous.time:
                self._reject("follower_old")
                return out
            self.follower = fix
            self.follower_fit.add(fix)
            if fix.time > self._now:  # max(self._now, time)
                self._now = fix.time
            return self._step(fix.time)  # a new list: the tick's outputs
        elif isinstance(event, FollowerMode):
            out += self._on_mode(event)
        elif isinstance(event, FollowerWind):
            if self._plausible_wind(event):
                self.wind = (event.north, event.east)
        elif isinstance(event, Tick):
            if not math.isfinite(event.time) or abs(event.time) > MAX_TELEMETRY_TIME:
                self._reject("tick_not_finite")
                return out
            self._now = max(self._now, event.time)
            out += self._watchdog(event.time)
        elif isinstance(event, LinkLag):
            out += self._on_lag(event)
        elif isinstance(event, Stop):
            out += self._stop(event.time, event.reason)
        return out

    # -------------------------------------------------------------------- internals

    def _reject(self, why: str) -> None:
        self.rejected[why] = self.rejected.get(why, 0) + 1

    def _plausible(self, who: str, fix: Fix, previous: Fix | None) -> bool:
        """`implausible`, the reason counted."""
        why = implausible(who, fix, previous)
        if why is None:
            return True
        self._reject(why)
        return False

    def _plausible_wind(self, ev: FollowerWind) -> bool:
        """Wind gets the same treatment as positions: finite and within what a small UAV can
        report and still fly in (ArduPilot's WIND message carries its EKF estimate)."""
        if not (math.isfinite(ev.north) and math.isfinite(ev.east) and math.isfinite(ev.time)):
            self._reject("wind_not_finite")
            return False
        if math.hypot(ev.north, ev.east) > MAX_WIND:
            self._reject("wind_implausible")
            return False
        return True

    def _lag_exceeded(self) -> tuple[str, float] | None:
        limit = self.settings.max_telemetry_lag
        for link, lag in self.lag.items():
            if lag > limit:
                return link, lag
        return None

    def _on_lag(self, ev: LinkLag) -> list[Output]:
        """With seconds of lag the closed loop cannot be stable (it acts on where the vehicles
        were): past max_telemetry_lag the engagement does not start, and once engaged, a lag
        that stays past it for failsafe_hold (as a silent leader is given) ends in
        failsafe_action rather than flying blind."""
        if not math.isfinite(ev.lag) or ev.lag < 0.0:
            self._reject("lag_not_finite")
            return []
        self.lag[ev.link] = ev.lag
        self.max_lag[ev.link] = max(self.max_lag.get(ev.link, 0.0), ev.lag)
        over = self._lag_exceeded()
        if over is None:
            out: list[Output] = []
            if self._lag_warned:
                out.append(Notice(ev.time, "info", "telemetry lag back within max_telemetry_lag"))
            self._lag_warned, self._lag_since = False, None
            return out
        link, lag = over
        reason = (
            f"telemetry lag {lag:.2f} s on the {link} link exceeds max_telemetry_lag "
            f"{self.settings.max_telemetry_lag:g} s"
        )
        if self._lag_since is None:
            self._lag_since = ev.time
        if self.state in ACTIVE and ev.time - self._lag_since >= self.settings.failsafe_hold:
            action = self.settings.failsafe_action
            out = [Notice(ev.time, "critical", f"{reason}: failsafe {action}")]
            if action != "none":
                out.append(ModeCommand(ev.time, action, reason))
            self.end_reason = f"failsafe: {reason}"
            return out + self._go(State.FAILSAFE, ev.time, self.end_reason)
        if not self._lag_warned and self.state in (State.WAITING, State.READY, *ACTIVE):
            self._lag_warned = True
            what = "not starting" if self.state not in ACTIVE else (
                f"failsafe in {self.settings.failsafe_hold:g} s unless it recovers"
            )
            return [Notice(ev.time, "warning", f"{reason}: {what}")]
        return []

    def _go(self, new: State, time: float, reason: str) -> list[Output]:
        old, self.state = self.state, new
        return [Transition(time, old, new, reason)]

    @property
    def _slot_rotates(self) -> bool:
        return self.scenario.guidance.slot_frame == "leader"

    def _leader_age(self, now: float) -> float:
        latest = self.leader.latest
        return math.inf if latest is None else now - latest.time

    def _scenario_now(
        self,
        now: float,
        at: tuple[float, float] | None = None,
        engagement_time: float | str | None = None,
    ) -> tuple[Scenario, EngagementFrame, LineEstimate] | None:
        """The planning problem if the path started at time `now` with the follower at `at`
        (north, east; default: where it is), guidance.md section 1."""
        est = self.leader.estimate(now)
        if est is None or self.follower is None or not 0.5 <= est.speed <= MAX_SPEED:
            return None
        north, east = at if at is not None else (self.follower.north, self.follower.east)
        frame = EngagementFrame(north, east, est.course)
        x_l, y_l = frame.to_frame(est.north, est.east)
        s = replace(
            self.scenario,
            leader_x0=x_l,
            leader_y0=y_l,
            leader_speed=est.speed,
            leader_accel=0.0,
            leader_course_deg=math.degrees(est.course),
        )
        if self._obstacle_frame is not None and s.obstacles:
            s = replace(s, obstacles=tuple(self._moved(o, frame) for o in s.obstacles))
        if engagement_time is not None:
            s = replace(s, engagement_time=engagement_time)
        return s, frame, est

    def _moved(self, o: Obstacle, frame: EngagementFrame) -> Obstacle:
        """An obstacle of the start's frame in `frame`."""
        north, east = self._obstacle_frame.to_local(o.x, o.y)
        x, y = frame.to_frame(north, east)
        return Obstacle(x, y, o.radius)

    def _plan_with_turn(self, now: float):
        """Plan on what the follower is doing: from its measured course and speed, with the
        turn onto the path's initial heading (turn_in.py) flown first and the path planned
        from the turn's end for the time left to the same arrival instant. Returns
        (plan, frame, turn or None, note, straight plan) or None when there is nothing to plan
        on."""
        made = self._scenario_now(now)
        if made is None:
            return None
        s, frame, _ = made
        self._obstacle_frame = frame
        plan = make_plan(s)
        f = self.follower
        speed = math.hypot(f.v_north, f.v_east)
        if speed < 1.0:
            note = "follower nearly stationary: planned from its position"
            return plan, frame, None, note, plan
        course0 = math.atan2(f.v_east, f.v_north)
        note = (
            f"planned from the follower's measured course {math.degrees(course0) % 360:.1f} deg "
            f"and {speed:.1f} m/s"
        )
        if not plan.feasible or plan.initial_heading_deg is None:
            return plan, frame, None, note, plan
        requested = self.scenario.engagement_time
        t_f0 = plan.engagement_time
        radius = self.scenario.follower.min_turn_radius
        straight = (plan, frame)
        turn = None
        for _ in range(4):  # psi_0 depends on k, k on the time left after the turn
            target = math.radians(plan.initial_heading_deg)
            if abs(math.degrees(wrap(target - course0))) <= MIN_TURN_DEG:
                break
            turn = predict_turn(course0, target, speed, radius)
            left = "min" if requested == "min" else t_f0 - turn.duration
            if left != "min" and left <= 0.0:
                break
            made = self._scenario_now(
                now + turn.duration, (f.north + turn.d_north, f.east + turn.d_east), left
            )
            if made is None:
                return None
            s, frame, _ = made
            plan = make_plan(s)
            if not plan.feasible or plan.initial_heading_deg is None:
                break
            new_target = math.radians(plan.initial_heading_deg)
            if abs(wrap(new_target - target)) < math.radians(0.01):
                turn = predict_turn(course0, new_target, speed, radius)
                break
        if turn is not None and not plan.feasible:
            # After the turn the asked time is not achievable (an obstacle's gap moves with the
            # start), though it is from here: fly the plan from here and let the pursuit law
            # turn, as the offline simulator does; the arrival may be late by about the turn.
            plan, frame = straight
            note += (
                f": the {turn.duration:.1f} s turn onto the path is not planned (after it "
                f"t_f is not achievable); arrival may be late by up to that"
            )
            return plan, frame, None, note, plan
        if turn is not None:
            note += f": {turn.duration:.1f} s turn of {turn.angle_deg:+.1f} deg onto the path first"
        return plan, frame, turn, note, straight[0]

    def _on_mode(self, ev: FollowerMode) -> list[Output]:
        out: list[Output] = []
        previous, self.mode, self.armed = self.mode, ev.mode, ev.armed
        if self.state in ACTIVE and ev.mode != "GUIDED":
            self.end_reason = f"follower left GUIDED (now {ev.mode}); not taking it back"
            out.append(Notice(ev.time, "warning", self.end_reason))
            out += self._go(State.ENDED, ev.time, self.end_reason)
        elif self.state is State.READY and ev.mode == "GUIDED" and previous != "GUIDED":
            out += self._engage(ev.time)
        elif self.state is State.READY and ev.mode == "GUIDED" and self._takeover_sent:
            out += self._engage(ev.time)
        return out

    def _engage(self, now: float) -> list[Output]:
        if self._lag_exceeded() is not None:
            return []
        made = self._plan_with_turn(now)
        if made is None:
            return []
        plan, frame, turn, note, start_plan = made
        if not plan.feasible:
            if turn is not None:
                plan = replace(
                    plan,
                    refusal=f"{plan.refusal} (after a {turn.duration:.1f} s turn onto the path)",
                )
            return self._refuse(now, plan)
        s = plan.scenario
        altitude = self.settings.altitude
        if altitude is None:
            altitude = -self.follower.down
        path = TrackPath(plan.k if plan.k is not None else 1e12, plan.y_final)
        t_turn = turn.duration if turn is not None else 0.0
        t_f = t_turn + (plan.engagement_time or 0.0)
        if turn is not None and self.scenario.engagement_time != "min":
            # The absolute instant asked for is what is kept (the iteration leaves ~1e-4 s).
            t_f = float(self.scenario.engagement_time)
        self.engaged = _Engaged(
            now, plan, frame, path, altitude, t_f, turn=turn, path_start=now + t_turn,
            turn_duration=t_turn, start_plan=start_plan,
        )
        self.start_notes.append(note)
        out = self._go(
            State.ENGAGING,
            now,
            (
                f"engaging: t_f {t_f:.2f} s, k {plan.k or math.inf:.2f} m, "
                f"leader at ({s.leader_x0:.1f}, {s.leader_y0:.1f}) m, {s.leader_speed:.2f} m/s"
            ),
        )
        out.append(Notice(now, "info", note))
        out.append(Notice(now, "info", f"formation in {t_f:.1f} s"))
        return out + self._setpoint(now)

    def _end_turn(self, eng: _Engaged, now: float) -> list[Output]:
        """The turn is flown: plan again from where the follower really is (the autopilot's
        turn is no perfect arc, and the wind drifts it)."""
        eng.turn = None
        return self._replan(eng, now, "after the turn-in", manoeuvre=False)

    def _manoeuvre(
        self, eng: _Engaged, est: LineEstimate, c: _TickConstants | None = None
    ) -> str | None:
        """The manoeuvre test of guidance.md section 12: the leader's course or speed changed
        by more than manoeuvre_course_deg / manoeuvre_speed since the last plan."""
        g = self.scenario.guidance
        s = eng.plan.scenario
        # Every tick before the arrival: est.course, est.speed and turn_in.wrap inlined, the
        # plan's course in radians kept with the plan (_constants).
        if c is None:
            c = self._constants(eng)
        d = math.atan2(est.v_east, est.v_north) - c.plan_course
        d = (d + math.pi) % TWO_PI - math.pi
        d_course = math.degrees(math.pi if d == -math.pi else d)
        d_speed = math.hypot(est.v_north, est.v_east) - s.leader_speed
        if abs(d_course) > g.manoeuvre_course_deg or abs(d_speed) > g.manoeuvre_speed:
            return f"leader manoeuvre (course {d_course:+.1f} deg, speed {d_speed:+.2f} m/s)"
        return None

    def replan_candidate(
        self, now: float, left: float, why: str, at: tuple[float, float] | None = None
    ) -> ReplanCandidate | None:
        """The manoeuvre re-plan of guidance.md section 12 for `left` s to go, from the follower
        at `at` (north, east; default: its last fix), NOT adopted: the single follower adopts it
        at once (`_replan`), a formation first re-checks every follower's separation
        (fleet.Fleet). None when there is nothing to plan on."""
        made = self._scenario_now(now, at=at, engagement_time=left)
        if made is None:
            return None
        s, frame, _ = made
        eng = self.engaged
        if s.guidance.k is not None:
            # A fixed k fixed the instant at the start; after a manoeuvre the instant fixes k.
            s = replace(s, guidance=replace(s.guidance, k=None))
        plan = make_plan(s)
        notes: list[Output] = []
        flat = abs(plan.y_final) <= s.guidance.position_tolerance
        if not flat and not plan.feasible and not _has_after(plan, left):
            # Mid-flight the speed bounds of the start ([35]-[38], v_max) can fail for every
            # k that is not early (on the inside of a turn the rotating slot drops back past
            # the follower, and [19] asks for less than stall speed). The law clamps its speed
            # to the limits anyway: plan without them rather than arrive early or keep a stale
            # frame; the turn-radius, heading and obstacle limits stay checked.
            loose = replace(s, follower=replace(s.follower, stall_speed=0.0, max_speed=MAX_SPEED))
            relaxed = make_plan(loose)
            if relaxed.feasible or _has_after(relaxed, left):
                s, plan = loose, relaxed
                if eng is not None and not eng.limits_noted:
                    eng.limits_noted = True
                    notes.append(
                        Notice(now, "warning", f"{why}: the follower's speed limits bind "
                               "for now; flying the limited law toward the same instant")
                    )
        return ReplanCandidate(now, left, plan, frame, s, flat, tuple(notes))

    def adopt_plan(self, candidate: ReplanCandidate, slip: float = 0.0) -> None:
        """Fly `candidate` (its plan, frame and path) from its instant; `slip` s later than the
        instant it was planned for (already in candidate.plan)."""
        eng = self.engaged
        plan = candidate.plan
        eng.engagement_time += slip
        eng.slip += slip
        eng.plan, eng.frame, eng.path_start = plan, candidate.frame, candidate.time
        k = 1e12 if candidate.flat or plan.k is None else plan.k
        eng.path = TrackPath(k, plan.y_final)
        # A k' re-anchored on the old track line says nothing of the new path: until one is
        # re-anchored on this one, the last second before t_f flies the new path itself.
        eng.reanchored_k = None
        eng.replans += 1

    def _replan(
        self, eng: _Engaged, now: float, why: str, manoeuvre: bool = True
    ) -> list[Output]:
        """Plan again for the time left to the same ABSOLUTE arrival instant t0 + t_f: a new
        frame with its origin at the follower and X along the leader's current course (the
        instantaneous track line of guidance.md section 12; the path is re-anchored where the
        follower is, section 10), k by Algorithm 1 with every limit and obstacle re-checked.
        If that instant is no longer achievable, fly the earliest achievable one after it and
        say by how much the arrival slips (kept in the summary's arrival_slip_s). In a
        formation the manoeuvre re-plan is the formation's (`replanner`, fleet.Fleet)."""
        if manoeuvre and self.replanner is not None:
            return self.replanner(self, now, why)
        left = eng.t0 + eng.engagement_time - now
        if manoeuvre:
            cand = self.replan_candidate(now, left, why)
            if cand is None:
                return []
            plan, s, out = cand.plan, cand.scenario, list(cand.notices)
            if cand.flat:
                # The new track line passes through the follower: the path is the X axis and
                # only the speed profile acts, which sets its own time (guidance.md section 1).
                # Fly it in the new frame toward the same instant; the next re-plan has a path.
                self.adopt_plan(cand)
                return out
        else:
            made = self._scenario_now(now, engagement_time=left)
            if made is None:
                return []
            s, frame, _ = made
            plan = make_plan(s)
            out = []
            cand = ReplanCandidate(now, left, plan, frame, s,
                                   abs(plan.y_final) <= s.guidance.position_tolerance, ())
            if cand.flat:
                self.adopt_plan(cand)
                return out
        if not plan.feasible and not manoeuvre:
            # After the turn-in: the start's plan (made from the predicted end of the turn and
            # checked against every limit and obstacle) is still the one to fly. The follower
            # is within a few metres of that point and the obstacle-checked re-anchoring
            # (section 10) absorbs the difference; a slip is for a leader that changed what it
            # does, not for the turn's few metres (paper Case 3 at 200 s: +0.04 % kept this
            # way, an 8 s slip otherwise).
            out.append(Notice(now, "info", f"{why}: the same instant is not achievable from "
                              "exactly here; keeping the plan made at the start"))
            return out
        slip = 0.0
        if not plan.feasible:
            fallback = earliest_after(plan.feasible_engagement_time, left)
            if fallback is None:
                return out  # keep the plan there is
            if manoeuvre and fallback > left:
                fallback = slip_target(plan.feasible_engagement_time, fallback)
            plan = make_plan(replace(s, engagement_time=fallback))
            if not plan.feasible:
                return out
            slip = fallback - left
            out.append(
                Notice(
                    now,
                    "warning",
                    f"{why}, arrival moves {slip:+.2f} s (now due "
                    f"{eng.engagement_time + slip:.2f} s after the start)",
                )
            )
        self.adopt_plan(replace(cand, plan=plan), slip)
        return out

    def _refuse(self, now: float, plan: Plan) -> list[Output]:
        self.refusal = plan.refusal
        self.preview = plan
        self.end_reason = f"refused: {plan.refusal}"
        return [Notice(now, "critical", self.end_reason)] + self._go(
            State.ENDED, now, self.end_reason
        )

    def _step(self, now: float) -> list[Output]:
        st = self.state
        if st in ACTIVE:  # the guidance tick, first: it is what runs on nearly every fix
            out = self._watchdog(now)
            if self.state in ACTIVE:
                out += self._setpoint(now)
            return out
        if st is State.WAITING:
            # Fresh telemetry means the follower's HEARTBEAT too: its mode decides what starts
            # the engagement, and its type which mode numbers to send.
            if self.mode is None:
                return []
            if len(self.leader) >= self.settings.min_leader_fixes and self._leader_age(now) < (
                self.settings.leader_timeout
            ):
                made = self._scenario_now(now)
                if made is None:
                    return []
                plan = make_plan(made[0])
                self.preview = plan
                if not plan.feasible:
                    return self._refuse(now, plan)
                out = self._go(
                    State.READY,
                    now,
                    (
                        f"ready: plan feasible (t_f {plan.engagement_time:.2f} s, achievable "
                        f"{plan.feasible_engagement_time.describe(' s')})"
                    ),
                )
                if self.mode == "GUIDED" and not self.settings.takeover:
                    return out + self._engage(now)
                if self.settings.takeover:
                    self._takeover_sent = True
                    out.append(ModeCommand(now, "GUIDED", "takeover = true"))
                    if self.mode == "GUIDED":
                        out += self._engage(now)
                return out
            return []
        if st is State.READY and self.mode == "GUIDED":
            # The start was held (telemetry lag, no leader estimate): try again.
            return self._engage(now)
        return []

    def _watchdog(self, now: float) -> list[Output]:
        out: list[Output] = []
        if self.state in ACTIVE:
            latest = self.leader.latest  # (_leader_age, inlined: this runs every tick)
            age = math.inf if latest is None else now - latest.time
            s = self.settings
            if age > s.leader_timeout + s.failsafe_hold:
                action = s.failsafe_action
                reason = f"leader telemetry lost for {age:.1f} s"
                out.append(Notice(now, "critical", f"{reason}: failsafe {action}"))
                if action != "none":
                    out.append(ModeCommand(now, action, reason))
                self.end_reason = f"failsafe: {reason}"
                out += self._go(State.FAILSAFE, now, self.end_reason)
            elif age > s.leader_timeout and not self._dead_reckoning:
                self._dead_reckoning = True
                out.append(
                    Notice(
                        now,
                        "warning",
                        f"leader telemetry {age:.1f} s old: holding its last course and speed",
                    )
                )
            if self.state in ACTIVE and self.follower is not None:
                f_age = now - self.follower.time
                if f_age > s.follower_timeout:
                    self.end_reason = (
                        f"follower telemetry lost for {f_age:.1f} s: stopped commanding"
                    )
                    out.append(Notice(now, "critical", self.end_reason))
                    out += self._go(State.ENDED, now, self.end_reason)
        return out

    def _constants(self, eng: _Engaged) -> _TickConstants:
        """The tick's per-plan numbers, made again only when a re-plan changes the plan or
        the frame (the cached value is keyed on both)."""
        c = eng.constants
        if c is not None and c.plan is eng.plan and c.frame is eng.frame:
            return c
        s, frame = eng.plan.scenario, eng.frame
        g = s.guidance
        c = _TickConstants(
            eng.plan,
            frame,
            frame.origin_north,
            frame.origin_east,
            math.cos(frame.leader_course),
            math.sin(frame.leader_course),
            frame.leader_course,
            math.radians(s.leader_course_deg),
            s.forward_clearance,
            g.replan and g.k is None,  # a k given by the operator is flown as given (sweeps)
            s.obstacles,
            g.obstacle_test == "exact",
        )
        eng.constants = c
        return c

    def _setpoint(self, now: float) -> list[Output]:
        # The guidance tick: it runs on every follower fix, so it is written for its cost
        # (tests/benchmarks/bench_guidance.py): the frame's rotation and the plan's numbers come
        # from _constants, the law takes the path as numbers (no TrackPath built per tick), and
        # min/max and small helpers are inlined with the same expressions in the same order as
        # the functions they stand for (frame.py, law.py): the setpoints are the same to the bit
        # (tests/benchmarks/setpoint_digest.py).
        eng, f = self.engaged, self.follower
        if eng is None or f is None or now - self._last_setpoint < 0.999 / self.settings.rate_hz:
            return []
        est = self.leader.estimate(now)
        if est is None:
            return []
        out: list[Output] = []
        c = self._constants(eng)  # made again below after a re-plan
        if eng.turn is not None and now >= eng.path_start:
            out += self._end_turn(eng, now)
            c = self._constants(eng)
        elif (
            eng.turn is None
            and eng.arrival is None
            and self.scenario.guidance.slot_frame == "leader"  # (_slot_rotates)
        ):
            why = self._manoeuvre(eng, est, c)
            if why is not None and now - eng.last_manoeuvre < MIN_REPLAN_INTERVAL_S:
                why = None  # bounded cost: a re-plan is milliseconds (more among obstacles)
                held = True
            else:
                held = False
            if why is not None:
                if not eng.manoeuvring:
                    out.append(Notice(now, "info", f"{why}: re-planning along its course"))
                eng.manoeuvring = True
                eng.last_manoeuvre = now
                out += self._replan(eng, now, why)
                c = self._constants(eng)
            elif (
                not held
                and eng.manoeuvring
                and est.course_rate == 0.0
                and now - eng.last_manoeuvre >= self.leader.window
            ):
                # The manoeuvre is over (straight again): plan on its final course and speed,
                # which the last re-plan missed by up to the manoeuvre thresholds; and again a
                # window later, when the line fit's window holds no arc any more. A course
                # 0.006 deg off moves the track line 5 cm over 500 m.
                eng.last_manoeuvre = now
                eng.settling += 1
                if eng.settling >= SETTLING_REPLANS:
                    eng.manoeuvring, eng.settling = False, 0
                out += self._replan(eng, now, "after the leader's manoeuvre")
                c = self._constants(eng)
        g = c.plan.scenario.guidance
        fl = self.scenario.follower  # the true limits (a re-plan may have relaxed its own)
        cos_l, sin_l = c.cos, c.sin
        # frame.to_frame / vector_to_frame with the rotation computed once per frame
        dn, de = f.north - c.origin_north, f.east - c.origin_east
        x, y = dn * cos_l + de * sin_l, dn * sin_l - de * cos_l
        x_l = (est.north - c.origin_north) * cos_l + (est.east - c.origin_east) * sin_l
        v_l = est.v_north * cos_l + est.v_east * sin_l
        x_d = x_l - c.forward_clearance
        y_f = c.plan.y_final
        t_plan = eng.t0 + eng.engagement_time
        eps = g.position_tolerance
        path = eng.path
        k, y_path, x0, y0 = path.k, path.y_final, path.x0, path.y0
        speed = math.hypot(f.v_north, f.v_east)  # the follower's, over ground
        if c.reanchor and eng.turn is None and eng.arrival is None and abs(y_f - y) > eps:
            fresh = now < t_plan - REANCHOR_HOLD_S
            if fresh:
                x_slot_tf = x_d + v_l * (t_plan - now)
                # law.reanchored_k (its gap <= eps_p case is excluded above)
                run = x_slot_tf - x
                k_re = (1e-6 if 1e-6 > run else run) / math.log(abs(y_f - y) / eps)
                # The course hold lags its command by 1 / b_psi (heading_gain, the autopilot's
                # bandwidth as the kinematic model has it): v tau of chord lag.
                lag = speed / g.heading_gain
                guess = k_re * eng.k_ratio if eng.k_ratio is not None else None
                k_needed = k_re
                k_re = pursuit_corrected_k(k_re, g.lead_distance, lag, guess)
                eng.k_ratio = (
                    k_re / k_needed if math.isfinite(k_re) and k_needed > 0.0 else None
                )
            else:
                # In the last REANCHOR_HOLD_S before t_f, and past it while not yet arrived:
                # the exponential the follower was flying, through where it is now (the same
                # k: the same curve, if it is on it). Re-anchored to the end, k' = run /
                # ln(gap / eps_p) is 0 / 0: in recorded 20x flights it fell to 1e-4 m on the
                # last tick (the gap 3 mm above eps_p, the run 3 mm), the command went to
                # max_speed and, kept past t_f, flew the follower 8 m past its slot: +3 to
                # +11 % late (tests/test_engagement_arrival.py). Falling back to the path
                # planned at the start instead put the command on another curve, up to 0.7
                # deg off, whose course error then held the arrival test for ~3 s.
                k_re = eng.reanchored_k
            # The re-anchored path is a new path: checked against every obstacle before it is
            # flown ([52] on the shifted exponential), else the nearest k that is clear, else
            # the planned path (checked when it was planned). No obstacles: nothing to check.
            if k_re is not None and c.obstacles:
                k_re = reanchored_allowed(k_re, c.obstacles, x, y, y_f, exact=c.exact)
            if k_re is not None:
                k, y_path, x0, y0 = k_re, y_f, x, y  # TrackPath(k', y_f, x, y)
                if fresh:
                    eng.reanchored_k = k_re
        cmd = track_command_on(
            k,
            y_path,
            x0,
            y0,
            x,
            y,
            x_d,
            0.1 if 0.1 > v_l else v_l,  # max(v_l, 0.1)
            g.speed_advantage,
            g.kv,
            g.lead_distance,
            fl.stall_speed,
            fl.max_speed,
        )
        # Turning onto the path's initial heading first (turn_in.py): hold that course, at
        # the speed the law asks for, so the speed is continuous when the path takes over.
        # (frame.psi_to_geographic: psi + chi_L - pi/2)
        course = eng.turn.course1 if eng.turn is not None else cmd[0] + c.leader_course - HALF_PI
        ground_speed = cmd[1]
        along, cross = cmd[3], cmd[4]
        vn = ground_speed * math.cos(course)
        ve = ground_speed * math.sin(course)
        # law.airspeed_for_ground_velocity: |v_g - w|, v_g's components being vn, ve
        wind_n, wind_e = self.wind
        airspeed = math.hypot(vn - wind_n, ve - wind_e)
        lo, hi = fl.stall_speed, fl.max_speed
        airspeed = lo if lo > airspeed else airspeed  # min(max(airspeed, lo), hi)
        airspeed = hi if hi < airspeed else airspeed
        st = self.settings
        climb = st.altitude_gain * (eng.altitude + f.down)
        climb = climb if climb < st.max_climb else st.max_climb  # max(-m, min(m, climb))
        climb = climb if climb > -st.max_climb else -st.max_climb
        distance = math.hypot(x_d - x, y_f - y)
        # The fitted track matters only near the arrival test: skip the fit elsewhere.
        fit = self.follower_fit
        if distance < 10.0 * eps + 1.0 and len(fit) >= 5:
            smooth = fit.estimate(now)
            if smooth is not None:
                xs, ys = eng.frame.to_frame(smooth.north, smooth.east)
                # The gap to the track line closes as e^(-v_l t / k) on the path: a line
                # through its last 3 s reads it short at the newest fix (estimator.
                # line_fit_reading), by 0.04 s of arrival at k = 210 m. The path's k, not the
                # tick's re-anchored one (that one carries the fix's quantisation).
                reading = line_fit_reading(len(fit), fit.span, v_l / path.k)
                distance = math.hypot(x_d - xs, (y_f - ys) / reading)
        if self.state is State.IN_FORMATION and self._slot_rotates and not eng.on_slot:
            # A straight leader: the track line of the last plan is the slot's line, and the
            # same law keeps station as before. Once the leader manoeuvres, that line is stale.
            eng.on_slot = est.course_rate != 0.0 or self._manoeuvre(eng, est) is not None
        if eng.on_slot:
            # Station keeping on the slot in the leader's frame (guidance/slot.py): its own
            # velocity, turn term included, plus a correction on its error.
            vn, ve, ground_speed, airspeed, along, cross, distance = self._keep_slot(
                eng, now, est, f
            )
            course = math.atan2(ve, vn)
        self._track_flight(eng, f, x, y, speed)
        if distance < eng.min_distance:  # min(min_distance, distance)
            eng.min_distance = distance
        if eng.distance_at_tf is None and now >= t_plan:
            eng.distance_at_tf = distance
        if (
            eng.arrival is None
            and eng.turn is None
            and (eng.candidate is not None or distance < eps)  # else the test returns []
        ):
            out += self._arrival_test(eng, now, f, est, distance)
        eng.last_distance = (now, distance)
        if (
            self.state is State.IN_FORMATION
            and st.hold_after_arrival is not None
            and now - eng.arrival >= st.hold_after_arrival
        ):
            self.end_reason = "station kept for hold_after_arrival"
            return out + self._go(State.ENDED, now, self.end_reason)
        if eng.notices:
            out += eng.notices
            eng.notices = []
        self._last_setpoint = now
        self.setpoints_sent += 1
        out.append(
            _new_setpoint(
                Setpoint,
                (
                    now,
                    vn,
                    ve,
                    -climb,
                    math.degrees(course) % 360.0,
                    ground_speed,
                    airspeed,
                    eng.altitude,
                    along,
                    cross,
                    distance,
                ),
            )
        )
        return out

    def _keep_slot(self, eng: _Engaged, now: float, est: LineEstimate, f: Fix):
        """(v_north, v_east, ground speed, airspeed, along, cross, slot error) of station
        keeping on the rotating slot; the slot error and any limit the slot's motion breaks are
        kept for the summary."""
        s, fl = self.scenario, self.scenario.follower
        slot = rotating_slot(
            est.north, est.east, est.v_north, est.v_east, est.course, est.course_rate,
            s.forward_clearance, s.lateral_clearance,
        )
        vn, ve = station_keeping_velocity(slot, f.north, f.east)
        course = math.atan2(ve, vn)
        ground_speed = min(max(math.hypot(vn, ve), fl.stall_speed), fl.max_speed)
        vn, ve = ground_speed * math.cos(course), ground_speed * math.sin(course)
        airspeed = airspeed_for_ground_velocity(ground_speed, course, *self.wind)
        airspeed = min(max(airspeed, fl.stall_speed), fl.max_speed)
        dn, de = slot.north - f.north, slot.east - f.east
        c, sn = math.cos(slot.course), math.sin(slot.course)
        along, cross = dn * c + de * sn, -dn * sn + de * c  # cross > 0: slot to the right
        error = math.hypot(dn, de)
        eng.slot_n += 1
        eng.slot_sq += error * error
        eng.slot_max = max(eng.slot_max, error)
        why = slot_limits(slot, fl.stall_speed, fl.max_speed, fl.min_turn_radius)
        if why is not None:
            eng.slot_limited_max = max(eng.slot_limited_max, error)
            if eng.slot_limit is None:
                eng.slot_limit = why
                eng.notices.append(
                    Notice(now, "warning", f"slot not flyable: {why}; the slot error grows")
                )
        return vn, ve, ground_speed, airspeed, along, cross, error

    def _arrival_test(
        self, eng: _Engaged, now: float, f: Fix, est: LineEstimate, distance: float
    ) -> list[Output]:
        """Formation is reached when position, course and speed are all within tolerance
        (eps_p, eps_psi, eps_v: how the paper defines reaching the track line, [6]-[7] and
        [20]-[21]) and stay so for arrival_hold; a pass through the slot is no arrival.

        The arrival instant is the first crossing of eps_p, interpolated inside the tick (the
        offline simulator's event detection). While held, the distance may not exceed
        2 eps_p (telemetry quantisation: 1e-7 deg is about 1 cm); course and ground speed are
        taken over the hold window from a line through the follower's fixes (one fix's
        velocity is quantised to 1 cm/s), against the leader's fitted course and speed.
        """
        g = eng.plan.scenario.guidance
        eps = g.position_tolerance
        out: list[Output] = []
        if eng.candidate is None:
            if distance >= eps:
                return out
            eng.candidate = now
            if eng.last_distance is not None and eng.last_distance[1] > distance:
                t_prev, d_prev = eng.last_distance
                frac = (d_prev - eps) / (d_prev - distance)
                eng.candidate = t_prev + min(max(frac, 0.0), 1.0) * (now - t_prev)
            eng.hold_fixes = [(f, distance)]
            eng.candidate_min = distance
            if g.arrival_hold > 0.0:
                return out
        else:
            eng.hold_fixes.append((f, distance))
            eng.candidate_min = min(eng.candidate_min, distance)
        if distance > 2.0 * eps:
            eng.passes += 1
            text = (
                f"passed {eng.candidate_min:.2f} m from the slot at "
                f"{eng.candidate - eng.t0:.2f} s without holding formation: not an arrival"
            )
            eng.candidate, eng.hold_fixes = None, []
            return [Notice(now, "warning", text)]
        if now - eng.candidate < g.arrival_hold:
            return out
        held = _held_velocity([fx for fx, _ in eng.hold_fixes])
        if held is not None:
            vn, ve = held
            d_course = abs(math.degrees(wrap(math.atan2(ve, vn) - est.course)))
            d_speed = abs(math.hypot(vn, ve) - est.speed)
            if d_course > g.heading_tolerance_deg or d_speed > g.speed_tolerance:
                # Position held, course or speed not yet: slide the window on, to the next
                # instant that is itself within eps_p.
                fixes = eng.hold_fixes[1:]
                while fixes and fixes[0][1] >= eps:
                    fixes.pop(0)
                eng.hold_fixes = fixes
                eng.candidate = fixes[0][0].time if fixes else None
                return out
        eng.arrival = eng.candidate
        err = eng.arrival - (eng.t0 + eng.engagement_time)
        out += self._go(
            State.IN_FORMATION,
            now,
            (
                f"in formation after {eng.arrival - eng.t0:.3f} s "
                f"(planned {eng.engagement_time:.3f} s, error {err:+.3f} s)"
            ),
        )
        out.append(Notice(now, "info", f"in formation, e_t {err:+.2f} s"))
        return out

    def _track_flight(self, eng: _Engaged, f: Fix, x: float, y: float, speed: float) -> None:
        """Speeds, course rate and obstacle clearance actually flown (for the summary)."""
        # (every tick: min(a, b) and max(a, b) written as the comparisons they make; speed is
        # hypot(v_north, v_east) of the fix)
        if speed < eng.min_speed:
            eng.min_speed = speed
        if speed > eng.max_speed:
            eng.max_speed = speed
        if speed > 1.0:
            course = math.atan2(f.v_east, f.v_north)
            last = eng.last_course
            if last is not None and f.time > last[0]:
                d = (course - last[1] + math.pi) % TWO_PI - math.pi
                rate = abs(math.degrees(d)) / (f.time - last[0])
                if rate > eng.max_turn_rate:
                    eng.max_turn_rate = rate
            eng.last_course = (f.time, course)
        for o in eng.plan.scenario.obstacles:
            clearance = math.hypot(x - o.x, y - o.y) - o.radius
            if clearance < eng.min_clearance:
                eng.min_clearance = clearance

    def _stop(self, now: float, reason: str) -> list[Output]:
        out: list[Output] = []
        if self.state in ACTIVE and self.settings.exit_action != "none":
            out.append(ModeCommand(now, self.settings.exit_action, reason))
        if self.state not in (State.ENDED, State.FAILSAFE):
            self.end_reason = self.end_reason or reason
            out += self._go(State.ENDED, now, reason)
        return out

    # ------------------------------------------------------------------- reporting

    def status(self) -> Status:
        eng, now = self.engaged, self._now
        est = self.leader.estimate(now) if len(self.leader) else None
        dist = None
        if eng is not None and self.follower is not None and est is not None:
            x, y = eng.frame.to_frame(self.follower.north, self.follower.east)
            x_l, _ = eng.frame.to_frame(est.north, est.east)
            dist = math.hypot(x_l - eng.plan.scenario.forward_clearance - x, eng.plan.y_final - y)
        f = self.follower
        return Status(
            self.state,
            now,
            (now - eng.t0) if eng else None,
            (eng.t0 + eng.engagement_time - now) if eng else None,
            dist,
            math.hypot(f.v_north, f.v_east) if f else None,
            est.speed if est else None,
            self._dead_reckoning,
        )

    def summary(self) -> dict:
        """The keys of interfaces.md for `demo` (and `run`), from what the service saw."""
        eng = self.engaged
        plan = eng.plan if eng else self.preview
        t_f = eng.engagement_time if eng else (plan.engagement_time if plan else None)
        actual = (eng.arrival - eng.t0) if eng and eng.arrival is not None else None
        err = (actual - t_f) if actual is not None and t_f else None
        return {
            "state": self.state.value,
            "k": plan.k if plan else None,
            "engagement_time": t_f,
            "reached": actual is not None,
            "engagement_time_actual": actual,
            "engagement_time_error_s": err,
            "engagement_time_error_pct": 100.0 * err / t_f if err is not None else None,
            "terminal_distance": eng.min_distance
            if eng and math.isfinite(eng.min_distance)
            else None,
            "distance_at_planned_time": eng.distance_at_tf if eng else None,
            "max_curvature": plan.max_curvature if plan else None,
            "max_turn_rate_deg_s": eng.max_turn_rate if eng else None,
            "min_speed": eng.min_speed if eng and math.isfinite(eng.min_speed) else None,
            "max_speed": eng.max_speed if eng else None,
            "min_obstacle_clearance": (
                eng.min_clearance if eng and math.isfinite(eng.min_clearance) else None
            ),
            "setpoints_sent": self.setpoints_sent,
            "refusal": self.refusal,
            "end_reason": self.end_reason,
            "rejected": dict(self.rejected),
            "feasible_engagement_time": plan.feasible_engagement_time.to_json() if plan else None,
            "start_geometry": _geometry(eng.start_plan) if eng and eng.start_plan else None,
            "turn_in_s": eng.turn_duration if eng else None,
            "passes_through_slot": eng.passes if eng else 0,
            "arrival_slip_s": eng.slip if eng else 0.0,
            "replans": eng.replans if eng else 0,
            # station keeping on the slot in the leader's frame (slot_frame = "leader")
            "slot_error_rms": (
                math.sqrt(eng.slot_sq / eng.slot_n) if eng and eng.slot_n else None
            ),
            "slot_error_max": eng.slot_max if eng and eng.slot_n else None,
            "slot_limit": (
                f"{eng.slot_limit} (slot error up to {eng.slot_limited_max:.2f} m meanwhile)"
                if eng and eng.slot_limit
                else None
            ),
            "start": self.start_notes[0] if self.start_notes else None,
            "telemetry_lag_s": {k: round(v, 4) for k, v in self.max_lag.items()},
        }
