"""Benchmark: the companion service's latency (telemetry in -> setpoint out) and CPU at 50 Hz,
and a formation's: one leader and eight followers at 20 Hz.

    python tests/benchmarks/bench_service.py [--duration 20] [--warmup 5] [--repeats 3] [--quick]
        [--followers 1,8] [--phases lockstep,independent]

Issue 11 targets (--followers 8): one leader and eight followers at 20 Hz, each follower on its
own loopback link: telemetry-in -> setpoint-out p99 <= 2 ms (every follower's fixes), CPU of the
service <= 10 % of one core. The floor then echoes one setpoint per fix of each follower, and the
service runs a formation config (`[[followers]]`, eight slots in a wedge behind the leader,
every follower in GUIDED, planned by plan_formation at the start). Two timings of the eight
followers' fixes, each measured with its own floor (`--phases`): *lockstep*, all eight in one
burst at the same instant of every period (what one stub stepping every vehicle on one tick
sends, and the worst case: the eighth fix waits for the seven before it), and *independent*,
each follower at its own whole-millisecond offset into the period, drawn once from a fixed
seed (PHASE_SEED), as from eight autopilots that booted at unrelated instants.

Issue 7 targets: latency from a follower GLOBAL_POSITION_INT datagram arriving to the
SET_POSITION_TARGET_LOCAL_NED datagram leaving, over loopback, both vehicles at 50 Hz:
p50 <= 0.3 ms, p99 <= 1 ms; CPU of the service <= 3 % of one core.

Two servers are measured side by side, each in its own subprocess, against the same two fake
vehicles driven from this process:

* floor: a minimal asyncio + pymavlink echo server (this script with --floor-server): two
  udpin sockets, loop.add_reader, parse_buffer, and for each follower GLOBAL_POSITION_INT one
  SET_POSITION_TARGET_LOCAL_NED sent back.
* service: `python -m companion run CFG`, CFG being configs/demo/case2.toml with its [mavlink]
  section replaced (udpin on two loopback ports, rate_hz 50, takeover false, no record).

The fake vehicles (leader sysid 1 in AUTO, follower sysid 2 in GUIDED, ArduCopter heartbeats,
SYSTEM_TIME at 1 Hz on one UNIX epoch, GLOBAL_POSITION_INT at 50 Hz on a fixed 20 ms grid of
time_boot_ms) run on one sender thread; the leader's fixes go out half a period after the
follower's. Latency: perf_counter_ns just before the follower fix's sendto, to the return of
recv() of the setpoint carrying the same time_boot_ms (the service stamps setpoints with the
fix time), on a receiver thread blocked in recv(). The first `--warmup` seconds after the
first setpoint (engagement and planning) are discarded. CPU: utime + stime from
/proc/<pid>/stat over the measurement window, divided by its wall time.

Each configuration runs `--repeats` times (floor and service interleaved, so both see the same
background load); the table shows each figure's median over the runs, and every run below it.
The figures include the measuring client's own cost on a shared machine: the loopback
round trip, two thread wake-ups and the GIL hand-over on this side.
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from machine import machine  # the benchmarks' one header (this folder)

from companion.service.commands import free_udp_ports

ROOT = Path(__file__).resolve().parents[2]
DEMO_CONFIG = ROOT / "configs" / "demo" / "case2.toml"

LEADER_SYSID, FOLLOWER_SYSID = 1, 2
HOME_LAT, HOME_LON, HOME_ALT = -35.3632621, 149.1652374, 584.0
ALTITUDE = 100.0  # m above home, both vehicles
EPOCH_US = 1_700_000_000_000_000  # UNIX time of "start" for both vehicles (SYSTEM_TIME)
LEADER_BOOT_MS, FOLLOWER_BOOT_MS = 734_210, 41_330  # each vehicle booted at its own time
MSG_SET_POSITION_TARGET_LOCAL_NED = 84
TYPE_MASK_VELOCITY = 0b0000_1111_1100_0111  # ignore position, acceleration, yaw, yaw rate

P50_TARGET_MS, P99_TARGET_MS, CPU_TARGET_PCT = 0.3, 1.0, 3.0
FLOOR_ISSUE = "issue: p50 0.14, p99 0.32 ms"
# Issue 11: one leader and eight followers at 20 Hz.
FLEET_RATE_HZ, FLEET_P99_TARGET_MS, FLEET_CPU_TARGET_PCT = 20.0, 2.0, 10.0
FLEET_HEAD_START_M = 60.0  # the followers' start behind their slots (see _follower_state)
PHASE_SEED = 11  # the draw of the followers' phases with --phases independent


def follower_sysid(i: int) -> int:
    return FOLLOWER_SYSID + i


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process, from /proc/<pid>/stat (fields 14 and 15)."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# ------------------------------------------------------------------------ floor server


def floor_server(leader_port: int, follower_ports: list[int], lifetime: float) -> int:
    """The floor: asyncio + pymavlink, echoing one velocity setpoint per follower fix (each
    follower on its own port, answered on it)."""
    import asyncio

    from pymavlink import mavutil
    from pymavlink.dialects.v20 import ardupilotmega as mav2

    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        conns = []
        followers = {follower_sysid(i) for i in range(len(follower_ports))}
        for port in (leader_port, *follower_ports):
            c = mavutil.mavlink_connection(
                f"udpin:127.0.0.1:{port}", source_system=FOLLOWER_SYSID, source_component=191
            )
            c.mav = mav2.MAVLink(c, srcSystem=FOLLOWER_SYSID, srcComponent=191)
            c.mav.robust_parsing = True
            conns.append(c)

        def on_readable(c) -> None:
            while True:
                data = c.recv()
                if not data:
                    return
                for m in c.mav.parse_buffer(data) or ():
                    if (
                        m.get_type() == "GLOBAL_POSITION_INT"
                        and m.get_srcSystem() in followers
                    ):
                        c.mav.send(
                            mav2.MAVLink_set_position_target_local_ned_message(
                                m.time_boot_ms,
                                m.get_srcSystem(),
                                1,
                                mav2.MAV_FRAME_LOCAL_NED,
                                TYPE_MASK_VELOCITY,
                                0.0,
                                0.0,
                                0.0,
                                m.vx * 0.01,
                                m.vy * 0.01,
                                m.vz * 0.01,
                                0.0,
                                0.0,
                                0.0,
                                0.0,
                                0.0,
                            )
                        )

        for c in conns:
            loop.add_reader(c.port.fileno(), on_readable, c)
        print("floor ready", flush=True)
        try:
            await asyncio.wait_for(stop.wait(), lifetime)
        except TimeoutError:
            pass
        for c in conns:
            loop.remove_reader(c.port.fileno())
            c.close()

    asyncio.run(main())
    return 0


# ------------------------------------------------------------------------ fake vehicles


class Vehicles:
    """Leader and followers on loopback: HEARTBEAT + SYSTEM_TIME at 1 Hz, positions at `rate`.

    One sender thread on a fixed schedule; one receiver thread blocked in select() on the
    followers' sockets, recording when each setpoint arrives (keyed by follower and its
    time_boot_ms).
    """

    def __init__(self, leader_port: int, follower_ports: list[int], rate_hz: float = 50.0,
                 phases_ms: list[int] | None = None) -> None:
        from pymavlink import mavutil
        from pymavlink.dialects.v20 import ardupilotmega as mav2

        self._mav2 = mav2
        self.period_ms = int(round(1000.0 / rate_hz))
        self.n = len(follower_ports)
        # Each follower's fixes go out at this offset into the period (ms): all 0 is the
        # lockstep burst (one stub stepping every vehicle on one tick)
        self.phases_ms = list(phases_ms) if phases_ms is not None else [0] * self.n
        self.conns = {}
        for name, sysid, port in (
            ("leader", LEADER_SYSID, leader_port),
            *((f"follower{i}", follower_sysid(i), p) for i, p in enumerate(follower_ports)),
        ):
            c = mavutil.mavlink_connection(
                f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=1
            )
            c.mav = mav2.MAVLink(c, srcSystem=sysid, srcComponent=1)
            c.port.bind(("127.0.0.1", 0))  # receive from the start, before the first send
            self.conns[name] = c
        # (follower index, time_boot_ms) -> perf_counter_ns at sendto / at recv of the setpoint
        self.sent: dict[tuple[int, int], int] = {}
        self.received: dict[tuple[int, int], int] = {}
        self.first_reply = threading.Event()
        self.other_replies = 0
        self.send_errors = 0
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._receive, name="bench-rx", daemon=True),
            threading.Thread(target=self._send_loop, name="bench-tx", daemon=True),
        ]

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        for c in self.conns.values():
            c.close()

    # --- kinematics (metres from home; time in s since start) --------------------------
    @staticmethod
    def _leader_state(t: float) -> tuple[float, float, float, float, float]:
        return 100.0, 30.0 + 12.0 * t, 0.0, 12.0, 90.0  # north, east, vn, ve, heading

    @staticmethod
    def _follower_state(t: float, i: int = 0, fleet: bool = False
                        ) -> tuple[float, float, float, float, float]:
        """Follower i: even ones to the leader's right (south), odd ones to its left (north),
        each pair 25 m further back and 30 m further out (formation_config's slots); with more
        than one follower all fly east, parallel (fake vehicles do not obey: converging tracks
        would meet, and the separation monitor would rightly abort the formation), starting
        FLEET_HEAD_START_M behind their slots' along-track place. They fly 3 m/s faster than
        the leader: without that margin they pass it a second or two after the start, and the
        plan (made on the first HEARTBEAT-and-SYSTEM_TIME second after the service connects,
        a phase that varies by a second) was feasible in some runs and refused in others."""
        import math

        j = i // 2
        if i == 0 and not fleet:
            hdg = 47.0
        else:
            hdg = 90.0
        n0 = -30.0 * j if i % 2 == 0 else 200.0 + 30.0 * j
        e0 = -25.0 * j - (FLEET_HEAD_START_M if fleet else 0.0)
        h = math.radians(hdg)
        vn, ve = 15.0 * math.cos(h), 15.0 * math.sin(h)
        return n0 + vn * t, e0 + ve * t, vn, ve, hdg

    def _position(self, boot_ms: int, state) -> object:
        import math

        n, e, vn, ve, hdg = state
        lat = HOME_LAT + n / 111320.0
        lon = HOME_LON + e / (111320.0 * math.cos(math.radians(HOME_LAT)))
        return self._mav2.MAVLink_global_position_int_message(
            boot_ms & 0xFFFFFFFF,
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round((HOME_ALT + ALTITUDE) * 1000)),
            int(round(ALTITUDE * 1000)),
            int(round(vn * 100)),
            int(round(ve * 100)),
            0,
            int(round(hdg * 100)) % 36000,
        )

    def _status(self, name: str, boot_ms: int, t_ms: int) -> list:
        m = self._mav2
        custom_mode = 4 if name.startswith("follower") else 3  # ArduCopter GUIDED / AUTO
        return [
            m.MAVLink_heartbeat_message(
                m.MAV_TYPE_QUADROTOR,
                m.MAV_AUTOPILOT_ARDUPILOTMEGA,
                m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_SAFETY_ARMED,
                custom_mode,
                m.MAV_STATE_ACTIVE,
                3,
            ),
            m.MAVLink_system_time_message(EPOCH_US + t_ms * 1000, boot_ms & 0xFFFFFFFF),
        ]

    def _send(self, name: str, msg, stamp_key: tuple[int, int] | None = None) -> None:
        c = self.conns[name]
        buf = msg.pack(c.mav)
        c.mav.seq = (c.mav.seq + 1) % 256
        try:
            if stamp_key is not None:
                self.sent[stamp_key] = time.perf_counter_ns()
            c.port.sendto(buf, c.destination_addr)
        except OSError:
            self.send_errors += 1

    def _sleep_until(self, deadline: float) -> bool:
        while True:
            left = deadline - time.perf_counter()
            if left <= 0 or self._stop.is_set():
                return not self._stop.is_set()
            time.sleep(min(left, 0.05))

    def _send_loop(self) -> None:
        p = self.period_ms
        t0 = time.perf_counter() + 0.01
        k = 0
        # The period's events in time order: each follower's fix at its phase, the leader's
        # fix and (once a second) every vehicle's HEARTBEAT and SYSTEM_TIME half a period in.
        # Events at the same offset go out as one burst. Messages are built 1 ms before their
        # slot, so nothing runs on this thread while a setpoint is on its way back (in the
        # lockstep burst; with independent phases another follower's may be).
        offsets = sorted({*self.phases_ms, p // 2})
        while not self._stop.is_set():
            t_ms = k * p
            for off in offsets:
                slot = t0 + (t_ms + off) / 1000.0
                if not self._sleep_until(slot - 0.001):
                    return
                msgs = []
                for i, phase in enumerate(self.phases_ms):
                    if phase == off:
                        # Each follower booted at its own time (1 s apart).
                        fb = FOLLOWER_BOOT_MS + 1000 * i + t_ms + off
                        state = self._follower_state((t_ms + off) / 1000.0, i, self.n > 1)
                        msgs.append((f"follower{i}", self._position(fb, state), (i, fb)))
                if off == p // 2:
                    lt_ms = t_ms + off
                    lb = LEADER_BOOT_MS + lt_ms
                    msgs.append(("leader", self._position(lb, self._leader_state(lt_ms / 1000.0)),
                                 None))
                    if k % int(round(1000 / p)) == 0:
                        msgs += [("leader", x, None) for x in self._status("leader", lb, lt_ms)]
                        for i in range(self.n):
                            fb = FOLLOWER_BOOT_MS + 1000 * i + lt_ms
                            msgs += [(f"follower{i}", x, None)
                                     for x in self._status(f"follower{i}", fb, lt_ms)]
                if not self._sleep_until(slot):
                    return
                for name, msg, key in msgs:
                    self._send(name, msg, stamp_key=key)
            k += 1

    def _receive(self) -> None:
        import select

        socks = {self.conns[f"follower{i}"].port: i for i in range(self.n)}
        for sock in socks:
            sock.setblocking(False)
        unpack = struct.unpack_from
        while not self._stop.is_set():
            ready, _, _ = select.select(list(socks), [], [], 0.2)
            for sock in ready:
                i = socks[sock]
                while True:
                    try:
                        data = sock.recv(2048)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:  # ECONNREFUSED from an ICMP before the server has bound
                        break
                    t = time.perf_counter_ns()
                    # MAVLink 2: magic, len, incompat, compat, seq, sysid, compid, msgid (3
                    # bytes); SET_POSITION_TARGET_LOCAL_NED's payload starts with time_boot_ms.
                    if len(data) >= 14 and data[0] == 0xFD:
                        msgid = data[7] | data[8] << 8 | data[9] << 16
                        if msgid == MSG_SET_POSITION_TARGET_LOCAL_NED:
                            boot = unpack("<I", data, 10)[0]
                            self.received.setdefault((i, boot), t)
                            self.first_reply.set()
                            continue
                    self.other_replies += 1


# --------------------------------------------------------------------------- one run


@dataclass
class Run:
    name: str
    ok: bool
    p50_ms: float = float("nan")
    p99_ms: float = float("nan")
    max_ms: float = float("nan")
    cpu_pct: float = float("nan")
    matched: int = 0
    sent: int = 0
    window_s: float = 0.0
    client_cpu_pct: float = float("nan")
    startup_s: float = float("nan")
    note: str = ""
    details: list[str] = field(default_factory=list)
    # p50 ms of each follower's fixes, in the order of the burst (a formation: each place in
    # the burst waits for the fixes sent before it)
    by_place: list[float] = field(default_factory=list)


def percentile(sorted_xs: list[float], q: float) -> float:
    """Nearest-rank percentile of an ascending list."""
    if not sorted_xs:
        return float("nan")
    i = max(0, min(len(sorted_xs) - 1, int(-(-q * len(sorted_xs) // 100)) - 1))
    return sorted_xs[i]


def service_config(leader_port: int, follower_port: int, rate_hz: float) -> str:
    """configs/demo/case2.toml with its [mavlink] section replaced."""
    out, skipping = [], False
    for line in DEMO_CONFIG.read_text(encoding="utf-8").splitlines():
        s = line.strip()
        if s.startswith("["):
            skipping = s == "[mavlink]"
        if not skipping:
            out.append(line)
    out += [
        "[mavlink]",
        f'leader = "udpin:127.0.0.1:{leader_port}"',
        f'follower = "udpin:127.0.0.1:{follower_port}"',
        f"leader_sysid = {LEADER_SYSID}",
        f"follower_sysid = {FOLLOWER_SYSID}",
        f"rate_hz = {rate_hz:g}",
        'output = "velocity"',
        "takeover = false",
        "leader_timeout = 1.0",
        "failsafe_hold = 3.0",
        'failsafe_action = "LOITER"',
        'exit_action = "none"  # the fake follower sends no COMMAND_ACK: exit at once on SIGINT',
        "",
    ]
    return "\n".join(out)


def formation_config(leader_port: int, follower_ports: list[int], rate_hz: float) -> str:
    """configs/demo/case2.toml's guidance with [[followers]]: eight slots in a wedge, pairs
    (25 k, +-25 k) behind the leader, each follower on its own port, all in GUIDED already."""
    out, skipping = [], False
    for line in DEMO_CONFIG.read_text(encoding="utf-8").splitlines():
        s = line.strip()
        if s.startswith("["):
            skipping = s in ("[mavlink]", "[formation]")
        if not skipping:
            out.append(line)
    out += [
        "[formation]",
        "engagement_time = 100.0",
        "min_separation = 15.0",
        "[mavlink]",
        f'leader = "udpin:127.0.0.1:{leader_port}"',
        f'follower = "udpin:127.0.0.1:{follower_ports[0]}"',
        f"leader_sysid = {LEADER_SYSID}",
        f"rate_hz = {rate_hz:g}",
        'output = "velocity"',
        "takeover = false",
        "leader_timeout = 1.0",
        "failsafe_hold = 3.0",
        'failsafe_action = "LOITER"',
        'exit_action = "none"',
    ]
    for i, port in enumerate(follower_ports):
        k = i // 2 + 1
        side = 1.0 if i % 2 == 0 else -1.0
        out += [
            "[[followers]]",
            f"sysid = {follower_sysid(i)}",
            f'connection = "udpin:127.0.0.1:{port}"',
            f"forward_clearance = {25.0 * k}",
            f"lateral_clearance = {side * 25.0 * k}",
        ]
    return "\n".join(out) + "\n"


def stop_process(proc: subprocess.Popen, timeout: float = 5.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)


def phase_offsets(n: int, period_ms: int, phases: str) -> list[int] | None:
    """Each follower's offset into the period, ms: None for the lockstep burst; for
    independent phases, n distinct whole milliseconds drawn once with a fixed seed, as from
    autopilots that booted at unrelated instants (the same draw in every run)."""
    if phases == "lockstep" or n == 1:
        return None
    return sorted(random.Random(PHASE_SEED).sample(range(period_ms), n))


def run_once(kind: str, a, tmp: Path, index: int, n: int = 1, phases: str = "lockstep") -> Run:
    rate = a.rate if n == 1 else FLEET_RATE_HZ
    ports = free_udp_ports(1 + n)
    lp, fps = ports[0], ports[1:]
    lifetime = a.warmup + a.duration + a.startup_timeout + 30.0
    tag = "" if n == 1 else f", 1 leader + {n} followers"
    offsets = phase_offsets(n, int(round(1000.0 / rate)), phases)
    if offsets is not None:
        tag += ", independent phases"
    if kind == "floor":
        name = f"floor: asyncio + pymavlink echo{tag}"
        argv = [
            sys.executable,
            str(Path(__file__).resolve()),
            "--floor-server",
            str(lp),
            ",".join(str(p) for p in fps),
            f"{lifetime:.0f}",
        ]
    else:
        name = f"service: companion run{tag}"
        cfg = tmp / f"service-{n}-{phases}-{index}.toml"
        text = service_config(lp, fps[0], rate) if n == 1 else formation_config(lp, fps, rate)
        cfg.write_text(text, encoding="utf-8")
        argv = [sys.executable, "-m", "companion", "run", str(cfg)]
        if a.profile:  # cProfile of the whole service process (startup and planning too)
            prof = Path(a.profile) / f"service-{n}-{phases}-{index}.prof"
            argv[1:1] = ["-m", "cProfile", "-o", str(prof)]
    stem = f"{kind}-{n}-{phases}-{index}"
    out_path, err_path = tmp / f"{stem}.out", tmp / f"{stem}.err"
    with open(out_path, "w") as out, open(err_path, "w") as err:
        t_start = time.perf_counter()
        nice = a.nice
        proc = subprocess.Popen(argv, stdout=out, stderr=err, cwd=ROOT,
                                preexec_fn=(lambda: os.nice(nice)) if nice else None)
        veh = Vehicles(lp, fps, rate, offsets)
        run = Run(name, ok=False)
        try:
            veh.start()
            deadline = time.perf_counter() + a.startup_timeout
            while not veh.first_reply.wait(0.1):
                if proc.poll() is not None or time.perf_counter() > deadline:
                    break
            if not veh.first_reply.is_set():
                run.note = f"no setpoint within {a.startup_timeout:g} s" + (
                    f" (exited {proc.returncode})" if proc.poll() is not None else ""
                )
                return run
            run.startup_s = time.perf_counter() - t_start
            time.sleep(a.warmup)
            if proc.poll() is not None:
                run.note = f"exited {proc.returncode} during warm-up"
                return run
            c0, w0, cc0 = cpu_seconds(proc.pid), time.perf_counter_ns(), time.process_time()
            time.sleep(a.duration)
            if proc.poll() is not None:
                run.note = f"exited {proc.returncode} during the measurement"
                return run
            c1, w1, cc1 = cpu_seconds(proc.pid), time.perf_counter_ns(), time.process_time()
            time.sleep(0.05)  # let the last replies of the window arrive
        finally:
            veh.stop()
            stop_process(proc)
    wall = (w1 - w0) / 1e9
    window = [k for k, t in veh.sent.items() if w0 <= t <= w1]
    lat = sorted((veh.received[k] - veh.sent[k]) / 1e6 for k in window if k in veh.received)
    run.ok = bool(lat)
    run.sent, run.matched, run.window_s = len(window), len(lat), wall
    run.p50_ms, run.p99_ms = percentile(lat, 50), percentile(lat, 99)
    run.max_ms = lat[-1] if lat else float("nan")
    if n > 1:
        for i in range(n):
            mine = sorted((veh.received[k] - veh.sent[k]) / 1e6
                          for k in window if k[0] == i and k in veh.received)
            run.by_place.append(percentile(mine, 50))
    run.cpu_pct = 100.0 * (c1 - c0) / wall
    run.client_cpu_pct = 100.0 * (cc1 - cc0) / wall
    if not lat:
        run.note = "no setpoint matched in the window"
    elif run.matched < run.sent:
        run.note = f"{run.sent - run.matched} fixes without a setpoint"
    if veh.send_errors:
        run.note += f" {veh.send_errors} send errors"
    return run


def diagnose(kind: str, tmp: Path, index: int, n: int = 1, phases: str = "lockstep") -> str:
    parts = []
    for suffix in ("out", "err"):
        p = tmp / f"{kind}-{n}-{phases}-{index}.{suffix}"
        text = p.read_text(errors="replace") if p.exists() else ""
        lines = text.splitlines()
        parts.append(f"--- {kind} std{suffix} (last 30 lines) ---\n" + "\n".join(lines[-30:]))
    return "\n".join(parts)


def median_run(runs: list[Run]) -> Run:
    """Each figure's median over the runs that measured something (not one run's figures:
    on a shared machine the run with the median p99 need not have the median CPU)."""
    good = [r for r in runs if r.ok]
    if not good:
        return runs[0]
    med = statistics.median
    return Run(
        good[0].name,
        ok=True,
        p50_ms=med(r.p50_ms for r in good),
        p99_ms=med(r.p99_ms for r in good),
        max_ms=med(r.max_ms for r in good),
        cpu_pct=med(r.cpu_pct for r in good),
        matched=sum(r.matched for r in good),
        sent=sum(r.sent for r in good),
    )


def fmt(v: float, spec: str = ".3f") -> str:
    return "-" if v != v else format(v, spec)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=20.0, help="measurement window, s")
    p.add_argument(
        "--warmup", type=float, default=5.0, help="discarded after the first setpoint, s"
    )
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--rate", type=float, default=50.0,
                   help="position rate of each vehicle with one follower, Hz (a formation: 20)")
    p.add_argument("--followers", default="1,8",
                   help="comma-separated follower counts to measure (1: issue 7, 8: issue 11)")
    p.add_argument("--phases", default="lockstep,independent",
                   help="with several followers, when their fixes go out in each period: "
                        "'lockstep' (all eight in one burst, as one stub stepping every vehicle "
                        "sends them: the worst case) and/or 'independent' (each at its own "
                        "offset, as from separate autopilots)")
    p.add_argument("--startup-timeout", type=float, default=30.0)
    p.add_argument("--only", choices=("floor", "service"), default=None)
    p.add_argument("--quick", action="store_true", help="smoke run: 1 repeat, 1 s + 1 s")
    p.add_argument("--nice", type=int, default=0,
                   help="both servers (floor and service) at this nice value (negative: root; "
                        "a scheduling priority the deployment may give the service)")
    p.add_argument("--profile", metavar="DIR", default=None,
                   help="run the service under cProfile, writing DIR/service-N-PHASES-I.prof (the "
                        "latencies then include the profiler's cost: figures not meaningful)")
    p.add_argument(
        "--floor-server", nargs=3, metavar=("LPORT", "FPORTS", "LIFETIME"), help=argparse.SUPPRESS
    )
    a = p.parse_args(argv)
    if a.floor_server:
        lport, fports, life = a.floor_server
        return floor_server(int(lport), [int(x) for x in fports.split(",")], float(life))
    if a.quick:
        a.duration, a.warmup, a.repeats = 1.0, 1.0, 1
    try:
        counts = [int(x) for x in a.followers.split(",") if x.strip()]
    except ValueError:
        counts = []
    if not counts or any(not 1 <= c <= 8 for c in counts):
        p.error(f"--followers {a.followers!r}: comma-separated counts from 1 to 8")
    phase_modes = [x.strip() for x in a.phases.split(",") if x.strip()]
    if not phase_modes or any(x not in ("lockstep", "independent") for x in phase_modes):
        p.error(f"--phases {a.phases!r}: lockstep, independent or both")
    kinds = [a.only] if a.only else ["floor", "service"]
    cases = [(n, ph) for n in counts for ph in (phase_modes if n > 1 else ["lockstep"])]
    results: dict[tuple[int, str, str], list[Run]] = {
        (n, ph, k): [] for n, ph in cases for k in kinds}
    failed_diag = []
    with tempfile.TemporaryDirectory(prefix="bench_service-") as td:
        tmp = Path(td)
        for i in range(a.repeats):
            for n, ph in cases:
                for kind in kinds:
                    r = run_once(kind, a, tmp, i, n, ph)
                    results[(n, ph, kind)].append(r)
                    if not r.ok:
                        failed_diag.append(
                            f"{kind} ({n} followers, {ph}) run {i + 1}: {r.note}\n"
                            + diagnose(kind, tmp, i, n, ph)
                        )

    print(f"# bench_service on {machine()}")
    print(
        f"# one leader and 1 follower at {a.rate:g} Hz"
        + (f", and one leader and N followers at {FLEET_RATE_HZ:g} Hz (N = "
           f"{', '.join(str(n) for n in counts if n > 1)})" if any(n > 1 for n in counts) else "")
        + f" over loopback; window {a.duration:g} s after {a.warmup:g} s warm-up; each figure "
        f"the median of {a.repeats} run(s){' (--quick: figures not meaningful)' if a.quick else ''}"
    )
    if any(n > 1 and ph == "independent" for n, ph in cases):
        fleet_ms = int(round(1000.0 / FLEET_RATE_HZ))
        print("# independent phases: follower fixes at "
              + ", ".join(f"{n}: {phase_offsets(n, fleet_ms, 'independent')} ms"
                          for n, ph in cases if n > 1 and ph == "independent")
              + f" into each {fleet_ms} ms period, the leader's at {fleet_ms // 2} ms")
    rows = []
    for n, ph in cases:
        p99_t = P99_TARGET_MS if n == 1 else FLEET_P99_TARGET_MS
        cpu_t = CPU_TARGET_PCT if n == 1 else FLEET_CPU_TARGET_PCT
        for kind in kinds:
            r = median_run(results[(n, ph, kind)])
            if kind == "floor":
                rows.append((r.name, r.p50_ms, r.p99_ms, r.cpu_pct,
                             FLOOR_ISSUE if n == 1 else "(same machine, same run)", None))
                continue
            if n == 1:
                lat_ok = r.ok and r.p50_ms <= P50_TARGET_MS and r.p99_ms <= p99_t
                lat_target = f"p50 <= {P50_TARGET_MS:g}, p99 <= {p99_t:g} ms"
            else:
                lat_ok = r.ok and r.p99_ms <= p99_t
                lat_target = f"p99 <= {p99_t:g} ms"
            rows.append((r.name + " latency", r.p50_ms, r.p99_ms, r.cpu_pct, lat_target, lat_ok))
            rows.append((r.name + " CPU", float("nan"), float("nan"), r.cpu_pct,
                         f"CPU <= {cpu_t:g} % of a core", r.ok and r.cpu_pct <= cpu_t))
    w = max(len(x[0]) for x in rows)
    tw = max(len(x[4]) for x in rows)
    print(
        f"{'benchmark':<{w}}  {'p50 ms':>7}  {'p99 ms':>7}  {'CPU %':>6}  {'target':<{tw}}  result"
    )
    for name, p50, p99, cpu, target, ok in rows:
        verdict = "" if ok is None else ("PASS" if ok else "FAIL")
        print(
            f"{name:<{w}}  {fmt(p50):>7}  {fmt(p99):>7}  {fmt(cpu, '.2f'):>6}  "
            f"{target:<{tw}}  {verdict}"
        )
    print()
    print("# every run: p50 / p99 / max ms, server CPU %, client CPU %, matched/sent, startup s")
    for (n, ph, kind), runs in results.items():
        for i, r in enumerate(runs):
            mode = "" if n == 1 else f" {ph}"
            print(
                f"#   {kind:<7} {n} follower(s){mode} {i + 1}: {fmt(r.p50_ms)} / {fmt(r.p99_ms)} / "
                f"{fmt(r.max_ms)} ms, {fmt(r.cpu_pct, '.2f')} %, client "
                f"{fmt(r.client_cpu_pct, '.2f')} %, {r.matched}/{r.sent}, "
                f"{fmt(r.startup_s, '.2f')} s {r.note}".rstrip()
            )
            if r.by_place:
                where = "in the burst" if ph == "lockstep" else "(follower 1..n)"
                print(f"#       p50 ms by place {where}: "
                      + " ".join(fmt(x) for x in r.by_place))
    if failed_diag:
        print("\n".join(failed_diag), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
