"""The asyncio runner: MAVLink links <-> the engagement core, on the telemetry clock.

Data flows one way: link -> typed telemetry (link.telemetry) -> local frame (geo) ->
engagement core (engagement.py, pure) -> actions -> MAVLink (link.commands) -> link.
This module owns every socket, task, signal and file; the core owns every decision.

`BaseService` is everything the one-follower `Service` and the formation's `FleetService`
share: the lifecycle, task supervision, stream keeping, lag metering, exit actions, the event
log and the status line. Each subclass says only what differs: how its links are opened, how
its core's outputs become MAVLink, and what its status line and summary show.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import signal
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, TextIO

from companion.config import Config
from companion.core.clock import TelemetryClock
from companion.core.engagement import (
    ACTIVE,
    Engagement,
    LinkLag,
    ModeCommand,
    Notice,
    Setpoint,
    State,
    Stop,
    Tick,
    Transition,
    settings_from_config,
)
from companion.core.fleet import (
    LOITER_RADIUS_PARAM,
    Fleet,
    LoiterRadiusReads,
    Member,
    ParamRead,
    Planned,
    PlanRequest,
    Replanned,
    Reposition,
    SeparationSample,
)
from companion.core.outputs import PlaneCommands, StatusWriter, VelocitySetpoint
from companion.core.pipeline import FleetPipeline, Pipeline
from companion.core.streams import (
    LagMeter,
    RateTable,
    Request,
    StreamKeeper,
    StreamNotice,
    StreamTarget,
)
from companion.geo import LocalFrame
from companion.guidance.separation import separation_at
from companion.link import commands as cmd
from companion.link._mav import mavlink2
from companion.link.connection import LinkClosed, LinkSet, open_links
from companion.link.recorder import EventLog, TlogRecorder
from companion.link.signing import parse_key
from companion.link.telemetry import (
    CommandAck,
    PositionSample,
    StatusText,
    TelemetryDecoder,
)

EXIT_OK, EXIT_ERROR, EXIT_INFEASIBLE = 0, 1, 3

# MAVLink message ids we ask for (common.xml); interval requests as ArduPilot understands
# them (MAV_CMD_SET_MESSAGE_INTERVAL, GCS_Common.cpp handle_command_set_message_interval).
MSG_GLOBAL_POSITION_INT = 33
MSG_WIND = 168
MSG_SYSTEM_TIME = 2
SYSTEM_TIME_INTERVAL_US = 1_000_000  # ArduPilot sends it in EXTENDED_STATUS, about 1 Hz
WIND_INTERVAL_US = 1_000_000  # ArduPilot streams WIND in EXTRA3, 1-2 Hz by default

SEVERITY = {"info": 6, "warning": 4, "critical": 2}  # MAV_SEVERITY_*
# What ArduPilot's default stream groups carry (the SRn_ groups of ArduCopter/ArduPlane
# GCS_Mavlink.cpp: RAW_SENSORS, EXTENDED_STATUS, POSITION, RC_CHANNELS, EXTRA1-3) that the
# service never reads (it reads link/telemetry.py's decoders, TIMESYNC and PARAM_VALUE).
# Their frames are CRC-checked, recorded and counted in message_rates_hz, not parsed
# (Link.skip_unused): 60 % of the frames of the formation demo.
UNREAD_TELEMETRY = (
    "RAW_IMU", "SCALED_IMU2", "SCALED_IMU3", "SCALED_PRESSURE", "SCALED_PRESSURE2",
    "SCALED_PRESSURE3", "SYS_STATUS", "POWER_STATUS", "MCU_STATUS", "MEMINFO",
    "MISSION_CURRENT", "GPS_RAW_INT", "GPS_RTK", "GPS2_RAW", "GPS2_RTK",
    "NAV_CONTROLLER_OUTPUT", "FENCE_STATUS", "POSITION_TARGET_GLOBAL_INT",
    "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW", "RC_CHANNELS", "RC_CHANNELS_RAW", "ATTITUDE",
    "SIMSTATE", "AHRS2", "PID_TUNING", "VFR_HUD", "AHRS", "HWSTATUS", "RANGEFINDER",
    "DISTANCE_SENSOR", "BATTERY_STATUS", "EKF_STATUS_REPORT", "VIBRATION", "ESC_TELEMETRY_1_TO_4",
    "EXTENDED_SYS_STATE", "ATTITUDE_QUATERNION", "ESTIMATOR_STATUS",
)  # fmt: skip
_UNREAD_IDS = {
    cls.id: name for cls in mavlink2.mavlink_map.values()
    if (name := cls.msgname) in UNREAD_TELEMETRY
}


WATCHDOG_MIN_WALL_S = 0.3
WATCHDOG_PERIOD_S = 0.1  # telemetry drives the ticks; the watchdog only notices silence
# Link health: streams checked once a telemetry second; TIMESYNC every 0.25 s of wall time (the
# lag it measures is wall time: at 20x a 0.25 s cadence is 5 telemetry seconds).
STREAM_CHECK_S = 1.0
TIMESYNC_PERIOD_S = 0.25
# The stub's (or a SITL's) clock must keep up with the asked speed-up: measured after this much
# wall time, below this fraction the run is stopped (its telemetry would arrive late).
RATE_CHECK_WALL_S = 0.5
RATE_MIN_FRACTION = 0.9
TRACE_LIMIT = 200_000  # rows kept for the end-of-run figures (about 3 h at 20 Hz)


@dataclass(frozen=True)
class TraceRow:
    """One tick as flown: follower and leader (local NED), and the setpoint sent."""

    time: float
    follower_north: float
    follower_east: float
    leader_north: float
    leader_east: float
    follower_speed: float
    follower_course_deg: float
    leader_speed: float
    v_north: float
    v_east: float
    v_down: float
    course_deg: float
    ground_speed: float
    airspeed: float
    closing_distance: float


@dataclass
class ServiceReport:
    exit_code: int
    summary: dict[str, Any]
    events: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class VehicleLink:
    """One open link, its command sender, and the sysids it carries."""

    link: Any
    sender: cmd.CommandSender
    sysids: set[int]


def link_stats(link) -> dict[str, Any]:
    """A link's counters for the summary."""
    return {
        "bad_data": link.stats.bad_data,
        "accepted": link.stats.accepted,
        "skipped": link.stats.skipped,
        "filtered_sysid": dict(link.stats.filtered_sysid),
        **link.signing_counters(),
    }


