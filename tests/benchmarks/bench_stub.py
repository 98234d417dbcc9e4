"""Benchmark: sitl_stub's real-time factor, paced and unpaced, with two and five vehicles.

    python tests/benchmarks/bench_stub.py [--duration 60] [--quick]

Runs the stub in-process (the same World as `python -m sitl_stub`) with a ground station on
loopback, in another process, that receives everything; every vehicle streams positions at
20 Hz. Rows:
- 2 vehicles at --speedup 20 (the companion's demo pace): wall time for 60 s simulated;
- unpaced (speedup 1000: as fast as the machine runs it) with 2 vehicles (leader + follower)
  and with 5 (one leader, four followers), for both models (the followers circle / hover in
  GUIDED, the leader flies its AUTO line).
Targets (issue 13): unpaced real-time factor >= 50x with two vehicles and with five.
Prints one table: figure, measured, target, PASS/FAIL, the machine and its load (on a shared
2-CPU machine the wall-clock RTF depends on what else runs: each sendto wakes the receiving
process; the RTF per CPU second is the stub's own cost). `--quick` runs 10 s
simulated per row (for the smoke test; its figures are noisier). No test asserts a timing.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import os
import platform
import socket
import sys
import time

from sitl_stub.config import parse_config
from sitl_stub.world import World

UNPACED = 1000.0
TARGET_RTF = 50.0


def _receive(sock: socket.socket, count, stop) -> None:
    sock.settimeout(0.2)
    while not stop.is_set():
        try:
            sock.recv(65536)
            count.value += 1
        except TimeoutError:
            pass


class _Sink:
    """A ground station in another process, as a real client is (in a thread of this process it
    would fight the stub for the GIL, and each sendto would wait for it)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        ctx = multiprocessing.get_context("fork")
        self._count = ctx.Value("q", 0, lock=False)
        self._stop = ctx.Event()
        self._proc = ctx.Process(target=_receive, args=(self.sock, self._count, self._stop),
                                 daemon=True)
        self._proc.start()

    @property
    def datagrams(self) -> int:
        return int(self._count.value)

    def close(self) -> None:
        self._stop.set()
        self._proc.join(5)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5)
        self.sock.close()


async def _run(duration: float, speedup: float, vehicles: int, model: str) -> dict:
    sink = _Sink()
    cfg = parse_config({
        "speedup": speedup, "position_rate_hz": 20,
        "vehicle": [{"sysid": i + 1, "role": "leader" if i == 0 else "follower",
                     "connection": f"udpout:127.0.0.1:{sink.port}", "model": model,
                     "mode": "AUTO" if i == 0 else "GUIDED", "lat": -35.36 + 0.001 * i}
                    for i in range(vehicles)],
        "wind": {"north": 1.0, "east": 2.0},
    })
    world = World(cfg)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    await world.run(duration)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    await asyncio.sleep(0.3)  # the last datagrams in
    sink.close()
    return {"duration": duration, "speedup": speedup, "vehicles": vehicles, "model": model,
            "wall_s": wall, "rtf": world.t / wall, "cpu_s": cpu, "msgs": sink.datagrams,
            "msgs_per_s": sink.datagrams / wall}  # datagrams (a step's messages go together)


def bench(duration: float = 60.0, speedup: float = 20.0, vehicles: int = 2,
          model: str = "fixed_wing") -> dict:
    return asyncio.run(_run(duration, speedup, vehicles, model))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=60.0, help="simulated s per row")
    p.add_argument("--quick", action="store_true", help="10 s simulated per row")
    a = p.parse_args(argv)
    duration = 10.0 if a.quick else a.duration
    rows = [("paced 20x, 2 vehicles, fixed_wing", bench(duration, 20.0, 2), None)]
    for model in ("fixed_wing", "multirotor"):
        for n in (2, 5):
            rows.append((f"unpaced, {n} vehicles, {model}",
                         bench(duration, UNPACED, n, model), TARGET_RTF))
    print(f"# sitl_stub benchmark: {platform.node()}, {platform.system()} "
          f"{platform.release()} {platform.machine()}, {os.cpu_count()} CPUs, "
          f"Python {sys.version.split()[0]}; {duration:g} s simulated per row")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"# load average at the end {load:.2f}; RTF = simulated s / wall s; RTF/cpu = "
          "simulated s / this process's CPU s (what the stub itself costs, whatever else runs)")
    print(f"{'figure':38} {'wall s':>7} {'RTF':>7} {'cpu s':>6} {'RTF/cpu':>8} {'dgram/s':>8} "
          f"{'target':>8} result")
    ok = True
    for name, r, target in rows:
        if target is None:
            verdict, tgt = "report", "-"
        else:
            passed = r["rtf"] >= target
            ok = ok and passed
            verdict, tgt = ("PASS" if passed else "FAIL"), f">= {target:g}x"
        print(f"{name:38} {r['wall_s']:7.2f} {r['rtf']:7.1f} {r['cpu_s']:6.2f} "
              f"{r['duration'] / max(r['cpu_s'], 1e-9):8.1f} {r['msgs_per_s']:8.0f} {tgt:>8} "
              f"{verdict}")
    return 0 if ok or a.quick else 1


if __name__ == "__main__":
    sys.exit(main())
