"""Benchmark: 60 simulated seconds at --speedup 20 with two vehicles streaming at 20 Hz.

    python tests/benchmarks/bench_stub.py [--duration 60] [--speedup 20] [--vehicles 2]

Runs the stub in-process (the same World as `python -m sitl_stub`), with a ground station on
loopback that receives everything, and prints a table: wall time, real-time factor achieved,
messages per second received, CPU time. The acceptance figure is wall <= 5 s for 60 s at 20x.
Also runs an unpaced pass (speedup 1000) to show the headroom.
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import sys
import threading
import time

from sitl_stub.config import parse_config
from sitl_stub.world import World


class _Sink:
    """A ground station on its own thread (as a real client is another process)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.datagrams = 0
        self._stop = False
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop:
            try:
                self.sock.recv(65536)
                self.datagrams += 1
            except TimeoutError:
                pass

    def close(self) -> None:
        self._stop = True
        self._thread.join(2)
        self.sock.close()


async def _run(duration: float, speedup: float, vehicles: int) -> dict[str, float]:
    sink = _Sink()
    port = sink.port
    cfg = parse_config({
        "speedup": speedup, "position_rate_hz": 20,
        "vehicle": [{"sysid": i + 1, "role": "leader" if i == 0 else "follower",
                     "connection": f"udpout:127.0.0.1:{port}",
                     "mode": "AUTO" if i == 0 else "GUIDED", "lat": -35.36 + 0.001 * i}
                    for i in range(vehicles)],
        "wind": {"north": 1.0, "east": 2.0},
    })
    world = World(cfg)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    await world.run(duration)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    await asyncio.sleep(0.2)
    sink.close()
    return {"duration": duration, "speedup": speedup, "vehicles": vehicles, "wall_s": wall,
            "rtf": world.t / wall, "msgs_per_s": sink.datagrams / wall, "cpu_s": cpu,
            "msgs": sink.datagrams}


def bench(duration: float = 60.0, speedup: float = 20.0, vehicles: int = 2) -> dict[str, float]:
    return asyncio.run(_run(duration, speedup, vehicles))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--speedup", type=float, default=20.0)
    p.add_argument("--vehicles", type=int, default=2)
    a = p.parse_args(argv)
    rows = [bench(a.duration, a.speedup, a.vehicles), bench(a.duration, 1000.0, a.vehicles)]
    print(f"# sitl_stub benchmark on {socket.gethostname()}, Python {sys.version.split()[0]}")
    print(f"{'sim s':>6} {'speedup':>8} {'veh':>4} {'wall s':>7} {'RTF':>6} {'cpu s':>6} "
          f"{'msgs':>7} {'msg/s':>7}")
    for r in rows:
        print(f"{r['duration']:6.0f} {r['speedup']:8.0f} {r['vehicles']:4d} {r['wall_s']:7.2f} "
              f"{r['rtf']:6.1f} {r['cpu_s']:6.2f} {r['msgs']:7d} {r['msgs_per_s']:7.0f}")
    ok = rows[0]["wall_s"] <= 5.0 if (a.duration, a.speedup) == (60.0, 20.0) else True
    print("acceptance (60 s at 20x in <= 5 s wall):", "PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