def stream_targets(vehicles: Iterable[tuple[str, int]], rate_hz: float) -> tuple[StreamTarget, ...]:
    """The streams asked of each vehicle: positions at the guidance rate and SYSTEM_TIME from
    everyone (the clocks are tied through it), WIND from the followers (the first vehicle
    is the leader)."""
    targets: list[StreamTarget] = []
    for i, (who, sysid) in enumerate(vehicles):
        targets += [
            StreamTarget(who, sysid, MSG_GLOBAL_POSITION_INT, "GLOBAL_POSITION_INT", rate_hz),
            StreamTarget(who, sysid, MSG_SYSTEM_TIME, "SYSTEM_TIME",
                         1e6 / SYSTEM_TIME_INTERVAL_US),
        ]
        if i > 0:
            targets.append(StreamTarget(who, sysid, MSG_WIND, "WIND", 1e6 / WIND_INTERVAL_US))
    return tuple(targets)


def trace_row(core: Engagement, sp: Setpoint) -> TraceRow | None:
    """The row for one setpoint of `core`, or None before both vehicles are known."""
    f, est = core.follower, core.leader.estimate(sp.time)
    if f is None or est is None:
        return None
    return TraceRow(
        sp.time, f.north, f.east, est.north, est.east, math.hypot(f.v_north, f.v_east),
        math.degrees(math.atan2(f.v_east, f.v_north)) % 360.0, est.speed, sp.v_north,
        sp.v_east, sp.v_down, sp.course_deg, sp.ground_speed, sp.airspeed, sp.closing_distance,
    )  # fmt: skip


