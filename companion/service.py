"""The asyncio runner: MAVLink links <-> the engagement core, on the telemetry clock.

Data flows one way: link -> typed telemetry (link.telemetry) -> local frame (geo) ->
engagement core (engagement.py, pure) -> actions -> MAVLink (link.commands) -> link.
This module owns every socket, task, signal and file; the core owns every decision.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TextIO

from .clock import TelemetryClock
from .config import Config
from .engagement import (
    ACTIVE,
    Engagement,
    ModeCommand,
    Notice,
    Setpoint,
    State,
    Stop,
    Tick,
    Transition,
    settings_from_config,
)
from .geo import LocalFrame
from .link import commands as cmd
from .link.connection import LinkSet, open_links
from .link.recorder import EventLog, TlogRecorder
from .link.signing import parse_key
from .link.telemetry import (
    CommandAck,
    PositionSample,
    StatusText,
    TelemetryDecoder,
)
from .outputs import PlaneCommands
from .pipeline import Pipeline

EXIT_OK, EXIT_ERROR, EXIT_INFEASIBLE = 0, 1, 3

# MAVLink message ids we ask for (common.xml); interval requests as ArduPilot understands
# them (MAV_CMD_SET_MESSAGE_INTERVAL, GCS_Common.cpp handle_command_set_message_interval).
MSG_GLOBAL_POSITION_INT = 33
MSG_WIND = 168
MSG_SYSTEM_TIME = 2
SYSTEM_TIME_INTERVAL_US = 1_000_000  # ArduPilot sends it in EXTENDED_STATUS, about 1 Hz
WIND_INTERVAL_US = 1_000_000  # ArduPilot streams WIND in EXTRA3, 1-2 Hz by default

SEVERITY = {"info": 6, "warning": 4, "critical": 2}  # MAV_SEVERITY_*


WATCHDOG_MIN_WALL_S = 0.3
WATCHDOG_PERIOD_S = 0.1  # telemetry drives the ticks; the watchdog only notices silence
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


class Service:
    """One engagement over MAVLink. `await Service(cfg).run()` returns a ServiceReport."""

    def __init__(
        self,
        cfg: Config,
        *,
        monotonic: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
        status: TextIO | None = sys.stderr,
        status_period_s: float = 0.5,
        install_signals: bool = True,
        trace: bool = False,
    ) -> None:
        self.cfg = cfg
        self.settings = settings_from_config(cfg)
        self.core = Engagement(cfg.scenario, self.settings)
        self.pipeline = Pipeline(self.core, cfg.mavlink.leader_sysid, cfg.mavlink.follower_sysid)
        self._origin_logged = False
        self.decoder = TelemetryDecoder()
        self._monotonic, self._wall = monotonic, wall
        self._status, self._status_period = status, status_period_s
        self._install_signals = install_signals
        self.links: LinkSet | None = None
        self.recorder: TlogRecorder | None = None
        self.events: EventLog | None = None
        self.sender: cmd.CommandSender | None = None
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
        self._plane = PlaneCommands()
        self._done = asyncio.Event()
        self._tasks: list[asyncio.Task] = []
        self._last_status = -math.inf
        self._stop_reason: str | None = None
        self._mode_tasks: list[asyncio.Task] = []

    def _receive_clock(self) -> float:
        """Receive times: wall clock to the microsecond, exactly as the tlog stores them, so
        a replay of the tlog gives the engagement core identical inputs."""
        return round(self._wall() * 1e6) / 1e6

    # ---------------------------------------------------------------- lifecycle

    async def run(self) -> ServiceReport:
        m = self.cfg.mavlink
        if m.record:
            self.recorder = TlogRecorder(m.record, wall_clock=self._wall)
            self.events = EventLog.beside(m.record, wall_clock=self._wall)
        try:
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
        except (OSError, ValueError) as exc:
            self._log("error", text=f"cannot open links: {exc}")
            self._close_records()
            return ServiceReport(EXIT_ERROR, {"error": str(exc)}, self.event_list)
        self.sender = cmd.CommandSender(self.links.follower)
        self._log(
            "start",
            leader=m.leader,
            follower=m.follower,
            output=m.output,
            config=self.cfg.source,
            config_text=self._config_text(),
        )
        loop = asyncio.get_running_loop()
        if self._install_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(NotImplementedError, RuntimeError):
                    loop.add_signal_handler(sig, self.request_stop, f"signal {sig.name}")
        try:
            for link in self.links.distinct():
                # Called from the link's reader as each frame is parsed: no queue and no extra
                # event-loop pass between a datagram and the setpoint it causes.
                link.add_listener(self._on_received)
            self._tasks.append(asyncio.create_task(self._watchdog()))
            self._tasks.append(asyncio.create_task(self._request_streams()))
            if self.recorder is not None:
                self._tasks.append(asyncio.create_task(self.recorder.run_periodic_flush()))
            if self.events is not None:
                self._tasks.append(asyncio.create_task(self.events.run_periodic_flush()))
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
            self.links.close()
            self._close_records()
        summary = self.summary()
        if self._status is not None:
            self._status.write("\n")
            self._status.flush()
        code = EXIT_OK
        if self.core.refusal is not None:
            code = EXIT_INFEASIBLE
        elif self.core.state is State.FAILSAFE or (
            self.core.end_reason and "lost" in self.core.end_reason and self._stop_reason is None
        ):
            code = EXIT_ERROR
        return ServiceReport(code, summary, self.event_list)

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
        self._log("end", summary=self.summary())

    def _close_records(self) -> None:
        if self.recorder is not None:
            self.recorder.close()
        if self.events is not None:
            self.events.close()

    # ------------------------------------------------------------------ receive

    def _on_received(self, rx) -> None:
        """Every frame from the vehicles, also after the end: the exit/failsafe mode
        command's ACK is still due then."""
        try:
            value = self.decoder.decode(rx.msg, rx.receive_time)
            if value is not None:
                self._on_telemetry(value)
        except Exception as exc:  # noqa: BLE001 - one bad frame must not stop the service
            self.counts["handler_errors"] = self.counts.get("handler_errors", 0) + 1
            self._log("error", text=f"{type(exc).__name__}: {exc}")

    def _on_telemetry(self, v) -> None:
        self._dispatch(self.pipeline.feed(v))
        if isinstance(v, PositionSample) and v.sysid == self.cfg.mavlink.follower_sysid:
            if self.frame is not None and not self._origin_logged:
                self._origin_logged = True
                self._log("origin", lat=self.frame.lat0, lon=self.frame.lon0, alt=self.frame.alt0)
            self._maybe_status()
            d = self.cfg.mavlink.duration
            p = self.pipeline
            if d is not None and p.last_follower_time - p.first_time >= d:
                self.request_stop(f"duration {d:g} s reached")
        elif isinstance(v, CommandAck):
            if self.sender is not None:
                self.sender.handle_ack(v)
            if v.result not in (0, 5):  # ACCEPTED, IN_PROGRESS
                self.counts["acks_denied"] += 1
                self._log("ack", command=v.command, result=v.result_name)
        elif isinstance(v, StatusText) and v.sysid == self.cfg.mavlink.follower_sysid:
            self._log("statustext", sysid=v.sysid, text=getattr(v, "text", ""))

    @property
    def frame(self) -> LocalFrame | None:
        return self.pipeline.frame

    @property
    def clock(self) -> TelemetryClock:
        return self.pipeline.clock

    async def _watchdog(self) -> None:
        """Time passes even when telemetry stops: the clock's estimate drives timeouts."""
        while True:
            await asyncio.sleep(WATCHDOG_PERIOD_S)
            if not self.clock.started:
                continue
            local = self._receive_clock()
            # Telemetry time is extrapolated from the wall clock at the learnt rate (20x against
            # the stub): a process starved of CPU for 0.1 s would "see" 2 s pass. Only a silence
            # that is also long in wall time is a lost link, not a scheduling hiccup.
            if local - self.clock.last_local < WATCHDOG_MIN_WALL_S:
                continue
            self._dispatch(self.core.handle(Tick(self.clock.now(local))))

    async def _request_streams(self) -> None:
        """Ask both vehicles for positions at rate_hz (and the follower for WIND); repeat
        until positions arrive, as MAVProxy re-requests streams after a reconnect."""
        m = self.cfg.mavlink
        interval = int(1e6 / m.rate_hz)
        for attempt in range(10):
            self._send_follower(
                cmd.set_message_interval(m.follower_sysid, 1, MSG_GLOBAL_POSITION_INT, interval)
            )
            self._send_follower(
                cmd.set_message_interval(m.follower_sysid, 1, MSG_WIND, WIND_INTERVAL_US)
            )
            self.links.leader.send(
                cmd.set_message_interval(m.leader_sysid, 1, MSG_GLOBAL_POSITION_INT, interval)
            )
            for link, sysid in (
                (self.links.follower, m.follower_sysid),
                (self.links.leader, m.leader_sysid),
            ):
                link.send(
                    cmd.set_message_interval(sysid, 1, MSG_SYSTEM_TIME, SYSTEM_TIME_INTERVAL_US)
                )
            await asyncio.sleep(1.0)
            c = self.pipeline.counts
            if c.follower_fixes and c.leader_fixes:
                if attempt:
                    self._log("streams", text="positions arriving")
                return
            missing = [
                n for n, k in (("leader", c.leader_fixes), ("follower", c.follower_fixes)) if not k
            ]
            self._notice_console(
                f"no position telemetry yet from {', '.join(missing)}; re-requesting"
            )

    # ------------------------------------------------------------------- actions

    def _send_follower(self, msg) -> None:
        self.links.follower.send(msg)

    def _dispatch(self, outputs) -> None:
        for out in outputs:
            if isinstance(out, Setpoint):
                self._send_setpoint(out)
            elif isinstance(out, ModeCommand):
                self._send_mode(out)
            elif isinstance(out, Notice):
                self._log("notice", severity=out.severity, text=out.text, time=out.time)
                self._send_follower(
                    cmd.statustext(f"companion: {out.text}"[:50], SEVERITY.get(out.severity, 6))
                )
                self._notice_console(out.text)
            elif isinstance(out, Transition):
                self._log(
                    "transition",
                    old=out.old.value,
                    new=out.new.value,
                    reason=out.reason,
                    time=out.time,
                )
                if out.new is State.ENGAGING and self.core.engaged is not None:
                    self._log_engagement()
                if out.new in (State.ENDED, State.FAILSAFE):
                    self._done.set()

    def _log_engagement(self) -> None:
        """Everything needed to check the flight from the tlog alone (tests, replay)."""
        eng = self.core.engaged
        sc = eng.plan.scenario
        self._log(
            "engagement",
            t0=eng.t0,
            engagement_time=eng.plan.engagement_time,
            k=eng.plan.k,
            y_final=eng.plan.y_final,
            leader_course_deg=sc.leader_course_deg,
            leader_x0=sc.leader_x0,
            leader_y0=sc.leader_y0,
            leader_speed=sc.leader_speed,
            forward_clearance=sc.forward_clearance,
            lateral_clearance=sc.lateral_clearance,
            origin_north=eng.frame.origin_north,
            origin_east=eng.frame.origin_east,
            frame_lat0=self.frame.lat0,
            frame_lon0=self.frame.lon0,
            frame_alt0=self.frame.alt0,
            position_tolerance=sc.guidance.position_tolerance,
        )

    def _send_setpoint(self, sp: Setpoint) -> None:
        m = self.cfg.mavlink
        if self.core.state not in ACTIVE:
            return
        self.counts["setpoints"] += 1
        self._trace_setpoint(sp)
        boot_ms = int(round(sp.time * 1000.0))
        if m.output == "velocity":
            self._send_follower(
                cmd.velocity_ned(
                    m.follower_sysid, 1, sp.v_north, sp.v_east, sp.v_down, time_boot_ms=boot_ms
                )
            )
            return
        for pc in self._plane.update(sp):
            self.counts["commands"] += 1
            if pc.kind == "heading":
                self._send_follower(cmd.guided_change_heading(m.follower_sysid, 1, pc.value))
            elif pc.kind == "speed":
                self._send_follower(cmd.guided_change_speed(m.follower_sysid, 1, pc.value))
            else:
                alt_msl = self.frame.alt0 + pc.value if self.frame else pc.value
                self._send_follower(cmd.guided_change_altitude(m.follower_sysid, 1, alt_msl))

    def _trace_setpoint(self, sp: Setpoint) -> None:
        if not self._tracing:
            return
        f = self.core.follower
        est = self.core.leader.estimate(sp.time)
        if not self._tracing or f is None or est is None or len(self.trace) >= TRACE_LIMIT:
            return
        self.trace.append(
            TraceRow(
                sp.time,
                f.north,
                f.east,
                est.north,
                est.east,
                math.hypot(f.v_north, f.v_east),
                math.degrees(math.atan2(f.v_east, f.v_north)) % 360.0,
                est.speed,
                sp.v_north,
                sp.v_east,
                sp.v_down,
                sp.course_deg,
                sp.ground_speed,
                sp.airspeed,
                sp.closing_distance,
            )
        )

    def _send_mode(self, mc: ModeCommand) -> None:
        vtype = self.pipeline.follower_type
        if vtype is None:
            self._notice_console(f"cannot command {mc.mode}: follower type unknown (no HEARTBEAT)")
            return
        try:
            msg = cmd.do_set_mode(self.cfg.mavlink.follower_sysid, 1, mc.mode, vtype)
        except ValueError as exc:
            self._notice_console(str(exc))
            return
        self._log("mode_command", mode=mc.mode, reason=mc.reason)
        self._mode_tasks.append(asyncio.create_task(self._await_mode_ack(msg, mc)))

    async def _await_mode_ack(self, msg, mc: ModeCommand) -> None:
        try:
            ack = await self.sender.send(msg)
        except cmd.CommandTimeout:
            self._notice_console(f"{mc.mode}: no COMMAND_ACK from the follower")
            self._log("mode_ack", mode=mc.mode, result="timeout")
            return
        self._log("mode_ack", mode=mc.mode, result=ack.result_name)
        if ack.result != 0:
            self._notice_console(f"follower refused {mc.mode}: {ack.result_name}")

    # ------------------------------------------------------------------- display

    def _log(self, kind: str, **fields) -> None:
        rec = {"kind": kind, **fields}
        self.event_list.append(rec)
        if self.events is not None:
            self.events.log(kind, **fields)

    def _notice_console(self, text: str) -> None:
        if self._status is not None:
            self._status.write(f"\r\x1b[K{text}\n")
            self._status.flush()

    def _maybe_status(self) -> None:
        if self._status is None:
            return
        wall = self._monotonic()
        if wall - self._last_status < self._status_period:
            return
        self._last_status = wall
        st = self.core.status()

        def f(v, fmt=".1f"):
            return "-" if v is None else format(v, fmt)

        dr = " DEAD-RECKONING leader" if st.leader_dead_reckoning else ""
        line = (
            f"{st.state.value:<12} t {f(st.elapsed)} s  to go {f(st.time_to_go)} s  "
            f"closing {f(st.closing_distance, '.2f')} m  follower {f(st.follower_speed)} m/s  "
            f"leader {f(st.leader_speed)} m/s{dr}"
        )
        end = "\r" if self._status.isatty() else "\n"
        self._status.write(("\r\x1b[K" if end == "\r" else "") + line + end)
        self._status.flush()

    def summary(self) -> dict[str, Any]:
        s = self.core.summary()
        s["model"] = "mavlink"
        s["output"] = self.cfg.mavlink.output
        s["counts"] = dict(self.counts, **vars(self.pipeline.counts))
        if self.links is not None:
            s["links"] = {
                name: {
                    "bad_data": link.stats.bad_data,
                    "accepted": link.stats.accepted,
                    "filtered_sysid": dict(link.stats.filtered_sysid),
                    **link.signing_counters(),
                }
                for name, link in (("follower", self.links.follower), ("leader", self.links.leader))
            }
        s["telemetry_rejected"] = dict(self.decoder.rejected)
        s["time_rate"] = self.clock.rate()
        return s
