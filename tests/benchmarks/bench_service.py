"""Benchmark: the companion service's latency (telemetry in -> setpoint out) and CPU at 50 Hz.

    python tests/benchmarks/bench_service.py [--duration 20] [--warmup 5] [--repeats 3] [--quick]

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
import platform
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

from companion.service_cli import free_udp_ports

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


def machine() -> str:
    load = ""
    if hasattr(os, "getloadavg"):
        load = ", load {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())
    return (
        f"{platform.node()}: {platform.system()} {platform.release()} {platform.machine()}, "
        f"{os.cpu_count()} CPUs, {platform.processor() or 'cpu n/a'}, "
        f"Python {platform.python_version()} ({platform.python_implementation()}){load}"
    )


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process, from /proc/<pid>/stat (fields 14 and 15)."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# ------------------------------------------------------------------------ floor server


def floor_server(leader_port: int, follower_port: int, lifetime: float) -> int:
    """The floor: asyncio + pymavlink, echoing one velocity setpoint per follower fix."""
    import asyncio

    from pymavlink import mavutil
    from pymavlink.dialects.v20 import ardupilotmega as mav2

    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        conns = []
        for port in (leader_port, follower_port):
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
                        and m.get_srcSystem() == FOLLOWER_SYSID
                    ):
                        c.mav.send(
                            mav2.MAVLink_set_position_target_local_ned_message(
                                m.time_boot_ms,
                                FOLLOWER_SYSID,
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
    """Leader and follower on loopback: HEARTBEAT + SYSTEM_TIME at 1 Hz, positions at `rate`.

    One sender thread on a fixed schedule; one receiver thread blocked in recv() on the
    follower's socket, recording when each setpoint arrives (keyed by its time_boot_ms).
    """

    def __init__(self, leader_port: int, follower_port: int, rate_hz: float = 50.0) -> None:
        from pymavlink import mavutil
        from pymavlink.dialects.v20 import ardupilotmega as mav2

        self._mav2 = mav2
        self.period_ms = int(round(1000.0 / rate_hz))
        self.conns = {}
        for name, sysid, port in (
            ("leader", LEADER_SYSID, leader_port),
            ("follower", FOLLOWER_SYSID, follower_port),
        ):
            c = mavutil.mavlink_connection(
                f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=1
            )
            c.mav = mav2.MAVLink(c, srcSystem=sysid, srcComponent=1)
            c.port.bind(("127.0.0.1", 0))  # receive from the start, before the first send
            self.conns[name] = c
        self.sent: dict[int, int] = {}  # follower time_boot_ms -> perf_counter_ns at sendto
        self.received: dict[int, int] = {}  # setpoint time_boot_ms -> perf_counter_ns at recv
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
    def _follower_state(t: float) -> tuple[float, float, float, float, float]:
        import math

        h = math.radians(47.0)
        vn, ve = 15.0 * math.cos(h), 15.0 * math.sin(h)
        return vn * t, ve * t, vn, ve, 47.0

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
        custom_mode = 4 if name == "follower" else 3  # ArduCopter GUIDED / AUTO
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

    def _send(self, name: str, msg, stamp_key: int | None = None) -> None:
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
        while not self._stop.is_set():
            t_ms = k * p
            # Follower fix at k*p; leader fix and (once a second) both vehicles' HEARTBEAT
            # and SYSTEM_TIME half a period later. Messages are built 1 ms before their slot,
            # so nothing runs on this thread while a setpoint is on its way back.
            slot = t0 + t_ms / 1000.0
            if not self._sleep_until(slot - 0.001):
                return
            fb = FOLLOWER_BOOT_MS + t_ms
            msg = self._position(fb, self._follower_state(t_ms / 1000.0))
            if not self._sleep_until(slot):
                return
            self._send("follower", msg, stamp_key=fb)
            lt_ms = t_ms + p // 2
            if not self._sleep_until(t0 + lt_ms / 1000.0 - 0.001):
                return
            lb = LEADER_BOOT_MS + lt_ms
            msgs = [("leader", self._position(lb, self._leader_state(lt_ms / 1000.0)))]
            if k % int(round(1000 / p)) == 0:
                msgs += [("leader", x) for x in self._status("leader", lb, lt_ms)]
                msgs += [("follower", x) for x in self._status("follower", fb + p // 2, lt_ms)]
            if not self._sleep_until(t0 + lt_ms / 1000.0):
                return
            for name, msg in msgs:
                self._send(name, msg)
            k += 1

    def _receive(self) -> None:
        sock = self.conns["follower"].port
        sock.settimeout(0.2)
        unpack = struct.unpack_from
        while not self._stop.is_set():
            try:
                data = sock.recv(2048)
            except TimeoutError:
                continue
            except OSError:  # ECONNREFUSED from an ICMP before the server has bound
                time.sleep(0.01)
                continue
            t = time.perf_counter_ns()
            # MAVLink 2: magic, len, incompat, compat, seq, sysid, compid, msgid (3 bytes);
            # SET_POSITION_TARGET_LOCAL_NED's payload starts with time_boot_ms (uint32).
            if len(data) >= 14 and data[0] == 0xFD:
                msgid = data[7] | data[8] << 8 | data[9] << 16
                if msgid == MSG_SET_POSITION_TARGET_LOCAL_NED:
                    boot = unpack("<I", data, 10)[0]
                    self.received.setdefault(boot, t)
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


def stop_process(proc: subprocess.Popen, timeout: float = 5.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)


def run_once(kind: str, a, tmp: Path, index: int) -> Run:
    lp, fp = free_udp_ports(2)
    lifetime = a.warmup + a.duration + a.startup_timeout + 30.0
    if kind == "floor":
        name = "floor: asyncio + pymavlink echo"
        argv = [
            sys.executable,
            str(Path(__file__).resolve()),
            "--floor-server",
            str(lp),
            str(fp),
            f"{lifetime:.0f}",
        ]
    else:
        name = "service: companion run"
        cfg = tmp / f"service-{index}.toml"
        cfg.write_text(service_config(lp, fp, a.rate), encoding="utf-8")
        argv = [sys.executable, "-m", "companion", "run", str(cfg)]
    out_path, err_path = tmp / f"{kind}-{index}.out", tmp / f"{kind}-{index}.err"
    with open(out_path, "w") as out, open(err_path, "w") as err:
        t_start = time.perf_counter()
        proc = subprocess.Popen(argv, stdout=out, stderr=err, cwd=ROOT)
        veh = Vehicles(lp, fp, a.rate)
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
    run.cpu_pct = 100.0 * (c1 - c0) / wall
    run.client_cpu_pct = 100.0 * (cc1 - cc0) / wall
    if not lat:
        run.note = "no setpoint matched in the window"
    elif run.matched < run.sent:
        run.note = f"{run.sent - run.matched} fixes without a setpoint"
    if veh.send_errors:
        run.note += f" {veh.send_errors} send errors"
    return run


def diagnose(kind: str, tmp: Path, index: int) -> str:
    parts = []
    for suffix in ("out", "err"):
        p = tmp / f"{kind}-{index}.{suffix}"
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
    p.add_argument("--rate", type=float, default=50.0, help="position rate of each vehicle, Hz")
    p.add_argument("--startup-timeout", type=float, default=30.0)
    p.add_argument("--only", choices=("floor", "service"), default=None)
    p.add_argument("--quick", action="store_true", help="smoke run: 1 repeat, 2 s + 3 s")
    p.add_argument(
        "--floor-server", nargs=3, metavar=("LPORT", "FPORT", "LIFETIME"), help=argparse.SUPPRESS
    )
    a = p.parse_args(argv)
    if a.floor_server:
        lport, fport, life = a.floor_server
        return floor_server(int(lport), int(fport), float(life))
    if a.quick:
        a.duration, a.warmup, a.repeats = 3.0, 2.0, 1
    kinds = [a.only] if a.only else ["floor", "service"]
    results: dict[str, list[Run]] = {k: [] for k in kinds}
    failed_diag = []
    with tempfile.TemporaryDirectory(prefix="bench_service-") as td:
        tmp = Path(td)
        for i in range(a.repeats):
            for kind in kinds:
                r = run_once(kind, a, tmp, i)
                results[kind].append(r)
                if not r.ok:
                    failed_diag.append(f"{kind} run {i + 1}: {r.note}\n" + diagnose(kind, tmp, i))

    print(f"# bench_service on {machine()}")
    print(
        f"# two vehicles at {a.rate:g} Hz over loopback; window {a.duration:g} s after "
        f"{a.warmup:g} s warm-up; each figure the median of {a.repeats} run(s)"
        f"{' (--quick: figures not meaningful)' if a.quick else ''}"
    )
    rows = []
    for kind in kinds:
        r = median_run(results[kind])
        if kind == "floor":
            rows.append((r.name, r.p50_ms, r.p99_ms, r.cpu_pct, FLOOR_ISSUE, None))
        else:
            lat_ok = r.ok and r.p50_ms <= P50_TARGET_MS and r.p99_ms <= P99_TARGET_MS
            rows.append(
                (
                    r.name + " latency",
                    r.p50_ms,
                    r.p99_ms,
                    r.cpu_pct,
                    f"p50 <= {P50_TARGET_MS:g}, p99 <= {P99_TARGET_MS:g} ms",
                    lat_ok,
                )
            )
            cpu_ok = r.ok and r.cpu_pct <= CPU_TARGET_PCT
            rows.append(
                (
                    r.name + " CPU",
                    float("nan"),
                    float("nan"),
                    r.cpu_pct,
                    f"CPU <= {CPU_TARGET_PCT:g} % of a core",
                    cpu_ok,
                )
            )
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
    for kind in kinds:
        for i, r in enumerate(results[kind]):
            print(
                f"#   {kind:<7} {i + 1}: {fmt(r.p50_ms)} / {fmt(r.p99_ms)} / {fmt(r.max_ms)} ms, "
                f"{fmt(r.cpu_pct, '.2f')} %, client {fmt(r.client_cpu_pct, '.2f')} %, "
                f"{r.matched}/{r.sent}, {fmt(r.startup_s, '.2f')} s {r.note}".rstrip()
            )
    if failed_diag:
        print("\n".join(failed_diag), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