class BaseService:
    """The I/O shell shared by one follower (`Service`) and a formation (`FleetService`).

    `core` takes `handle(Stop|Tick)` (an Engagement, or a fleet.Fleet); `pipeline` turns
    telemetry into its events; `vehicles` is (who, sysid) for the leader first, then each
    follower, the first of them the master timeline. Subclasses open the links
    (`_open_links`), turn outputs into MAVLink (`_dispatch`) and say what the status line,
    the summary and the exit code are.
    """

    def __init__(
        self,
        cfg: Config,
        settings,
        core,
        pipeline,
        vehicles: tuple[tuple[str, int], ...],
        *,
        monotonic: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
        status: TextIO | None = sys.stderr,
        status_period_s: float = 0.5,
        install_signals: bool = True,
        trace: bool = False,
        errors: TextIO | None = sys.stderr,
        expected_time_rate: float | None = None,
    ) -> None:
        self.cfg = cfg
        self.settings = settings
        self.core = core
        self.pipeline = pipeline
        self._vehicles = vehicles
        self._follower_order = tuple(sysid for _, sysid in vehicles[1:])
        self._follower_sysids = frozenset(self._follower_order)
        self._timeline_sysid = vehicles[1][1]
        self._origin_logged = False
        self.decoder = TelemetryDecoder()
        self._monotonic, self._wall = monotonic, wall
        self._status = (
            StatusWriter(status, period_s=status_period_s) if status is not None else None
        )
        self._install_signals = install_signals
        self.recorder: TlogRecorder | None = None
        self.events: EventLog | None = None
        self._links: list[VehicleLink] = []
        self._link_of: dict[int, VehicleLink] = {}
        self.counts = {
            "leader_fixes": 0,
            "follower_fixes": 0,
            "setpoints": 0,
            "commands": 0,
            "acks_denied": 0,
            "stale_dropped": 0,
        }
        self.event_list: list[dict[str, Any]] = []
        # Per-tick rows for end-of-run figures (the demo); off for `run`, which may fly for
        # hours and must not grow in memory.
        self.trace: list[TraceRow] = []
        self._tracing = trace
        self._done = asyncio.Event()
        self._tasks: list[asyncio.Task] = []
        self._stop_reason: str | None = None
        self._mode_tasks: list[asyncio.Task] = []
        self._errors = errors
        self.failure: str | None = None
        self._expected_rate = expected_time_rate
        self._rate_warned = False
        self._fix_span: tuple[tuple[float, float], tuple[float, float]] | None = None
        self._heard: set[int] = set()
        self._planning = False  # a formation plan is being made: no TIMESYNC is sent
        self._last_fix_local: dict[int, float] = {}
        self.streams = StreamKeeper(stream_targets(vehicles, cfg.mavlink.rate_hz))
        self.rates = RateTable()
        self.lag_meters = {who: LagMeter() for who, _ in vehicles}
        self._names: dict[int, str] = {}
        for who, sysid in vehicles:
            self._names[sysid] = f"{self._names[sysid]}+{who}" if sysid in self._names else who

    def _receive_clock(self) -> float:
        """Receive times: wall clock to the microsecond, exactly as the tlog stores them, so
        a replay of the tlog gives the engagement core identical inputs."""
        return round(self._wall() * 1e6) / 1e6

    @property
    def frame(self) -> LocalFrame | None:
        return self.pipeline.frame

    @property
    def clock(self) -> TelemetryClock:
        return self.pipeline.clock

    # ------------------------------------------------------------ what differs

    async def _open_links(self) -> None:
        """Open the links into self._links / self._link_of (OSError, ValueError: refused)."""
        raise NotImplementedError

    def _start_fields(self) -> dict[str, Any]:
        """The connections named in the `start` event."""
        raise NotImplementedError

    def _exit_code(self) -> int:
        raise NotImplementedError

    def _dispatch(self, outputs) -> None:
        raise NotImplementedError

    def _status_line(self) -> str:
        raise NotImplementedError

    def summary(self) -> dict[str, Any]:
        raise NotImplementedError

    def _lag_outputs(self, who: str, sysid: int, now: float, lag: float):
        """A measured link lag, as the core's event."""
        raise NotImplementedError

    def _tag(self, sysid: int | None) -> dict[str, Any]:
        """The fields that name a follower in an event (none with one follower)."""
        return {}

    def _follower_name(self, sysid: int) -> str:
        return "the follower"

    def _mode_accepted(self, sysid: int, mode: str, now: float):
        """A mode command the follower acknowledged, as the core's event (if it takes one)."""
        return ()

    # ---------------------------------------------------------------- lifecycle

    async def run(self) -> ServiceReport:
        m = self.cfg.mavlink
        if m.record:
            self.recorder = TlogRecorder(m.record, wall_clock=self._wall)
            self.events = EventLog.beside(m.record, wall_clock=self._wall)
        try:
            await self._open_links()
        except (OSError, ValueError) as exc:
            # Before any link is open: no exit action to command, but the same one stderr
            # line as any other failure (a port taken by another process is the usual cause)
            self.failure = f"cannot open links: {exc}"
            self._error_line()
            self._log("error", text=self.failure)
            self._close_records()
            return ServiceReport(EXIT_ERROR, {"error": self.failure}, self.event_list)
        self._log("start", **self._start_fields(), output=m.output, config=self.cfg.source,
                  config_text=self._config_text())
        loop = asyncio.get_running_loop()
        if self._install_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(NotImplementedError, RuntimeError):
                    loop.add_signal_handler(sig, self.request_stop, f"signal {sig.name}")
        try:
            for vl in self._links:
                # Called from the link's reader as each frame is parsed: no queue and no extra
                # event-loop pass between a datagram and the setpoint it causes.
                vl.link.add_listener(self._on_received)
                vl.link.skip_unused(_UNREAD_IDS, self._on_skipped)
                vl.link.add_failure_listener(lambda why: self._fail("link", why))
            self._spawn(self._watchdog(), "watchdog")
            self._spawn(self._keep_streams(), "streams")
            self._spawn(self._measure_lag(), "timesync")
            for coro, name in self._extra_tasks():
                self._spawn(coro, name)
            if self.recorder is not None:
                self._spawn(self.recorder.run_periodic_flush(), "tlog flush")
            if self.events is not None:
                self._spawn(self.events.run_periodic_flush(), "event log flush")
            await self._done.wait()
            await self._finish()
        finally:
            if self._install_signals:
                for sig in (signal.SIGINT, signal.SIGTERM):
                    with contextlib.suppress(NotImplementedError, RuntimeError):
                        loop.remove_signal_handler(sig)
            for task in self._tasks:
                task.cancel()
            for task in self._tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
            for vl in self._links:
                vl.link.close()
            self._close_records()
        summary = self.summary()
        if self._status is not None:
            self._status.close()
        return ServiceReport(self._exit_code(), summary, self.event_list)

    def _config_text(self) -> str | None:
        try:
            with open(self.cfg.source, encoding="utf-8") as fh:
                return fh.read()
        except OSError:
            return None

    def request_stop(self, reason: str = "stop requested") -> None:
        """SIGINT/SIGTERM or a caller: stop commanding, command exit_action, end."""
        if self._stop_reason is None:
            self._stop_reason = reason
            now = self.clock.now(self._receive_clock())
            self._dispatch(self.core.handle(Stop(now, reason)))
            self._done.set()

    async def _finish(self) -> None:
        # Give mode commands (exit/failsafe action) a chance to be acknowledged.
        pending = [t for t in self._mode_tasks if not t.done()]
        if pending:
            await asyncio.wait(pending, timeout=2.0)
        if self._expected_rate is not None:
            self._check_time_rate(-math.inf)  # a short run ends before the check in the loop
        try:
            self._log("end", summary=self.summary())
        except Exception as exc:  # the event log itself failed: still say so
            self._fail("event log", f"{type(exc).__name__}: {exc}")

    # -------------------------------------------------------------- supervision

    def _spawn(self, coro, name: str) -> asyncio.Task:
        task = asyncio.create_task(coro, name=name)
        task.add_done_callback(self._task_done)
        self._tasks.append(task)
        return task

    def _task_done(self, task: asyncio.Task) -> None:
        """Every background task runs until the service ends: one that raises, or returns
        early, would leave the service without its watchdog (no lost-link failsafe) or its
        records, with nobody told. Stop loudly instead."""
        if task.cancelled():
            return
        exc = task.exception()
        if exc is not None:
            self._fail(task.get_name(), f"{type(exc).__name__}: {exc}")
        elif not self._done.is_set():
            self._fail(task.get_name(), "ended unexpectedly")

    def _fail(self, where: str, why: str) -> None:
        """An internal failure: the exit action commanded if engaged, an error event, one
        stderr line naming the cause, records flushed (in run's finally), exit 1."""
        if self.failure is not None:
            return
        self.failure = f"{where}: {why}"
        self._error_line()
        self._log("error", where=where, text=why)
        if self._stop_reason is None:
            self._stop_reason = f"internal error ({where})"
            try:
                now = self.clock.now(self._receive_clock())
                self._dispatch(self.core.handle(Stop(now, f"internal error in {where}: {why}")))
            except Exception as exc:  # noqa: BLE001 - already failing; the cause is named above
                with contextlib.suppress(Exception):
                    self._log("error", where="exit action", text=f"{type(exc).__name__}: {exc}")
        self._done.set()

    def _error_line(self) -> None:
        """The one stderr line of a failure (self.failure), as `companion: error: ...`."""
        if self._errors is not None:
            with contextlib.suppress(Exception):
                self._errors.write(f"companion: error: {self.failure}\n")
                self._errors.flush()

    def _close_records(self) -> None:
        if self.recorder is not None:
            self.recorder.close()
        if self.events is not None:
            self.events.close()

    def _spawn_side_task(self, coro, name: str) -> None:
        """A task that ends by itself (a command and its ACK, a plan): awaited at the end for
        its ACK; one that raises stops the service."""
        task = asyncio.create_task(coro, name=name)
        task.add_done_callback(self._request_done)
        self._mode_tasks.append(task)

    def _request_done(self, task: asyncio.Task) -> None:
        if not task.cancelled() and task.exception() is not None:
            exc = task.exception()
            self._fail(task.get_name(), f"{type(exc).__name__}: {exc}")

    def _extra_tasks(self) -> list[tuple[Any, str]]:
        """Background tasks a subclass adds to the common ones (supervised alike)."""
        return []

    # ------------------------------------------------------------------ receive

    def _on_skipped(self, sysid: int, msgid: int, receive_time: float) -> None:
        """A frame of UNREAD_TELEMETRY: heard, and in message_rates_hz, nothing more."""
        self._heard.add(sysid)
        if self.clock.started:
            self.rates.observe(sysid, _UNREAD_IDS[msgid], self.clock.now(receive_time))

    def _on_received(self, rx) -> None:
        """Every frame from the vehicles, also after the end: the exit/failsafe mode
        command's ACK is still due then. The decoder and the core are fuzzed never to raise:
        an exception here is a bug, and it stops the service loudly (never hidden)."""
        try:
            msg = rx.msg
            sysid = msg.get_srcSystem()
            self._heard.add(sysid)
            mtype = msg.get_type()
            if self.clock.started:
                now = self.clock.now(rx.receive_time)
                self.rates.observe(sysid, mtype, now)
                self.streams.observe(sysid, mtype, now)
            if mtype == "TIMESYNC":
                self._on_timesync(msg, sysid)
                return
            value = self.decoder.decode(msg, rx.receive_time)
            if value is not None:
                self._on_telemetry(value)
        except Exception as exc:
            self._fail("receive", f"{type(exc).__name__}: {exc}")

    def _on_telemetry(self, v) -> None:
        self._dispatch(self.pipeline.feed(v))
        sysid = getattr(v, "sysid", None)
        if isinstance(v, PositionSample):
            if sysid in self._follower_sysids:
                self._last_fix_local[sysid] = v.receive_time
            if sysid != self._timeline_sysid:
                return
            first = self._fix_span[0] if self._fix_span else (v.receive_time, v.time_boot_s)
            self._fix_span = (first, (v.receive_time, v.time_boot_s))
            if self.frame is not None and not self._origin_logged:
                self._origin_logged = True
                self._log("origin", lat=self.frame.lat0, lon=self.frame.lon0, alt=self.frame.alt0)
            self._maybe_status()
            d = self.cfg.mavlink.duration
            p = self.pipeline
            if d is not None and p.last_follower_time - p.first_time >= d:
                self.request_stop(f"duration {d:g} s reached")
        elif isinstance(v, CommandAck):
            vl = self._link_of.get(sysid)
            if vl is not None:
                vl.sender.handle_ack(v)
            if v.result not in (0, 5):  # ACCEPTED, IN_PROGRESS
                self.counts["acks_denied"] += 1
                self._log("ack", **self._tag(sysid), command=v.command, result=v.result_name)
        elif isinstance(v, StatusText) and sysid in self._follower_sysids:
            self._log("statustext", sysid=sysid, **self._tag(sysid), text=getattr(v, "text", ""))

    async def _watchdog(self) -> None:
        """Time passes even when telemetry stops: the clock's estimate drives timeouts. A
        follower whose own link is silent in wall time while the master's is not is ticked
        alone (a formation)."""
        master = self._timeline_sysid
        while True:
            await asyncio.sleep(WATCHDOG_PERIOD_S)
            if not self.clock.started:
                continue
            local = self._receive_clock()
            now = self.clock.now(local)
            # Telemetry time is extrapolated from the wall clock at the learnt rate (20x against
            # the stub): a process starved of CPU for 0.1 s would "see" 2 s pass. Only a silence
            # that is also long in wall time is a lost link, not a scheduling hiccup.
            if local - self.clock.last_local >= WATCHDOG_MIN_WALL_S:
                self._dispatch(self.core.handle(Tick(now)))
                continue
            silent = [
                s for s in self._follower_order
                if s != master
                and local - self._last_fix_local.get(s, -math.inf) >= WATCHDOG_MIN_WALL_S
            ]  # fmt: skip
            if silent:
                self._dispatch(self.core.tick(silent, now))

    async def _keep_streams(self) -> None:
        """Ask each vehicle for its streams once it has been heard (pymavlink's udpin drops
        writes to a peer it has not heard), check the COMMAND_ACK, measure what arrives, and
        ask again when a rate falls (streams.py says why it does on ArduPilot)."""
        last_check = -math.inf
        warned_silent = False
        started = self._monotonic()
        while True:
            await asyncio.sleep(0.05)
            self._check_time_rate(started)
            if not warned_silent and self._monotonic() - started > 3.0:
                missing = [who for who, sysid in self._vehicles if sysid not in self._heard]
                if missing:
                    warned_silent = True
                    self._notice_console(f"nothing heard yet from the {', '.join(missing)}")
            now = self.clock.now(self._receive_clock()) if self.clock.started else 0.0
            first = any(t.sysid in self._heard for t in self.streams.targets)
            if now - last_check < STREAM_CHECK_S and not (first and last_check == -math.inf):
                continue
            last_check = now
            for action in self.streams.due(now, frozenset(self._heard)):
                if isinstance(action, Request):
                    self._log("stream_request", who=action.target.who, message=action.target.name,
                              rate_hz=action.target.rate_hz, reason=action.reason)
                    self._spawn_request(action.target)
                elif isinstance(action, StreamNotice):
                    self._stream_notice(action)

    def _spawn_request(self, target: StreamTarget) -> None:
        self._spawn_side_task(self._request_stream(target), f"stream {target.name}")

    def _link_for(self, sysid: int) -> VehicleLink:
        return self._link_of[sysid]

    async def _request_stream(self, target: StreamTarget) -> None:
        sender = self._link_for(target.sysid).sender
        msg = cmd.set_message_interval(target.sysid, 1, target.msgid, target.interval_us)
        try:
            ack = await sender.send(msg)
            result = ack.result_name.removeprefix("MAV_RESULT_")
        except cmd.CommandTimeout:
            result = "TIMEOUT"
        except LinkClosed:
            return
        self._log("stream_ack", who=target.who, message=target.name, result=result)
        for notice in self.streams.acked(target, result):
            self._stream_notice(notice)

    def _stream_notice(self, n: StreamNotice) -> None:
        self._log("stream", who=n.target.who, message=n.target.name, severity=n.severity,
                  text=n.text)
        self._send_follower(cmd.statustext(f"companion: {n.text}"[:50], SEVERITY[n.severity]))
        self._notice_console(n.text)

    def _check_time_rate(self, started: float) -> None:
        """`--speedup` asks the simulator for N telemetry seconds per wall second; one that
        cannot keep up (CPU-bound) is not itself a fault (everything here runs on telemetry
        time), but it is not what was asked, and the lag it brings is: warn once, and let the
        lag limit (max_telemetry_lag) decide whether commanding can go on."""
        if self._expected_rate is None or self._rate_warned:
            return
        if self._monotonic() - started < RATE_CHECK_WALL_S or self._fix_span is None:
            return
        # Over the whole run, not the clock's short window: a simulator that falls behind
        # catches up in bursts, and a burst looks faster than asked.
        (w0, t0), (w1, t1) = self._fix_span
        if w1 - w0 < 0.05:
            return
        rate = (t1 - t0) / (w1 - w0)
        if rate < RATE_MIN_FRACTION * self._expected_rate:
            self._rate_warned = True
            text = (
                f"the simulator runs at {rate:.0f}x, below the {self._expected_rate:g}x asked "
                "(it cannot keep up on this machine)"
            )
            self._log("notice", severity="warning", text=text, time=self.clock.now(
                self._receive_clock()))
            self._notice_console(text)

    async def _measure_lag(self) -> None:
        """TIMESYNC round trips to each vehicle (streams.LagMeter); the lag goes to the core,
        which stops commanding past max_telemetry_lag."""
        use_target = "target_system" in mavlink2.MAVLink_timesync_message.fieldnames
        while True:
            await asyncio.sleep(TIMESYNC_PERIOD_S)
            if self._planning:
                continue
            local = self._monotonic()
            ts1 = int(local * 1e9)
            for who, sysid in self._vehicles:
                if sysid not in self._heard:
                    continue
                self.lag_meters[who].sent(ts1, local)
                self.lag_meters[who].forget_older_than(local - 30.0)
                if use_target:
                    msg = mavlink2.MAVLink_timesync_message(0, ts1, sysid, 1)
                else:
                    msg = mavlink2.MAVLink_timesync_message(0, ts1)
                with contextlib.suppress(LinkClosed):
                    self._link_for(sysid).link.send(msg)

    def _on_timesync(self, msg, sysid: int) -> None:
        if msg.tc1 == 0:
            return  # a request from someone else; the vehicles answer those
        for who, sid in self._vehicles:
            if sid != sysid:
                continue
            meter = self.lag_meters[who]
            if meter.reply(int(msg.ts1), self._monotonic()) is None:
                continue
            lag = meter.lag(self.clock.rate())
            if lag is not None and self.clock.started:
                now = self.clock.now(self._receive_clock())
                self._dispatch(self._lag_outputs(who, sysid, now, lag))

    # ------------------------------------------------------------------- actions

    def _send_follower(self, msg, sysid: int | None = None) -> None:
        """To one follower's link, or (None) once on every link that carries a follower."""
        if sysid is not None:
            try:  # every setpoint comes here: no context manager on the hot path
                self._link_of[sysid].link.send(msg)
            except LinkClosed:
                pass
            return
        for vl in self._links:
            if vl.sysids & self._follower_sysids:
                with contextlib.suppress(LinkClosed):
                    vl.link.send(msg)

    def _notice(self, out: Notice, sysid: int | None = None) -> None:
        """A core's notice: the event log, a STATUSTEXT to the follower(s), the console."""
        self._log("notice", severity=out.severity, text=out.text, time=out.time,
                  **self._tag(sysid))
        who = "" if sysid is None else f"f{sysid} "
        self._send_follower(
            cmd.statustext(f"companion: {who}{out.text}"[:50], SEVERITY.get(out.severity, 6)),
            sysid,
        )
        self._notice_console(f"{who}{out.text}")

    def _log_transition(self, out: Transition, sysid: int | None = None) -> None:
        self._log("transition", old=out.old.value, new=out.new.value, reason=out.reason,
                  time=out.time, **self._tag(sysid))

    def _command_setpoint(self, sysid: int, sp: Setpoint, output: str, plane: PlaneCommands,
                          boot_s: float, counts: Iterable[dict[str, int]]) -> None:
        """One setpoint as MAVLink: SET_POSITION_TARGET_LOCAL_NED velocities stamped with the
        follower's own boot time, or (arduplane) the GUIDED change commands it calls for."""
        if output == "velocity":
            self._send_follower(
                cmd.velocity_ned(sysid, 1, sp.v_north, sp.v_east, sp.v_down,
                                 time_boot_ms=int(round(boot_s * 1000.0))),
                sysid,
            )
            return
        for pc in plane.update(sp):
            for c in counts:
                c["commands"] += 1
            if pc.kind == "heading":
                msg = cmd.guided_change_heading(sysid, 1, pc.value,
                                                max_lateral_accel_mps2=pc.lateral_accel)
            elif pc.kind == "speed":
                msg = cmd.guided_change_speed(sysid, 1, pc.value)
            else:
                msg = cmd.guided_change_altitude(
                    sysid, 1, self.frame.alt0 + pc.value if self.frame else pc.value)
            self._send_follower(msg, sysid)

    def _trace(self, core: Engagement, sp: Setpoint, rows: list[TraceRow]) -> None:
        if not self._tracing or len(rows) >= TRACE_LIMIT:
            return
        row = trace_row(core, sp)
        if row is not None:
            rows.append(row)

    def _log_engagement(self, eng, start, head: dict[str, Any] | None = None, **path) -> None:
        """Everything needed to check the flight from the tlog alone (tests, replay): the
        geometry at the start (leader relative to the follower, the plan `start` from there)
        and, in `path`, the path flown (after any turn onto it); the arrival is due at
        t0 + engagement_time."""
        sc, st = eng.plan.scenario, start.scenario
        self._log(
            "engagement",
            **(head or {}),
            t0=eng.t0,
            engagement_time=eng.engagement_time,
            k=start.k,
            y_final=start.y_final,
            leader_course_deg=st.leader_course_deg,
            leader_x0=st.leader_x0,
            leader_y0=st.leader_y0,
            leader_speed=st.leader_speed,
            forward_clearance=sc.forward_clearance,
            lateral_clearance=sc.lateral_clearance,
            **path,
            origin_north=eng.frame.origin_north,
            origin_east=eng.frame.origin_east,
            frame_lat0=self.frame.lat0,
            frame_lon0=self.frame.lon0,
            frame_alt0=self.frame.alt0,
            position_tolerance=sc.guidance.position_tolerance,
        )

    def _command_mode(self, sysid: int, vtype: int | None, mc: ModeCommand) -> None:
        name = self._follower_name(sysid)
        if vtype is None:
            self._notice_console(f"cannot command {mc.mode} to {name}: type unknown "
                                 "(no HEARTBEAT)")
            return
        try:
            msg = cmd.do_set_mode(sysid, 1, mc.mode, vtype)
        except ValueError as exc:
            self._notice_console(str(exc))
            return
        self._log("mode_command", **self._tag(sysid), mode=mc.mode, reason=mc.reason)
        self._mode_tasks.append(asyncio.create_task(self._await_ack(sysid, msg, mc.mode, mc.mode)))

    async def _await_ack(self, sysid: int, msg, what: str, mode: str | None = None) -> None:
        name = self._follower_name(sysid)
        try:
            ack = await self._link_for(sysid).sender.send(msg)
        except cmd.CommandTimeout:
            self._notice_console(f"{what}: no COMMAND_ACK from {name}")
            self._log("mode_ack", **self._tag(sysid), mode=what, result="timeout")
            return
        except LinkClosed:
            return
        self._log("mode_ack", **self._tag(sysid), mode=what, result=ack.result_name)
        if ack.result == 0 and mode is not None and self.clock.started:
            now = self.clock.now(self._receive_clock())
            self._dispatch(self._mode_accepted(sysid, mode, now))
        if ack.result != 0:
            self._notice_console(f"{name} refused {what}: {ack.result_name}")

    # ------------------------------------------------------------------- display

    def _log(self, kind: str, **fields) -> None:
        rec = {"kind": kind, **fields}
        self.event_list.append(rec)
        if self.events is not None and not self.events.closed:
            try:
                self.events.log(kind, **fields)
            except Exception as exc:
                # A failing event log stops the service, but never blocks what called it (the
                # exit action is logged before it is sent).
                self._fail("event log", f"{type(exc).__name__}: {exc}")

    def _notice_console(self, text: str) -> None:
        if self._status is not None:
            self._status.notice(text)

    def _maybe_status(self) -> None:
        if self._status is None:
            return
        wall = self._monotonic()
        if self._status.due(wall):
            self._status.update(self._status_line(), wall)

    def _summary_tail(self, out: dict[str, Any]) -> dict[str, Any]:
        """What every summary ends with: counters, rates, streams, lags, links, the error."""
        out["counts"] = dict(self.counts, **vars(self.pipeline.counts))
        out["telemetry_rejected"] = dict(self.decoder.rejected)
        out["time_rate"] = self.clock.rate()
        now = self.clock.now(self._receive_clock()) if self.clock.started else 0.0
        out["streams"] = self.streams.report(now)
        out["message_rates_hz"] = self.rates.report(now, self._names)
        out["telemetry_lag"] = {
            who: {
                **self._lag_fields(who),
                "max_round_trip_wall_s": round(meter.max_rtt, 6),
                "timesync_replies": meter.replies,
            }
            for who, meter in self.lag_meters.items()
        }
        out["links"] = self._links_summary()
        out["max_telemetry_lag"] = self.cfg.mavlink.max_telemetry_lag
        if self.failure is not None:
            out["error"] = self.failure
        return out

    def _lag_fields(self, who: str) -> dict[str, Any]:
        return {}

    def _links_summary(self) -> dict[str, Any]:
        return {
            ",".join(str(s) for s in sorted(vl.sysids)): link_stats(vl.link) for vl in self._links
        }


