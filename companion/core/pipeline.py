"""Typed telemetry -> engagement-core events, the one path both the live service and the
replay take, so that a recorded flight re-run through it gives the same setpoints.

Positions become local NED in one WGS84 frame anchored at the follower's first fix (geo.py);
times go onto the follower's telemetry timeline (clock.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from companion.core.clock import TelemetryClock
from companion.core.engagement import (
    Engagement,
    FollowerFix,
    FollowerMode,
    FollowerWind,
    LeaderFix,
    Output,
)
from companion.core.estimator import Fix
from companion.geo import LocalFrame
from companion.link.telemetry import PositionSample, SystemTime, VehicleStatus, WindSample


@dataclass
class PipelineCounts:
    leader_fixes: int = 0
    follower_fixes: int = 0
    dropped_before_origin: int = 0
    waiting_for_clock: int = 0


# SYSTEM_TIME comes at 1 Hz once requested (ArduPilot EXTENDED_STATUS); a vehicle without GPS
# time sends none that is usable, and the latency filter of clock.py takes over after this.
CLOCK_TIE_WAIT_S = 3.0
_object_new = object.__new__


class _MasterTimeline:
    """What both pipelines do with the master follower's fix (the one follower, or a
    formation's first): anchor the local frame at the first, put the clock on its boot time,
    and turn it into a Fix in that frame."""

    def _fix(self, v: PositionSample, t: float) -> Fix:
        n, e, d = self.frame.to_ned(v.lat, v.lon, v.alt_msl)
        # Fix(t, n, e, d, vn, ve, vd) without the frozen dataclass's __init__ (an
        # object.__setattr__ a field): the same value, made for every sample of every vehicle
        fix = _object_new(Fix)
        f = fix.__dict__
        f["time"] = t
        f["north"] = float(n)
        f["east"] = float(e)
        f["down"] = float(d)
        f["v_north"] = v.vn
        f["v_east"] = v.ve
        f["v_down"] = v.vd
        return fix

    def _master_sample(self, v: PositionSample) -> Fix:
        if self.frame is None:
            self.frame = LocalFrame(v.lat, v.lon, v.alt_msl)
        self.clock.observe_master(v.time_boot_s, v.receive_time)
        self.counts.follower_fixes += 1
        if self.first_time is None:
            self.first_time = v.time_boot_s
        self.last_follower_time = v.time_boot_s
        return self._fix(v, v.time_boot_s)


@dataclass
class Pipeline(_MasterTimeline):
    core: Engagement
    leader_sysid: int
    follower_sysid: int
    clock: TelemetryClock = field(default_factory=TelemetryClock)
    frame: LocalFrame | None = None
    follower_type: int | None = None
    counts: PipelineCounts = field(default_factory=PipelineCounts)
    first_time: float | None = None
    last_follower_time: float | None = None

    def feed(self, v) -> list[Output]:
        """One decoded telemetry value in; the core's outputs back."""
        if isinstance(v, PositionSample):
            if v.sysid == self.follower_sysid:
                return self._follower(v)
            if v.sysid == self.leader_sysid:
                return self._leader(v)
        elif isinstance(v, VehicleStatus):
            if v.sysid == self.follower_sysid and v.compid == 1:
                self.follower_type = v.type
                now = self.clock.now(v.receive_time)
                return self.core.handle(FollowerMode(now, v.mode, v.armed))
        elif isinstance(v, SystemTime):
            if v.sysid == self.follower_sysid:
                self.clock.observe_unix("master", v.time_boot_s, v.unix_s)
            elif v.sysid == self.leader_sysid:
                self.clock.observe_unix("leader", v.time_boot_s, v.unix_s)
        elif isinstance(v, WindSample) and v.sysid == self.follower_sysid:
            now = self.clock.now(v.receive_time)
            return self.core.handle(FollowerWind(now, v.air_vn, v.air_ve))
        return []

    def _follower(self, v: PositionSample) -> list[Output]:
        return self.core.handle(FollowerFix(self._master_sample(v)))

    def _leader(self, v: PositionSample) -> list[Output]:
        if self.frame is None or not self.clock.started:
            self.counts.dropped_before_origin += 1
            return []
        if not self.clock.tied("leader") and (
            self.last_follower_time - self.first_time < CLOCK_TIE_WAIT_S
        ):
            # Mixing fixes timed by the latency filter with fixes timed through SYSTEM_TIME
            # would bend the leader's fitted line: wait a little for SYSTEM_TIME first.
            self.counts.waiting_for_clock += 1
            return []
        t = self.clock.to_master("leader", v.time_boot_s, v.receive_time)
        self.counts.leader_fixes += 1
        return self.core.handle(LeaderFix(self._fix(v, t)))


