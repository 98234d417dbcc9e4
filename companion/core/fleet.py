"""A formation over MAVLink: the live coordination of several engagement cores (guidance.md
section 11, "In flight"; interfaces.md "Several followers").

Pure, like the engagement core it drives: typed events in, tagged outputs out, no sockets,
clocks or globals. One `Engagement` per follower is used as a black box; this module adds what
only the whole formation can decide:

* **One start.** Nothing is commanded until every follower has telemetry and a mode and the
  leader has a line fit. Then the formation is planned once (guidance/formation.py,
  `plan_formation`: every follower's plan, the common achievable set T, the separation set S);
  a refusal refuses all (exit 3, naming the follower or the pair). With `takeover` every
  follower is switched to GUIDED, and the formation is released when all report GUIDED
  (without takeover, planning waits until the operator has them all in GUIDED).
* **One arrival instant.** At release instant t_r the arrival is due at A = t_r + t_f for
  every follower. The cores hear nothing of their follower's mode before the release (so each
  stays WAITING); follower i's core is then handed its mode with its next fix, at t_i, and
  the remaining time A - t_i as its engagement time: the absolute arrival is the same for all
  whatever the order the fixes come in.
* **Separation in flight.** At each fix of the first follower (the master timeline, see
  pipeline.FleetPipeline) every vehicle's latest fix is carried to that instant with its
  velocity (at most one telemetry period) and `separation_at` gives every pair. Below
  min_separation: a warning per pair (hysteresis 1 m); below separation_abort: every follower
  gets failsafe_action.
* **A leader that turns.** Every slot rotates with the leader (slot_frame = "leader"), and
  no core re-plans alone: a core's manoeuvre re-plan (Engagement.replanner) is made for the
  whole formation at that instant from every follower's current state, for the time left to
  the common instant, and its separation re-checked (pairwise, against the leader and the
  followers already in their slots: guidance/formation.py `replan_formation`) before any new
  plan is flown; if the instant fails, the earliest separation-feasible common instant after
  it (the slip is the formation's), and if none exists, the separated failsafe below.
* **Loss of one.** A follower lost or leaving GUIDED stops alone (its own core says so), or
  with on_follower_loss = "abort_all" every other follower gets failsafe_action.
* **A separated failsafe.** ArduPlane's LOITER circles the current position at WP_LOITER_RAD
  (ArduPlane/mode_loiter.cpp, `ModeLoiter::_enter` -> `plane.do_loiter_at_location`): for
  slots 25 m apart and a 60 m radius the circles intersect. Every LOITER the cores ask for
  (leader lost, lag, separation abort, exit) becomes a GUIDED loiter (MAV_CMD_DO_REPOSITION)
  round a centre pushed out along the follower's slot offset, c_i = p_i + lambda o_i, with
  the least lambda >= 0 for which every two centres are at least 2 R + min_separation apart
  (`separated_loiter_centres`): two circles of radius R whose centres are that far apart keep
  every point of one at least min_separation from every point of the other.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from enum import Enum

from companion.core.engagement import (
    ACTIVE,
    MIN_REPLAN_INTERVAL_S,
    Engagement,
    EngagementSettings,
    FollowerFix,
    FollowerMode,
    LeaderFix,
    ModeCommand,
    Notice,
    Output,
    SharedLeaderFix,
    State,
    Stop,
    Tick,
    Transition,
    implausible,
    slip_target,
)
from companion.core.estimator import Fix, TurnFit
from companion.guidance.formation import (
    LEADER,
    FollowerSpec,
    FormationPlan,
    FormationReplan,
    FormationSettings,
    StationTrack,
    plan_formation,
    replan_formation,
)
from companion.guidance.frame import EngagementFrame
from companion.guidance.scenario import FollowerLimits, Scenario
from companion.guidance.separation import SeparationReport, separation_at
from companion.guidance.timing import LeaderMotion

# ArduPlane's WP_LOITER_RAD default (ArduPlane/Parameters.cpp); the stub's default too. The
# service replaces it with each follower's own parameter when the vehicle answers.
DEFAULT_LOITER_RADIUS = 60.0
SEPARATION_HYSTERESIS = 1.0  # m above min_separation before a pair's warning is re-armed
SEPARATION_LOG_PERIOD = 1.0  # s of telemetry time between "separation" events
# Telemetry seconds the service stays, monitoring, after a failsafe sent the followers to their
# separated loiters (or elsewhere): two circles of 60 m at 12 m/s, enough to fly to the circle
# and round it once.
LOITER_WATCH_S = 60.0
RESERVE_S = 5.0  # s: loiter centres computed together are kept this long for the others
_STOPPED = (State.ENDED, State.FAILSAFE)  # a core that commands nothing any more
TRACE_LIMIT = 200_000  # closest-pair samples kept for the figures (about 3 h at 20 Hz)


class FleetState(Enum):
    WAITING = "waiting"  # for telemetry from every vehicle (and GUIDED without takeover)
    PLANNING = "planning"  # the formation's plan is being made (off the event loop)
    TAKEOVER = "takeover"  # planned; every follower asked for GUIDED
    FLYING = "flying"  # released: the cores fly
    ENDED = "ended"


@dataclass(frozen=True)
class Member:
    """One follower of the formation as configured (the service's FollowerConfig, reduced)."""

    sysid: int
    forward_clearance: float
    lateral_clearance: float
    limits: FollowerLimits
    output: str = "velocity"

    @property
    def name(self) -> str:
        return f"follower {self.sysid}"


@dataclass(frozen=True)
class Reposition:
    """Loiter at (north, east) of the local frame, radius R: MAV_CMD_DO_REPOSITION; at `up` m
    above the local origin (its altitude layer), or None: at the follower's own altitude."""

    time: float
    north: float
    east: float
    radius: float
    reason: str
    up: float | None = None


@dataclass(frozen=True)
class SeparationSample:
    """Every pair at one telemetry instant (logged once a SEPARATION_LOG_PERIOD)."""

    time: float
    report: SeparationReport


@dataclass(frozen=True)
class Planned:
    """The formation's plan at the start decision (for the event log)."""

    time: float
    plan: FormationPlan
    frame: EngagementFrame


@dataclass(frozen=True)
class PlanRequest:
    """Plan the formation (plan_formation(base, specs, settings)) and hand the result to
    `Fleet.planned`: planning four followers takes a good part of a second of CPU, which the
    service spends off its event loop so that telemetry keeps being read meanwhile."""

    time: float
    base: Scenario
    specs: tuple[FollowerSpec, ...]
    settings: FormationSettings
    frame: EngagementFrame


@dataclass(frozen=True)
class Replanned:
    """The formation's re-plan at a leader manoeuvre (guidance.md sections 11-12): who was
    re-planned, from which instant, and what the separation re-check decided."""

    time: float
    why: str
    replan: FormationReplan
    followers: tuple[int, ...]  # sysids re-planned
    station: tuple[int, ...]  # sysids already in their slots (checked, not re-planned)
    arrival_due: float | None  # the common absolute instant after this re-plan


FleetOutput = Output | Reposition | SeparationSample | Planned | PlanRequest | Replanned
Tagged = tuple[int | None, FleetOutput]  # (follower sysid, or None for the whole formation)


def slot_offset(f_c: float, l_c: float, course: float) -> tuple[float, float]:
    """The slot relative to the leader in local NED: f_c behind, l_c to the right."""
    c, s = math.cos(course), math.sin(course)
    return (-f_c * c - l_c * s, -f_c * s + l_c * c)


def separated_loiter_centres(
    positions: Sequence[tuple[float, float]],
    offsets: Sequence[tuple[float, float]],
    radius: float,
    min_separation: float,
) -> list[tuple[float, float]]:
    """Centres c_i = p_i + lambda o_i with the least lambda >= 0 that puts every two centres
    at least 2 R + d_min apart (and for every larger lambda: |a + lambda b| is convex in
    lambda, so past the larger root of |a + lambda b| = D it stays above D)."""
    need = 2.0 * radius + min_separation
    lam = 0.0
    n = len(positions)
    for i in range(n):
        for j in range(i + 1, n):
            ax, ay = positions[i][0] - positions[j][0], positions[i][1] - positions[j][1]
            bx, by = offsets[i][0] - offsets[j][0], offsets[i][1] - offsets[j][1]
            bb = bx * bx + by * by
            ab = ax * bx + ay * by
            aa = ax * ax + ay * ay
            if bb < 1e-9:
                continue  # identical slots are refused before anything flies
            disc = ab * ab - bb * (aa - need * need)
            if disc <= 0.0:
                continue  # never closer than `need` along this push
            lam = max(lam, (-ab + math.sqrt(disc)) / bb)
    return [
        (p[0] + lam * o[0], p[1] + lam * o[1]) for p, o in zip(positions, offsets, strict=True)
    ]


def _pair_distances(
    positions: dict[str, tuple[float, ...]],
) -> list[tuple[str, str, float]]:
    """(a, b, distance) of every pair, in separation_at's order and with its arithmetic (in
    space when positions carry a third coordinate: the failsafe's altitude layers). The
    in-flight monitor runs on the master's fix, before the other followers' fixes of the same
    instant are read: it must cost little."""
    items = [(n, float(p[0]), float(p[1]), float(p[2]) if len(p) > 2 else 0.0)
             for n, p in positions.items()]
    hypot = math.hypot
    out = []
    for i, (a, xi, yi, zi) in enumerate(items):
        for b, xj, yj, zj in items[i + 1:]:
            out.append((a, b, hypot(xi - xj, yi - yj, zi - zj)))
    return out


def _at(fix: Fix, t: float) -> tuple[float, float]:
    dt = t - fix.time
    return (fix.north + fix.v_north * dt, fix.east + fix.v_east * dt)


def _at3(fix: Fix, t: float) -> tuple[float, float, float]:
    """(north, east, down) carried to t: separation is measured in 3-D (altitude layers)."""
    dt = t - fix.time
    return (fix.north + fix.v_north * dt, fix.east + fix.v_east * dt, fix.down + fix.v_down * dt)


def altitude_layers(
    slots: Sequence[int], altitudes: Sequence[float], step: float, base: float | None = None
) -> tuple[float, list[float]]:
    """The separated failsafe's altitude layers: (base, the altitude of each follower), the
    follower of slot index k at base + (k + 1) * step, base the highest of `altitudes` unless
    given. Layer 0 is the formation's own altitude: a follower sent to its loiter alone (its
    own link lost, a false leader loss on its core) is at least one step above every follower
    still flying the formation, whose paths its circle and its flight onto it were never
    checked against. The base is fixed by the formation's first failsafe: a follower sent
    later takes its own layer on the same base, so no two layers ever coincide.

    Upwards only: ArduPlane in GUIDED climbs to a higher target at once but glides down to a
    lower one along the whole leg to the new point (ArduPlane/altitude.cpp setup_alt_slope:
    "glide down slowly if above target altitude, but ascend more rapidly if below it"), and
    ArduCopter flies the straight 3-D line to a DO_REPOSITION target (ModeGuided::
    set_destination), so a climb opens the vertical gap at least as early as a descent would,
    and never takes a failing formation towards the ground."""
    if base is None:
        base = max(altitudes)
    return base, [base + (k + 1) * step for k in slots]


@dataclass
class _Follower:
    member: Member
    core: Engagement
    fix: Fix | None = None
    mode: str | None = None
    armed: bool = False
    released: bool = False  # the core has been handed its mode: it flies
    out: bool = False  # stopped alone (lost, left GUIDED, refused): no longer commanded
    loiter: tuple[float, float] | None = None  # the separated failsafe centre, once given
    loiter_up: float | None = None  # its altitude layer (m above the origin), if layered
    loiter_radius: float = DEFAULT_LOITER_RADIUS


@dataclass
class Fleet:
    """Feed `handle` (whole-formation events) and `follower` (one follower's); act on the
    tagged outputs."""

    scenario: Scenario
    members: Sequence[Member]
    formation: FormationSettings
    settings: EngagementSettings = field(default_factory=EngagementSettings)
    # True: the start asks for the plan (PlanRequest) instead of making it in line.
    defer_planning: bool = False

    def __post_init__(self) -> None:
        core_settings = replace(self.settings, takeover=False)  # the formation takes over
        # One leader estimate for the formation (every core is fed the same fixes on the same
        # timeline): judged and fitted once per leader fix, and its turn fit made once per fix
        # for all cores instead of once in each (handle: SharedLeaderFix).
        self.leader_fit = TurnFit(window=2.0)
        self.followers: dict[int, _Follower] = {}
        for m in self.members:
            sc = replace(
                self.scenario,
                forward_clearance=m.forward_clearance,
                lateral_clearance=m.lateral_clearance,
                follower=m.limits,
            )
            core = Engagement(sc, core_settings)
            # Every manoeuvre re-plan is the formation's: all followers together, separation
            # re-checked before any new plan is flown (guidance.md sections 11-12).
            core.replanner = self._formation_replan
            core.leader = self.leader_fit
            self.followers[m.sysid] = _Follower(m, core)
        self.order = [m.sysid for m in self.members]
        self._flist = [self.followers[s] for s in self.order]  # in order, for the hot loops
        self.master = self.order[0]
        self.state = FleetState.WAITING
        self.plan: FormationPlan | None = None
        self.plan_frame: EngagementFrame | None = None
        self.refusal: str | None = None
        self.binding: tuple[str, ...] = ()
        self.release_time: float | None = None
        self.arrival_due: float | None = None
        self.engagement_time: float | None = None
        self.measured_min: tuple[float, tuple[str, str], float] | None = None  # d, pair, t
        self.breached: set[tuple[str, str]] = set()
        self.aborted: str | None = None
        self.separation_trace: list[tuple[float, float]] = []  # (t, closest pair distance)
        self._last_sep_log = -math.inf
        self._waiting_noted = False
        self._now = 0.0
        self.end_reason: str | None = None
        # After a separated loiter was commanded the service stays to watch (monitor and
        # record) the circles being joined, until this telemetry time.
        self.watch_until: float | None = None
        self._reserved: dict[int, tuple[float, float]] = {}
        self._reserved_at = -math.inf
        self._layer_base: float | None = None  # m above the origin, fixed by the first failsafe
        # Pairs below separation_abort while no follower is left to abort (all in failsafe):
        # reported once each (re-armed past it + SEPARATION_HYSTERESIS).
        self.breached_in_failsafe: set[tuple[str, str]] = set()
        # Manoeuvre re-plans of the formation (guidance.md sections 11-12).
        self.replans: list[Replanned] = []
        self.arrival_slip = 0.0  # s the common arrival instant moved on re-plans
        self.replan_refusal: str | None = None  # why a re-plan could not be flown, if ever
        self._last_replan = -math.inf
        self._pending: list[Tagged] = []  # formation outputs made inside a core's handle
        self._pending_abort: tuple[float, str] | None = None

    # ----------------------------------------------------------------- entry points

    @property
    def cores(self) -> list[Engagement]:
        return [self.followers[s].core for s in self.order]

    @property
    def leader(self):
        """The leader's fit, shared by every core (they are fed the same fixes on the same
        timeline)."""
        return self.leader_fit

    def handle(self, event) -> list[Tagged]:
        """LeaderFix, Tick, Stop and the leader's LinkLag: for the whole formation."""
        out: list[Tagged] = []
        if isinstance(event, LeaderFix):
            fix, fit = event.fix, self.leader_fit
            why = implausible("leader", fix, fit.latest)
            if why is None:
                fit.add(fix)
            shared = SharedLeaderFix(fix, why)
            for f in self._flist:
                out += self._run(f, shared)
            if self.state is FleetState.WAITING:
                out += self._try_start(event.fix.time)
            return out
        if isinstance(event, Tick):
            self._now = max(self._now, event.time)
        if isinstance(event, Stop):
            if self.state is not FleetState.FLYING:
                if self.state is not FleetState.ENDED:
                    self.end_reason = event.reason
                self.state = FleetState.ENDED
            self._stopping = True  # an end asked for is no follower's loss
        try:
            for f in self._each():
                out += self._run(f, event)
        finally:
            self._stopping = False
        return out + self._check_done()

    def follower(self, sysid: int, event) -> list[Tagged]:
        """FollowerFix, FollowerMode, FollowerWind or that follower's LinkLag."""
        f = self.followers.get(sysid)
        if f is None:
            return []
        out: list[Tagged] = []
        if isinstance(event, FollowerMode):
            f.mode, f.armed = event.mode, event.armed
            if f.released:
                out += self._run(f, event)
            elif self.state is FleetState.TAKEOVER:
                out += self._try_release(event.time)
            return out + self._check_done()
        if isinstance(event, FollowerFix):
            if f.fix is None or event.fix.time > f.fix.time:
                f.fix = event.fix
            self._now = max(self._now, event.fix.time)
            if self.state is FleetState.FLYING and not f.out:
                if not f.released:
                    out += self._hand_over(f, event.fix.time)
                elif f.core.engaged is None and f.core.state is State.WAITING:
                    # Not started at the hand-over (the leader's fix a little old): the time
                    # left to the common arrival instant shrinks with every fix.
                    f.core.scenario = replace(
                        f.core.scenario, engagement_time=self.arrival_due - event.fix.time
                    )
            out += self._run(f, event)
            if self.state is FleetState.WAITING:
                out += self._try_start(event.fix.time)
            elif (self.state is FleetState.FLYING or self.watch_until is not None) and (
                sysid == self.master or self._monitors(sysid, event.fix.time)
            ):
                out += self._monitor(event.fix.time)
            return out + self._check_done()
        return out + self._run(f, event)

    def tick(self, sysids, t: float) -> list[Tagged]:
        """Time passes for these followers' cores only: their links are silent while the
        master timeline goes on (the service's watchdog decides which, in wall time: after a
        scheduling stall one link's backlog is read before another's). A silent follower is
        then found lost on time."""
        out: list[Tagged] = []
        for sysid in sysids:
            f = self.followers.get(sysid)
            if f is not None and f.core.state in ACTIVE:
                out += self._run(f, Tick(t))
        return out + self._check_done()

    def mode_accepted(self, sysid: int, mode: str, now: float) -> list[Tagged]:
        """The follower ACCEPTED a mode change we asked for (ArduPilot accepts DO_SET_MODE
        only once the mode has changed, GCS_Common.cpp handle_command_do_set_mode): during the
        takeover the release need not wait for the next HEARTBEAT (1 Hz) to say so, while the
        first followers to switch already circle in GUIDED without setpoints."""
        f = self.followers.get(sysid)
        if f is None or f.released or self.state is not FleetState.TAKEOVER:
            return []
        f.mode = mode
        return self._try_release(now)

    @property
    def done(self) -> bool:
        if self.state is not FleetState.ENDED:
            return False
        return self.watch_until is None or self._now >= self.watch_until

    # -------------------------------------------------------------------- the start

    def _try_start(self, now: float) -> list[Tagged]:
        fs = [self.followers[s] for s in self.order]
        if any(f.fix is None or f.mode is None for f in fs):
            return []
        leader = self.leader
        st = self.settings
        if len(leader) < st.min_leader_fixes or leader.latest is None:
            return []
        if now - leader.latest.time >= st.leader_timeout:
            return []
        if not st.takeover and any(f.mode != "GUIDED" for f in fs):
            if not self._waiting_noted:
                self._waiting_noted = True
                n = sum(f.mode == "GUIDED" for f in fs)
                return [(None, Notice(now, "info", f"waiting for every follower in GUIDED "
                                                   f"({n} of {len(fs)})"))]
            return []
        est = leader.estimate(now)
        if est is None or not 0.5 <= est.speed:
            return []
        first = _at(self.followers[self.master].fix, now)
        frame = EngagementFrame(first[0], first[1], est.course)
        x_l, y_l = frame.to_frame(est.north, est.east)
        base = replace(
            self.scenario,
            leader_x0=float(x_l),
            leader_y0=float(y_l),
            leader_speed=est.speed,
            leader_accel=0.0,
            leader_course_deg=math.degrees(est.course),
            engagement_time=self.formation.engagement_time,
        )
        specs = []
        for f in fs:
            x0, y0 = frame.to_frame(*_at(f.fix, now))
            m = f.member
            specs.append(FollowerSpec(m.sysid, m.forward_clearance, m.lateral_clearance,
                                      m.limits, float(x0), float(y0)))
        request = PlanRequest(now, base, tuple(specs), self.formation, frame)
        if self.defer_planning:
            self.state = FleetState.PLANNING
            return [(None, request)]
        return self.planned(request, plan_formation(base, request.specs, self.formation))

    def planned(self, request: PlanRequest, plan: FormationPlan) -> list[Tagged]:
        """The formation's plan for `request`: refuse all, or take over and release."""
        if self.state not in (FleetState.WAITING, FleetState.PLANNING):
            return []  # stopped meanwhile
        fs = [self.followers[s] for s in self.order]
        now = max(self._now, request.time)
        frame = request.frame
        self.plan, self.plan_frame = plan, frame
        out: list[Tagged] = [(None, Planned(request.time, plan, frame))]
        if not plan.feasible:
            self.refusal, self.binding = plan.refusal, plan.binding
            self.end_reason = f"refused: {plan.refusal}"
            self.state = FleetState.ENDED
            return out + [(None, Notice(now, "critical", self.end_reason))]
        self.engagement_time = float(plan.engagement_time)
        # With assign = "auto" the slots are the plan's, not the tables'.
        for f, fp in zip(fs, plan.followers, strict=True):
            f.core.scenario = replace(
                f.core.scenario,
                forward_clearance=fp.spec.forward_clearance,
                lateral_clearance=fp.spec.lateral_clearance,
            )
        out.append((None, Notice(now, "info", (
            f"formation planned: {len(fs)} followers, t_f {self.engagement_time:.2f} s, "
            f"planned minimum separation {self._planned_min_text()}"))))
        if all(f.mode == "GUIDED" for f in fs):
            return out + self._release(now)
        if not self.settings.takeover:
            # Planned while all were in GUIDED; one left meanwhile: start over.
            self.state = FleetState.WAITING
            return out
        self.state = FleetState.TAKEOVER
        for f in fs:
            if f.mode != "GUIDED":
                out.append((f.member.sysid, ModeCommand(now, "GUIDED", "takeover = true")))
        return out

    def _planned_min_text(self) -> str:
        rep = self.plan.planned_separation if self.plan else None
        if rep is None or rep.closest is None:
            return "-"
        c = rep.closest
        return f"{c.distance:.1f} m ({c.a}, {c.b})"

    def _try_release(self, now: float) -> list[Tagged]:
        if all(self.followers[s].mode == "GUIDED" for s in self.order):
            return self._release(now)
        return []

    def _release(self, now: float) -> list[Tagged]:
        self.state = FleetState.FLYING
        self.release_time = now
        self.arrival_due = now + self.engagement_time
        return [(None, Notice(now, "info", (
            f"formation released: every follower due in its slot at t = {self.arrival_due:.2f} s"
        )))]

    def _hand_over(self, f: _Follower, now: float) -> list[Tagged]:
        """Follower i's first fix after the release: its core plans for the time left to the
        common arrival instant, from where that fix puts it."""
        f.released = True
        left = self.arrival_due - now
        f.core.scenario = replace(f.core.scenario, engagement_time=left)
        return self._run(f, FollowerMode(now, f.mode or "GUIDED", f.armed))

    # ----------------------------------------------------------------- the cores

    def _each(self):
        return (self.followers[s] for s in self.order)

    def _run(self, f: _Follower, event) -> list[Tagged]:
        before = f.core.state
        outs = f.core.handle(event)
        if self._pending or self._pending_abort:
            return self._flush(self._tag(f, before, outs))
        if not outs:
            return []
        return self._tag(f, before, outs)

    def _flush(self, tagged: list[Tagged]) -> list[Tagged]:
        """What a formation re-plan made while a core was handling its event: its records,
        notices and, when no re-plan may be flown, the separated failsafe (after the core's
        handle has returned: a core is never stopped from inside its own handle)."""
        out, self._pending = tagged + self._pending, []
        if self._pending_abort is not None:
            (now, reason), self._pending_abort = self._pending_abort, None
            out += self.abort(now, reason)
        return out

    def _tag(self, f: _Follower, before: State, outs) -> list[Tagged]:
        sysid = f.member.sysid
        tagged: list[Tagged] = []
        for o in outs:
            flying = self.state is FleetState.FLYING
            if isinstance(o, ModeCommand) and o.mode == "LOITER" and flying:
                tagged.append((sysid, self._separated_loiter(f, o)))
            else:
                tagged.append((sysid, o))
        after = f.core.state
        if before in ACTIVE and after is State.ENDED and not self._arrived_end(f):
            tagged += self._lost(f, outs)
        elif before is not State.ENDED and after is State.ENDED and f.core.refusal is not None:
            f.out = True  # its own plan at the hand-over refused (the formation's did not)
        return tagged

    def _arrived_end(self, f: _Follower) -> bool:
        r = f.core.end_reason or ""
        return r.startswith("station kept") or self._stopping

    _stopping = False

    def _lost(self, f: _Follower, outs) -> list[Tagged]:
        """A follower that stopped on its own (lost, left GUIDED): alone, or every other one
        gets failsafe_action (on_follower_loss = "abort_all")."""
        f.out = True
        reason = f.core.end_reason or "stopped"
        if self.formation.on_follower_loss != "abort_all" or self.aborted:
            return [(None, Notice(self._now, "warning",
                                  f"{f.member.name} stopped alone ({reason}); the others go on"))]
        return self.abort(self._now, f"{f.member.name}: {reason} (on_follower_loss = abort_all)")

    def abort(self, now: float, reason: str) -> list[Tagged]:
        """Every follower still flying gets failsafe_action (a separated loiter for LOITER)."""
        if self.aborted:
            return []
        self.aborted = reason
        out: list[Tagged] = [(None, Notice(now, "critical", f"formation abort: {reason}"))]
        action = self.settings.failsafe_action
        self._stopping = True
        try:
            for f in self._each():
                if f.core.state not in ACTIVE:
                    continue
                for o in f.core.handle(Stop(now, f"formation abort: {reason}")):
                    if isinstance(o, ModeCommand):
                        if action == "none":
                            continue
                        o = ModeCommand(now, action, f"formation abort: {reason}")
                        if action == "LOITER":
                            o = self._separated_loiter(f, o)
                    out.append((f.member.sysid, o))
        finally:
            self._stopping = False
        return out

    def _separated_loiter(self, f: _Follower, mc: ModeCommand) -> Reposition:
        """The follower's separated loiter centre. Followers sent to loiter together (a lost
        leader, an abort, the common end) get theirs from one computation, made when the first
        of them asks: it is reserved for the others for RESERVE_S, after which (a follower
        that flew on) theirs is computed afresh, clear of every circle already given."""
        if f.member.sysid not in self._reserved or mc.time - self._reserved_at > RESERVE_S:
            given = [g for g in self._each() if g.loiter is not None]
            group = [
                g for g in self._each()
                if not g.out and g.fix is not None and g.loiter is None
            ]
            if f not in group:
                group.append(f)
            est = self.leader.estimate(mc.time) if len(self.leader) else None
            course = est.course if est is not None else self.plan_frame.leader_course
            pts = [_at(g.fix, mc.time) if g.fix is not None else (0.0, 0.0) for g in group]
            offs = [slot_offset(g.core.scenario.forward_clearance,
                                g.core.scenario.lateral_clearance, course) for g in group]
            radius = max(g.loiter_radius for g in group + given)
            # Circles already given stay where they are (offset 0): only the new ones move.
            centres = separated_loiter_centres(
                pts + [g.loiter for g in given], offs + [(0.0, 0.0)] * len(given), radius,
                self.formation.min_separation,
            )
            self._reserved = {g.member.sysid: c for g, c in zip(group, centres, strict=False)}
            self._reserved_at = mc.time
        f.loiter = self._reserved.pop(f.member.sysid)
        f.loiter_up = self._layer(f, mc.time)
        return Reposition(mc.time, f.loiter[0], f.loiter[1], f.loiter_radius, mc.reason,
                          f.loiter_up)

    def _slot_index(self, f: _Follower) -> int:
        """The follower's slot index (assign = "auto" may have moved it), else its place."""
        if self.plan is not None:
            for fp in self.plan.followers:
                if fp.spec.sysid == f.member.sysid:
                    return fp.slot_index
        return self.order.index(f.member.sysid)

    def _layer(self, f: _Follower, t: float) -> float | None:
        """The follower's altitude layer (m above the origin; altitude_layers), or None
        without layers (failsafe_altitude_step = 0). The base is the highest follower with
        telemetry at the formation's first failsafe, and stays."""
        step = self.formation.failsafe_altitude_step
        if step <= 0.0:
            return None
        if self._layer_base is None:
            ups = [-_at3(g.fix, t)[2] for g in self._each() if g.fix is not None]
            self._layer_base = max(ups) if ups else 0.0
        _, (up,) = altitude_layers([self._slot_index(f)], [], step, self._layer_base)
        return up

    def set_loiter_radius(self, sysid: int, radius: float) -> None:
        """WP_LOITER_RAD as the vehicle reports it (PARAM_VALUE), or the configured fallback.
        ArduPlane reads a negative WP_LOITER_RAD as counter-clockwise, of radius |value|
        (ArduPlane/Parameters.cpp); 0 is no radius."""
        if sysid in self.followers and math.isfinite(radius) and radius != 0.0:
            self.followers[sysid].loiter_radius = abs(radius)

    # ------------------------------------------------- re-plan on a leader manoeuvre

    def _formation_replan(self, trigger: Engagement, now: float, why: str) -> list[Output]:
        """A core's manoeuvre re-plan (engagement.py `_replan`), made for the whole formation:
        every follower still on its way is re-planned at this instant from its current state
        (its fix carried to `now`) for the time left to the common absolute arrival instant;
        the re-planned ideal trajectories are re-checked pairwise, against the leader and
        against the followers already in their slots, by the start's S-set machinery
        (guidance/formation.py `replan_formation`) BEFORE any new plan is flown:

        * the instant keeps every pair d_min apart: every follower flies its new plan;
        * else the earliest separation-feasible common instant after it is flown by all, and
          the slip is the formation's (notice, `Replanned`, summary `arrival_slip_s`);
        * else none exists: no re-planned path is flown, and every follower gets
          failsafe_action, LOITER as the separated loiters (whose circles are d_min apart by
          construction). Holding the previous plans is no answer: they were checked against a
          leader on its old course, and every follower's target moves with the leader.
        """
        if self.state is not FleetState.FLYING or self.arrival_due is None:
            return []
        if now - self._last_replan < MIN_REPLAN_INTERVAL_S:
            return []  # bounded cost: this instant's formation re-plan is made already
        self._last_replan = now
        left = self.arrival_due - now
        members, station, skipped = [], [], []
        for f in self._each():
            core, eng = f.core, f.core.engaged
            if f.out or not f.released or eng is None or core.state not in ACTIVE:
                continue
            sc = core.scenario
            if eng.arrival is not None:
                station.append((f, StationTrack(f.member.name, sc.forward_clearance,
                                                sc.lateral_clearance)))
                continue
            if eng.turn is not None:
                skipped.append(f)  # still turning onto its path: re-planned after the turn
                continue
            at = _at(f.fix, now) if f.fix is not None else None
            cand = core.replan_candidate(now, left, why, at)
            if cand is not None:
                members.append((f, cand))
        if not members:
            return []
        common = members[0][1].frame
        specs = []
        for f, cand in members:
            x0, y0 = common.to_frame(cand.frame.origin_north, cand.frame.origin_east)
            sc = f.core.scenario
            specs.append(FollowerSpec(f.member.sysid, sc.forward_clearance,
                                      sc.lateral_clearance, sc.follower, float(x0), float(y0)))
        s0 = members[0][1].scenario
        leader = LeaderMotion(s0.leader_x0, s0.leader_y0, s0.leader_speed, 0.0)
        result = replan_formation(
            [c.plan for _, c in members], specs, leader, left, self.formation,
            [s for _, s in station], aim=slip_target,
        )
        notes: list[Output] = []
        for f, cand in members:
            self._pending += [(f.member.sysid, n) for n in cand.notices]
        if result.verdict == "none":
            self.replan_refusal = f"{why}: {result.reason}"
            self._pending_abort = (now, f"re-plan refused: {result.reason}")
        else:
            slip = result.slip
            for (f, cand), plan in zip(members, result.plans, strict=True):
                f.core.adopt_plan(replace(cand, plan=plan, left=result.engagement_time), slip)
            for f in skipped:  # keep one common instant for those not re-planned too
                f.core.engaged.engagement_time += slip
                f.core.engaged.slip += slip
            if result.verdict == "slipped":
                self.arrival_due += slip
                self.arrival_slip += slip
                self._pending.append((None, Notice(now, "warning", (
                    f"formation re-plan ({why}): {result.reason}; arrival moves {slip:+.2f} s "
                    f"(every follower now due at t = {self.arrival_due:.2f} s)"))))
        rec = Replanned(now, why, result, tuple(f.member.sysid for f, _ in members),
                        tuple(f.member.sysid for f, _ in station), self.arrival_due)
        self.replans.append(rec)
        self._pending.append((None, rec))
        return notes

    # ------------------------------------------------------------- the monitor

    def positions_at(self, t: float) -> dict[str, tuple[float, float, float]]:
        """Every vehicle with fresh telemetry, carried to the instant t: (north, east, down),
        for the separation is a distance in space (the failsafe's altitude layers)."""
        pos: dict[str, tuple[float, float, float]] = {}
        est = self.leader.estimate(t) if len(self.leader) else None
        latest = self.leader.latest
        fresh = latest is not None and t - latest.time <= self.settings.leader_timeout
        if est is not None and fresh:
            pos[LEADER] = (est.north, est.east, latest.down)
        for f in self._each():
            if f.fix is not None and t - f.fix.time <= self.settings.follower_timeout:
                pos[f.member.name] = _at3(f.fix, t)
        return pos

    def _monitors(self, sysid: int, t: float) -> bool:
        """Whether this follower's fix at t runs the monitor: the master's (the timeline's), or,
        while the master's telemetry is stale (lost, its link cut), the first follower in order
        with fresh telemetry, so the monitor never stops while anyone is flying."""
        if sysid == self.master:
            return True
        timeout = self.settings.follower_timeout
        for s in self.order:
            g = self.followers[s]
            if g.fix is not None and t - g.fix.time <= timeout:
                return s == sysid
        return False

    def _monitor(self, t: float) -> list[Tagged]:
        pos = self.positions_at(t)
        if len(pos) < 2:
            return []
        d_min = self.formation.min_separation
        # separation_at's pairs as plain (a, b, distance), the same hypot of the same floats
        # in the same order: the report (one object a pair) is made only when it is logged.
        pairs = _pair_distances(pos)
        c = pairs[0]  # the closest: the first of the least distance, as report.closest
        for p in pairs:
            if p[2] < c[2]:
                c = p
        ca, cb, cd = c
        rep = None
        if len(self.separation_trace) < TRACE_LIMIT:
            self.separation_trace.append((t, cd))
        if self.measured_min is None or cd < self.measured_min[0]:
            self.measured_min = (cd, (ca, cb), t)
        out: list[Tagged] = []
        if t - self._last_sep_log >= SEPARATION_LOG_PERIOD:
            self._last_sep_log = t
            rep = separation_at(t, pos, d_min)
            out.append((None, SeparationSample(t, rep)))
        rearm = d_min + SEPARATION_HYSTERESIS
        if cd < rearm or self.breached:  # else no pair is below the limit or held breached
            for a, b, d in pairs:
                key = (a, b)
                if d < d_min and key not in self.breached:
                    self.breached.add(key)
                    if rep is None:
                        rep = separation_at(t, pos, d_min)
                    out.append((None, SeparationSample(t, rep)))
                    out.append((None, Notice(t, "warning", (
                        f"separation {a}/{b} {d:.1f} m below min_separation {d_min:g} m"
                    ))))
                elif d >= rearm:
                    self.breached.discard(key)
        abort_at = self.formation.abort_distance
        if cd < abort_at:
            if any(f.core.state in ACTIVE for f in self._each()):
                if not self.aborted:
                    out += self.abort(t, (f"{ca} and {cb} {cd:.1f} m apart, below "
                                          f"separation_abort {abort_at:g} m"))
            elif self.watch_until is not None or any(
                f.core.state is State.FAILSAFE for f in self._each()
            ):
                if rep is None:
                    rep = separation_at(t, pos, d_min)
                out += self._breach_in_failsafe(t, rep, abort_at)
        elif self.breached_in_failsafe:
            if rep is None:
                rep = separation_at(t, pos, d_min)
            self._rearm_in_failsafe(rep, abort_at)
        return out

    def _breach_in_failsafe(self, t: float, rep: SeparationReport, abort_at: float):
        """Below separation_abort with no follower left to abort (every one in failsafe, on its
        separated loiter, or stopped): nothing more can be commanded that is known to be
        safer than the loiters already given, but it is said, every pair once (critical:
        event and STATUSTEXT), so a failsafe that brings two vehicles together is never
        silent."""
        out: list[Tagged] = []
        for p in rep.pairs:
            key = (p.a, p.b)
            if p.distance < abort_at and key not in self.breached_in_failsafe:
                self.breached_in_failsafe.add(key)
                out.append((None, Notice(t, "critical", (
                    f"separation {p.a}/{p.b} {p.distance:.1f} m below separation_abort "
                    f"{abort_at:g} m in the failsafe (no follower left to abort)"))))
        self._rearm_in_failsafe(rep, abort_at)
        return out

    def _rearm_in_failsafe(self, rep: SeparationReport, abort_at: float) -> None:
        for p in rep.pairs:
            if p.distance >= abort_at + SEPARATION_HYSTERESIS:
                self.breached_in_failsafe.discard((p.a, p.b))

    # ----------------------------------------------------------------- the end

    def _check_done(self) -> list[Tagged]:
        if self.state is not FleetState.FLYING:
            return []
        for f in self._flist:  # all(ended or out), written out: this runs on every fix
            if not (f.out or f.core.state in _STOPPED):
                return []
        if all(f.released or f.out for f in self._each()):
            self.state = FleetState.ENDED
            reasons = {f.core.end_reason for f in self._each()}
            self.end_reason = "; ".join(sorted(r for r in reasons if r))
            # Followers sent anywhere by a failsafe (a separated loiter, or RTL, which takes
            # them all to their homes) are still flying near each other: the monitor keeps
            # measuring and reporting them for the watch time.
            if any(f.loiter is not None or f.core.state is State.FAILSAFE
                   for f in self._each()):
                self.watch_until = self._now + LOITER_WATCH_S
            return [(None, Transition(self._now, State.ENGAGING, State.ENDED,
                                      f"formation ended: {self.end_reason}"))]
        return []

    def _replan_min(self) -> dict | None:
        """The closest approach of the re-planned ideal trajectories that were flown."""
        best = None
        for r in self.replans:
            rep = r.replan.separation
            if r.replan.verdict == "none" or rep is None or rep.closest is None:
                continue
            if best is None or rep.distance < best[1].distance:
                best = (r.time, rep.closest)
        if best is None:
            return None
        t, c = best
        return {"distance": c.distance, "pair": [c.a, c.b], "replan_time": t,
                "time": t + c.time}

    def summary(self) -> dict:
        """The formation's keys of interfaces.md ("formation"); per follower: the core's."""
        arrivals = []
        per = []
        for f in self._each():
            s = f.core.summary()
            s["sysid"] = f.member.sysid
            s["output"] = f.member.output
            eng = f.core.engaged
            if eng is not None and eng.arrival is not None:
                arrivals.append(eng.arrival)
                s["arrival_time"] = eng.arrival
            s["stopped_alone"] = f.out
            per.append(s)
        plan = self.plan
        planned = plan.planned_separation.to_json() if plan and plan.planned_separation else None
        measured = None
        if self.measured_min is not None:
            d, pair, t = self.measured_min
            measured = {"distance": d, "pair": list(pair), "time": t}
        form = {
            "state": self.state.value,
            "followers": len(self.order),
            "engagement_time": self.engagement_time,
            "release_time": self.release_time,
            "arrival_due": self.arrival_due,
            "reached": len(arrivals),
            "arrival_spread_s": (max(arrivals) - min(arrivals)) if len(arrivals) >= 2 else (
                0.0 if arrivals else None),
            "feasible_engagement_time": plan.common_set.to_json() if plan else None,
            "separation_feasible": plan.separation_feasible.to_json() if plan else None,
            "min_separation": {
                "limit": self.formation.min_separation,
                "abort": self.formation.abort_distance,
                "planned": planned and {k: planned[k] for k in ("distance", "pair", "time")},
                "measured": measured,
            },
            "assignment": list(plan.assignment) if plan else None,
            "refusal": self.refusal,
            "binding": list(self.binding),
            "aborted": self.aborted,
            "end_reason": self.end_reason,
            # manoeuvre re-plans, separation re-checked (guidance.md sections 11-12)
            "replans": len(self.replans),
            "replans_adjusted": sum(r.replan.verdict == "slipped" for r in self.replans),
            "arrival_slip_s": self.arrival_slip,
            "replan_refusal": self.replan_refusal,
            "replan_min_separation": self._replan_min(),
        }
        return {"followers": per, "formation": form}


# ------------------------------------------------------------ WP_LOITER_RAD from the vehicles

LOITER_RADIUS_PARAM = "WP_LOITER_RAD"
PARAM_RETRY_S = 1.0  # telemetry seconds between two PARAM_REQUEST_READs of one follower
PARAM_ATTEMPTS = 5  # requests before the configured radius is used (with a warning)


@dataclass(frozen=True)
class ParamRead:
    """Ask follower `sysid` for WP_LOITER_RAD (PARAM_REQUEST_READ by name, index -1)."""

    time: float
    sysid: int
    attempt: int


@dataclass(frozen=True)
class ParamFallback:
    """No answer after PARAM_ATTEMPTS requests: the configured radius stands."""

    time: float
    sysid: int
    radius: float


class LoiterRadiusReads:
    """Each follower's WP_LOITER_RAD, read as MAVProxy reads one parameter (`param fetch
    NAME`: mavutil `param_fetch_one`, a PARAM_REQUEST_READ by name with param_index -1, the
    vehicle answering with PARAM_VALUE; GCS_Param.cpp `handle_param_request_read`). A lost
    request or answer is repaired by asking again every PARAM_RETRY_S; after PARAM_ATTEMPTS
    unanswered requests the configured radius is used, and a late answer still replaces it.
    Pure: telemetry time and the set of followers heard in, requests out."""

    def __init__(self, sysids: Sequence[int], fallback: float) -> None:
        self.fallback = fallback
        self.radius: dict[int, float] = {}  # as reported (|WP_LOITER_RAD|)
        self._asked: dict[int, tuple[int, float]] = {}  # attempts made, time of the last
        self._pending = set(sysids)
        self.fell_back: set[int] = set()

    def due(self, now: float, heard: set[int] | frozenset[int]) -> list[ParamRead | ParamFallback]:
        out: list[ParamRead | ParamFallback] = []
        for sysid in sorted(self._pending & set(heard)):
            attempts, last = self._asked.get(sysid, (0, -math.inf))
            if now - last < PARAM_RETRY_S:
                continue
            if attempts >= PARAM_ATTEMPTS:
                self._pending.discard(sysid)
                self.fell_back.add(sysid)
                out.append(ParamFallback(now, sysid, self.fallback))
                continue
            self._asked[sysid] = (attempts + 1, now)
            out.append(ParamRead(now, sysid, attempts + 1))
        return out

    def answered(self, sysid: int, name: str, value: float) -> float | None:
        """The radius from a PARAM_VALUE of `sysid`, or None if it is not WP_LOITER_RAD (or not
        a usable radius: 0 or not finite)."""
        if name != LOITER_RADIUS_PARAM or not math.isfinite(value) or value == 0.0:
            return None
        self._pending.discard(sysid)
        self.fell_back.discard(sysid)
        self.radius[sysid] = abs(value)
        return abs(value)