# =========================================================================== one follower


class Service(BaseService):
    """One engagement over MAVLink. `await Service(cfg).run()` returns a ServiceReport."""

    def __init__(self, cfg: Config, **kw) -> None:
        m = cfg.mavlink
        settings = settings_from_config(cfg)
        core = Engagement(cfg.scenario, settings)
        pipeline = Pipeline(core, m.leader_sysid, m.follower_sysid)
        super().__init__(cfg, settings, core, pipeline,
                         (("leader", m.leader_sysid), ("follower", m.follower_sysid)), **kw)
        self.links: LinkSet | None = None
        self.sender: cmd.CommandSender | None = None
        self.leader_sender: cmd.CommandSender | None = None
        self._plane = PlaneCommands(cfg.scenario.follower.min_turn_radius)

    async def _open_links(self) -> None:
        m = self.cfg.mavlink
        self.links = await open_links(
            m.leader,
            m.follower,
            leader_sysid=m.leader_sysid,
            follower_sysid=m.follower_sysid,
            companion_sysid=m.source_system or None,
            clock=self._receive_clock,
            recorder=self.recorder,
            signing_key=parse_key(m.signing_key) if m.signing_key else None,
            require_signing=m.require_signing,
            queue_size=0,
        )
        self.sender = cmd.CommandSender(self.links.follower)
        self.leader_sender = (
            self.sender if self.links.shared else cmd.CommandSender(self.links.leader)
        )
        follower = VehicleLink(self.links.follower, self.sender, {m.follower_sysid})
        self._links = [follower]
        if self.links.shared:
            follower.sysids.add(m.leader_sysid)
            leader = follower
        else:
            leader = VehicleLink(self.links.leader, self.leader_sender, {m.leader_sysid})
            self._links.append(leader)
        self._link_of = {m.leader_sysid: leader, m.follower_sysid: follower}

    def _start_fields(self) -> dict[str, Any]:
        m = self.cfg.mavlink
        return {"leader": m.leader, "follower": m.follower}

    def _exit_code(self) -> int:
        if self.failure is not None:
            return EXIT_ERROR
        if self.core.refusal is not None:
            return EXIT_INFEASIBLE
        if self.core.state is State.FAILSAFE or (
            self.core.end_reason and "lost" in self.core.end_reason and self._stop_reason is None
        ):
            return EXIT_ERROR
        return EXIT_OK

    def _lag_outputs(self, who: str, sysid: int, now: float, lag: float):
        return self.core.handle(LinkLag(now, who, lag))

    # ------------------------------------------------------------------- actions

    def _dispatch(self, outputs) -> None:
        for out in outputs:
            if isinstance(out, Setpoint):
                self._send_setpoint(out)
            elif isinstance(out, ModeCommand):
                self._command_mode(self.cfg.mavlink.follower_sysid, self.pipeline.follower_type,
                                   out)
            elif isinstance(out, Notice):
                self._notice(out)
            elif isinstance(out, Transition):
                self._log_transition(out)
                if out.new is State.ENGAGING and self.core.engaged is not None:
                    self._log_start_of_engagement()
                if out.new in (State.ENDED, State.FAILSAFE):
                    self._done.set()

    def _log_start_of_engagement(self) -> None:
        eng = self.core.engaged
        self._log_engagement(
            eng, eng.start_plan if eng.start_plan is not None else eng.plan,
            turn_in_s=eng.turn_duration, path_start=eng.path_start, path_k=eng.plan.k,
            path_y_final=eng.plan.y_final, path_engagement_time=eng.plan.engagement_time,
        )

    def _send_setpoint(self, sp: Setpoint) -> None:
        if self.core.state not in ACTIVE:
            return
        self.counts["setpoints"] += 1
        self._trace(self.core, sp, self.trace)
        m = self.cfg.mavlink
        self._command_setpoint(m.follower_sysid, sp, m.output, self._plane, sp.time,
                               (self.counts,))

    # ------------------------------------------------------------------- display

    def _status_line(self) -> str:
        st = self.core.status()

        def f(v, fmt=".1f"):
            return "-" if v is None else format(v, fmt)

        dr = " DEAD-RECKONING leader" if st.leader_dead_reckoning else ""
        now = self.clock.now(self._receive_clock())
        pos = "GLOBAL_POSITION_INT"
        rl, rf = self.streams.rate("leader", pos, now), self.streams.rate("follower", pos, now)
        lag = self.core.lag
        return (
            f"{st.state.value:<12} t {f(st.elapsed)} s  to go {f(st.time_to_go)} s  "
            f"closing {f(st.closing_distance, '.2f')} m  follower {f(st.follower_speed)} m/s  "
            f"leader {f(st.leader_speed)} m/s  pos L/F {f(rl, '.0f')}/{f(rf, '.0f')} Hz  "
            f"lag L/F {f(lag.get('leader'), '.2f')}/{f(lag.get('follower'), '.2f')} s{dr}"
        )

    def summary(self) -> dict[str, Any]:
        s = self.core.summary()
        s["model"] = "mavlink"
        s["output"] = self.cfg.mavlink.output
        return self._summary_tail(s)

    def _lag_fields(self, who: str) -> dict[str, Any]:
        return {"lag_s": self.core.lag.get(who), "max_lag_s": self.core.max_lag.get(who)}

    def _links_summary(self) -> dict[str, Any]:
        if self.links is None:
            return {}
        return {"follower": link_stats(self.links.follower),
                "leader": link_stats(self.links.leader)}