# ------------------------------------------------------------------ several followers


@dataclass
class FleetPipeline(_MasterTimeline):
    """Telemetry -> a formation's cores (fleet.Fleet), on one master timeline.

    The time base is one clock for the whole formation, not one per follower: the separation
    of two followers is only defined at one instant, and the common arrival instant only on
    one timeline. The master is the first follower's own time_boot_ms (as with one follower:
    the one-follower path is this one with N = 1); the leader and every other follower are
    mapped onto it through SYSTEM_TIME (exact, GPS time on ArduPilot) or, without it, the
    minimum-latency filter of clock.py. A follower whose fixes would be timed by the filter
    first and by SYSTEM_TIME later would see its time jump: each waits CLOCK_TIE_WAIT_S for
    SYSTEM_TIME, as the leader does. Positions: one LocalFrame, anchored at the master's first
    fix.
    """

    fleet: object  # fleet.Fleet (not imported: fleet imports nothing of the I/O side)
    leader_sysid: int
    follower_sysids: tuple[int, ...]
    clock: TelemetryClock = field(default_factory=TelemetryClock)
    frame: LocalFrame | None = None
    follower_types: dict[int, int] = field(default_factory=dict)
    counts: PipelineCounts = field(default_factory=PipelineCounts)
    first_time: float | None = None
    last_follower_time: float | None = None
    # follower -> (master time - its own boot time) of its latest fix: setpoints go out stamped
    # with the follower's own time_boot_ms, as with one follower (the fix they answer).
    own_offset: dict[int, float] = field(default_factory=dict)
    _sources: dict[int, str] = field(default_factory=dict, repr=False)  # _source's, made once

    def own_time(self, sysid: int, t: float) -> float:
        """A master-timeline instant on follower `sysid`'s own boot clock."""
        return t - self.own_offset.get(sysid, 0.0)

    @property
    def master(self) -> int:
        return self.follower_sysids[0]

    @property
    def follower_type(self) -> int | None:
        return self.follower_types.get(self.master)

    def _source(self, sysid: int) -> str:
        name = self._sources.get(sysid)
        if name is None:  # (once a vehicle: every fix asks)
            if sysid == self.master:
                name = "master"
            else:
                name = "leader" if sysid == self.leader_sysid else f"follower {sysid}"
            self._sources[sysid] = name
        return name

    def feed(self, v) -> list:
        sysid = getattr(v, "sysid", None)
        if isinstance(v, PositionSample):
            if sysid == self.master:
                return self._master_fix(v)
            if sysid == self.leader_sysid:
                t = self._mapped(v)
                if t is None:
                    return []
                self.counts.leader_fixes += 1
                return self.fleet.handle(LeaderFix(self._fix(v, t)))
            if sysid in self.follower_sysids:
                t = self._mapped(v)
                if t is None:
                    return []
                self.counts.follower_fixes += 1
                self.own_offset[sysid] = t - v.time_boot_s
                return self.fleet.follower(sysid, FollowerFix(self._fix(v, t)))
        elif isinstance(v, VehicleStatus):
            if sysid in self.follower_sysids and v.compid == 1:
                self.follower_types[sysid] = v.type
                now = self.clock.now(v.receive_time)
                return self.fleet.follower(sysid, FollowerMode(now, v.mode, v.armed))
        elif isinstance(v, SystemTime):
            if sysid == self.leader_sysid or sysid in self.follower_sysids:
                self.clock.observe_unix(self._source(sysid), v.time_boot_s, v.unix_s)
        elif isinstance(v, WindSample) and sysid in self.follower_sysids:
            now = self.clock.now(v.receive_time)
            return self.fleet.follower(sysid, FollowerWind(now, v.air_vn, v.air_ve))
        return []

    def _master_fix(self, v: PositionSample) -> list:
        return self.fleet.follower(self.master, FollowerFix(self._master_sample(v)))

    def _mapped(self, v: PositionSample) -> float | None:
        if self.frame is None or not self.clock.started:
            self.counts.dropped_before_origin += 1
            return None
        source = self._source(v.sysid)
        if not self.clock.tied(source) and (
            self.last_follower_time - self.first_time < CLOCK_TIE_WAIT_S
        ):
            self.counts.waiting_for_clock += 1
            return None
        return self.clock.to_master(source, v.time_boot_s, v.receive_time)