# =========================================================================== a formation


MAV_CMD_DO_REPOSITION = 192  # common.xml
MAV_DO_REPOSITION_FLAGS_CHANGE_MODE = 1


def do_reposition(target_system: int, lat: float, lon: float, alt_msl: float, radius: float):
    """MAV_CMD_DO_REPOSITION as COMMAND_INT (ArduPilot takes it only so): go to and loiter at
    (lat, lon, alt), radius param3 (ArduPlane, GCS_MAVLink_Plane.cpp
    handle_command_int_do_reposition; Copter holds the point, GCS_MAVLink_Copter.cpp), staying
    in or switching to GUIDED (the CHANGE_MODE flag)."""
    return mavlink2.MAVLink_command_int_message(
        target_system, 1, mavlink2.MAV_FRAME_GLOBAL, MAV_CMD_DO_REPOSITION, 0, 0,
        -1.0, float(MAV_DO_REPOSITION_FLAGS_CHANGE_MODE), float(radius), 0.0,
        int(round(lat * 1e7)), int(round(lon * 1e7)), float(alt_msl),
    )  # fmt: skip


class FleetService(BaseService):
    """A formation over MAVLink (guidance.md section 11): one process, one engagement core per
    follower (fleet.Fleet), one shared leader estimate and one timeline (FleetPipeline), one
    start for all. Every follower may be on its own link or share one; each has its own output
    profile. Only what differs from one follower is here; the rest is BaseService."""

    def __init__(self, cfg: Config, **kw) -> None:
        m = cfg.mavlink
        settings = settings_from_config(cfg)
        members = tuple(
            Member(f.sysid, f.forward_clearance, f.lateral_clearance, f.limits, f.output)
            for f in cfg.followers
        )
        fleet = Fleet(cfg.scenario, members, cfg.formation, settings, defer_planning=True)
        sysids = tuple(f.sysid for f in cfg.followers)
        pipeline = FleetPipeline(fleet, m.leader_sysid, sysids)
        vehicles = (("leader", m.leader_sysid),) + tuple((f"follower {s}", s) for s in sysids)
        # `core` is the fleet: the shared paths (Stop, Tick) go to the whole formation.
        super().__init__(cfg, settings, fleet, pipeline, vehicles, **kw)
        self.members = members
        self.fleet = fleet
        self.follower_cfg = {f.sysid: f for f in cfg.followers}
        self._planes = {f.sysid: PlaneCommands(f.limits.min_turn_radius) for f in cfg.followers}
        self.traces: dict[int, list[TraceRow]] = {s: [] for s in sysids}
        self.counts_by: dict[int, dict[str, int]] = {s: {"setpoints": 0, "commands": 0}
                                                    for s in sysids}
        # WP_LOITER_RAD, asked of every follower once it is heard (fleet.LoiterRadiusReads);
        # until it answers, the separated loiter assumes formation.loiter_radius.
        self.loiter_reads = LoiterRadiusReads(sysids, cfg.formation.loiter_radius)
        for s in sysids:
            self.fleet.set_loiter_radius(s, cfg.formation.loiter_radius)

    def _extra_tasks(self) -> list[tuple[Any, str]]:
        return [(self._read_loiter_radii(), "WP_LOITER_RAD")]

    # ------------------------------------------------------------- WP_LOITER_RAD

    def _on_received(self, rx) -> None:
        msg = rx.msg
        if msg.get_type() == "PARAM_VALUE" and msg.get_srcSystem() in self.follower_cfg:
            try:
                self._on_param_value(msg)
            except Exception as exc:  # a bug: stop loudly, as BaseService._on_received does
                self._fail("receive", f"{type(exc).__name__}: {exc}")
                return
        super()._on_received(rx)

    def _on_param_value(self, msg) -> None:
        sysid = msg.get_srcSystem()
        name = msg.param_id.decode() if isinstance(msg.param_id, bytes) else str(msg.param_id)
        name = name.rstrip("\x00")
        radius = self.loiter_reads.answered(sysid, name, float(msg.param_value))
        if radius is not None:
            self.fleet.set_loiter_radius(sysid, radius)
            self._log("param", follower=sysid, name=name, value=float(msg.param_value),
                      loiter_radius=radius)

    async def _read_loiter_radii(self) -> None:
        """Ask every follower for WP_LOITER_RAD once its link is up (PARAM_REQUEST_READ, as
        MAVProxy's `param fetch` does); after fleet.PARAM_ATTEMPTS unanswered requests the
        configured formation.loiter_radius stays, with a warning."""
        while True:
            await asyncio.sleep(0.05)
            if not self.clock.started:
                continue
            now = self.clock.now(self._receive_clock())
            for action in self.loiter_reads.due(now, frozenset(self._heard)):
                if isinstance(action, ParamRead):
                    self._log("param_request", follower=action.sysid, name=LOITER_RADIUS_PARAM,
                              attempt=action.attempt, time=now)
                    msg = mavlink2.MAVLink_param_request_read_message(
                        action.sysid, 1, LOITER_RADIUS_PARAM.encode(), -1)
                    with contextlib.suppress(LinkClosed):
                        self._link_for(action.sysid).link.send(msg)
                else:
                    text = (f"{LOITER_RADIUS_PARAM} not reported: the separated loiter assumes "
                            f"loiter_radius {action.radius:g} m (config)")
                    self._dispatch([(action.sysid, Notice(now, "warning", text))])

    # ---------------------------------------------------------------- links

    async def _open_links(self) -> None:
        m = self.cfg.mavlink
        wanted: dict[str, set[int]] = {}
        wanted.setdefault(m.leader.strip(), set()).add(m.leader_sysid)
        for f in self.cfg.followers:
            wanted.setdefault(f.connection.strip(), set()).add(f.sysid)
        key = parse_key(m.signing_key) if m.signing_key else None
        master = self.cfg.followers[0].sysid
        from companion.link.connection import Link

        try:
            for i, (text, sysids) in enumerate(wanted.items()):
                served = sorted(s for s in sysids if s != m.leader_sysid)
                link = Link(
                    text,
                    source_system=m.source_system or (served[0] if served else master),
                    accept_sysids=sysids,
                    clock=self._receive_clock,
                    recorder=self.recorder,
                    signing_key=key,
                    require_signing=m.require_signing,
                    signing_link_id=i,
                    queue_size=0,
                )
                await link.start()
                vl = VehicleLink(link, cmd.CommandSender(link), sysids)
                self._links.append(vl)
                for s in sysids:
                    self._link_of[s] = vl
        except BaseException:
            for vl in self._links:
                vl.link.close()
            raise

    def _start_fields(self) -> dict[str, Any]:
        return {
            "leader": self.cfg.mavlink.leader,
            "followers": [{"sysid": f.sysid, "connection": f.connection, "output": f.output,
                           "forward_clearance": f.forward_clearance,
                           "lateral_clearance": f.lateral_clearance}
                          for f in self.cfg.followers],
        }  # fmt: skip

    def _exit_code(self) -> int:
        fleet = self.fleet
        if self.failure is not None:
            return EXIT_ERROR
        if fleet.refusal is not None:
            return EXIT_INFEASIBLE
        if fleet.aborted or any(c.state is State.FAILSAFE for c in fleet.cores):
            return EXIT_ERROR
        if self._stop_reason is None and any(f.out for f in fleet.followers.values()):
            return EXIT_ERROR
        return EXIT_OK

    def _tag(self, sysid: int | None) -> dict[str, Any]:
        return {} if sysid is None else {"follower": sysid}

    def _follower_name(self, sysid: int) -> str:
        return f"follower {sysid}"

    def _lag_outputs(self, who: str, sysid: int, now: float, lag: float):
        if who == "leader":
            return self.fleet.handle(LinkLag(now, "leader", lag))
        return self.fleet.follower(sysid, LinkLag(now, "follower", lag))

    def _mode_accepted(self, sysid: int, mode: str, now: float):
        return self.fleet.mode_accepted(sysid, mode, now)

    # -------------------------------------------------------------- actions

    async def _plan(self, request) -> None:
        """The formation's plan in a worker thread: telemetry keeps being read meanwhile. It
        still takes the interpreter for a good part of a second, and a TIMESYNC round trip
        measured across that time is our planning, not the link: none is sent while planning,
        and the round trips are measured afresh after it."""
        from companion.guidance.formation import plan_formation

        self._planning = True
        try:
            plan = await asyncio.to_thread(plan_formation, request.base, request.specs,
                                           request.settings)
        finally:
            self._planning = False
            self.lag_meters = {who: LagMeter() for who in self.lag_meters}
        self._dispatch(self.fleet.planned(request, plan))

    def _dispatch(self, outputs) -> None:
        for sysid, out in outputs:
            if isinstance(out, Setpoint):
                self._send_fleet_setpoint(sysid, out)
            elif isinstance(out, ModeCommand):
                self._command_mode(sysid, self.pipeline.follower_types.get(sysid), out)
            elif isinstance(out, Reposition):
                self._send_reposition(sysid, out)
            elif isinstance(out, SeparationSample):
                rep = out.report
                c = rep.closest
                self._log("separation", time=out.time, distance=c.distance, pair=[c.a, c.b],
                          ok=rep.ok, limit=rep.min_separation,
                          pairs={f"{p.a}/{p.b}": round(p.distance, 3) for p in rep.pairs})
            elif isinstance(out, Planned):
                self._log_plan(out)
            elif isinstance(out, Replanned):
                r = out.replan
                self._log("formation_replan", time=out.time, why=out.why, verdict=r.verdict,
                          left=r.left, engagement_time=r.engagement_time, slip=r.slip,
                          separation=r.separation.to_json() if r.separation else None,
                          followers=list(out.followers), station=list(out.station),
                          arrival_due=out.arrival_due)
            elif isinstance(out, PlanRequest):
                self._spawn_side_task(self._plan(out), "formation plan")
            elif isinstance(out, Notice):
                self._notice(out, sysid)
            elif isinstance(out, Transition):
                self._log_transition(out, sysid)
                if sysid is not None and out.new is State.ENGAGING:
                    self._log_member_engagement(sysid)
        if self.fleet.done:
            self._done.set()

    def _log_plan(self, p) -> None:
        plan = p.plan
        self._log(
            "formation_plan",
            time=p.time,
            feasible=plan.feasible,
            refusal=plan.refusal,
            binding=list(plan.binding),
            engagement_time=plan.engagement_time,
            common_set=plan.common_set.to_json(),
            separation_feasible=plan.separation_feasible.to_json(),
            planned_separation=plan.planned_separation.to_json()
            if plan.planned_separation else None,
            assignment=list(plan.assignment),
            frame_origin=[p.frame.origin_north, p.frame.origin_east],
            leader_course_deg=math.degrees(p.frame.leader_course),
        )

    def _log_member_engagement(self, sysid: int) -> None:
        eng = self.fleet.followers[sysid].core.engaged
        if eng is not None:
            self._log_engagement(eng, eng.plan, head={"follower": sysid},
                                 arrival_due=eng.t0 + eng.engagement_time)

    def _send_fleet_setpoint(self, sysid: int, sp: Setpoint) -> None:
        f = self.fleet.followers[sysid]
        if f.core.state not in ACTIVE or f.loiter is not None:
            return  # a separated loiter was commanded: nothing may override it
        counts = self.counts_by[sysid]
        counts["setpoints"] += 1
        self.counts["setpoints"] += 1
        if self._tracing:
            self._trace(f.core, sp, self.traces[sysid])
        output = self.follower_cfg[sysid].output
        boot_s = self.pipeline.own_time(sysid, sp.time)
        if output == "velocity":
            # _command_setpoint's velocity setpoint, the same datagram, made with less work:
            # each follower's waits for those of the fixes before it in the burst (outputs.py)
            self._send_follower(VelocitySetpoint.make(
                sysid, 1, sp.v_north, sp.v_east, sp.v_down, int(round(boot_s * 1000.0))), sysid)
            return
        self._command_setpoint(sysid, sp, output, self._planes[sysid], boot_s,
                               (counts, self.counts))

    def _send_reposition(self, sysid: int, r) -> None:
        """The separated loiter as DO_REPOSITION, at the follower's altitude layer if it has
        one (AMSL, MAV_FRAME_GLOBAL: both ArduPlane and ArduCopter fly the given altitude, the
        Plane as an absolute altitude, GCS_MAVLink_Plane.cpp handle_command_int_do_reposition
        `change_alt_frame(ABSOLUTE)`), else at its current altitude."""
        f = self.fleet.followers[sysid]
        if r.up is not None:
            alt = self.frame.alt0 + r.up
        else:
            alt = self.frame.alt0 - f.fix.down if f.fix is not None else self.frame.alt0
        lat, lon, _ = self.frame.from_ned(r.north, r.east, 0.0)
        self._log("mode_command", follower=sysid, mode="GUIDED loiter", reason=r.reason,
                  north=r.north, east=r.east, radius=r.radius, alt=alt)
        msg = do_reposition(sysid, float(lat), float(lon), alt, r.radius)
        self._mode_tasks.append(asyncio.create_task(self._await_ack(sysid, msg, "reposition")))

    # -------------------------------------------------------------- display

    def _status_line(self) -> str:
        fleet = self.fleet
        states = " ".join(
            f"{s}:{f.core.state.value[:4]}" for s, f in fleet.followers.items()
        )
        now = self.clock.now(self._receive_clock())
        togo = "-" if fleet.arrival_due is None else f"{fleet.arrival_due - now:.1f}"
        rep = None
        if fleet.state.value == "flying":
            pos = fleet.positions_at(now)
            if len(pos) >= 2:
                rep = separation_at(now, pos, self.cfg.formation.min_separation)
        c = rep.closest if rep is not None else None
        sep = "-" if c is None else f"{c.distance:.1f} m ({c.a}/{c.b})"
        mm = fleet.measured_min
        low = "-" if mm is None else f"{mm[0]:.1f}"
        return (f"{fleet.state.value:<8} to go {togo} s  {states}  separation {sep} "
                f"min {low} m")

    def summary(self) -> dict[str, Any]:
        s = self.fleet.summary()
        first = dict(s["followers"][0]) if s["followers"] else {}
        out: dict[str, Any] = dict(first)
        out["model"] = "mavlink"
        for f in s["followers"]:
            f["counts"] = self.counts_by.get(f["sysid"])
        out["followers"] = s["followers"]
        out["formation"] = s["formation"]
        return self._summary_tail(out)
