"""The simulated world: one simulation clock (with speedup), the wind, several vehicles.

Physics runs at a fixed step of simulation time (physics_rate_hz, 100 Hz by default); each
vehicle's streams are scheduled on simulation time; wall pacing is sim / speedup. When the
machine cannot keep up, simulation time simply runs slower than requested (it never skips
steps), and `stats()` reports the real-time factor achieved.

Python API (what `python -m sitl_stub` does):

    world = World.from_config("configs/stub/two_vehicles.toml", speedup=20)
    await world.run(duration=60.0)      # or: task = asyncio.create_task(world.run()); world.stop()

or, from synchronous code / another event loop, `with BackgroundWorld(world): ...`.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from dataclasses import replace
from pathlib import Path

from sitl_stub.config import StubConfig, load_config
from sitl_stub.vehicle import Vehicle

log = logging.getLogger("sitl_stub.world")

MAX_BATCH = 20  # physics steps between two looks at the sockets (bounds UDP bursts)
MIN_SLEEP = 0.002  # s wall: batch steps rather than wake up for every one
SUMMARY_PERIOD = 5.0  # s wall between bad-input log lines


class World:
    def __init__(self, config: StubConfig) -> None:
        self.config = config
        self.speedup = config.speedup
        self.position_rate_hz = config.position_rate_hz
        self.dt = 1.0 / config.physics_rate_hz
        self.wind: tuple[float, float] = (config.wind_north, config.wind_east)
        self._wind_from_deg = 0.0  # kept for SIM_WIND_DIR while the speed is zero
        self.epoch = config.epoch if config.epoch is not None else time.time()
        self.t = 0.0
        self.ticks = 0
        self.loop: asyncio.AbstractEventLoop | None = None
        self._stopping = False
        self._wake: asyncio.Event | None = None
        self._wall_anchor = 0.0
        self._t_anchor = 0.0
        self._wall_start = 0.0
        self._wall_end: float | None = None
        self.started = threading.Event()
        self.vehicles = [Vehicle(vc, self) for vc in config.vehicles]

    @classmethod
    def from_config(cls, config: StubConfig | str | Path, speedup: float | None = None) -> World:
        cfg = config if isinstance(config, StubConfig) else load_config(config)
        if speedup is not None:
            cfg = replace(cfg, speedup=speedup)
        return cls(cfg)

    def wall_time(self) -> float:
        """Wall-clock seconds (for protocol timeouts with real clients, see mission.py)."""
        return self.loop.time() if self.loop is not None else time.monotonic()

    def vehicle(self, sysid: int) -> Vehicle:
        return next(v for v in self.vehicles if v.sysid == sysid)

    # wind and speedup, also reachable as SIM_WIND_SPD / SIM_WIND_DIR / SIM_SPEEDUP ----------
    def wind_speed(self) -> float:
        return math.hypot(*self.wind)

    def wind_direction(self) -> float:
        """Degrees the wind comes from (SITL SIM_WIND_DIR convention), in [0, 360)."""
        wn, we = self.wind
        if self.wind_speed() > 0:
            return math.degrees(math.atan2(-we, -wn)) % 360.0
        return self._wind_from_deg

    def _set_wind_polar(self, speed: float, from_deg: float) -> None:
        self._wind_from_deg = from_deg % 360.0
        a = math.radians(from_deg)
        self.wind = (-speed * math.cos(a), -speed * math.sin(a))
        log.info("wind now %.2f m/s from %.0f deg (north %.2f, east %.2f)", speed, from_deg,
                 *self.wind)

    def set_wind_speed(self, speed: float) -> None:
        self._set_wind_polar(speed, self.wind_direction())

    def set_wind_direction(self, from_deg: float) -> None:
        self._set_wind_polar(self.wind_speed(), from_deg)

    def set_speedup(self, speedup: float) -> None:
        """Change the pace without a jump in simulation time.

        A SIM_SPEEDUP outside the documented (0, 1000] has no meaning as a pace (zero or less
        would stop or reverse simulated time; far above 1000 the loop cannot keep up and starves
        the sockets): it leaves the pace as it is, and the parameter reads back the pace used.
        """
        if not 0 < speedup <= 1000.0:
            log.info("SIM_SPEEDUP %g ignored: the pace stays %g", speedup, self.speedup)
            return
        speedup = max(speedup, 0.01)
        if self.loop is not None:
            self._t_anchor, self._wall_anchor = self.t, self.loop.time()
        self.speedup = speedup
        log.info("speedup now %g", speedup)

    # running ----------------------------------------------------------------------------
    def step(self) -> None:
        """One physics step of every vehicle (and the messages due then)."""
        self.ticks += 1
        self.t = self.ticks * self.dt
        for v in self.vehicles:
            v.tick(self.t, self.dt)

    async def start(self) -> None:
        """Open every vehicle's endpoint (run() does this itself)."""
        if self.loop is not None:
            return
        self.loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        opened = []
        try:
            for v in self.vehicles:
                await v.link.open()
                opened.append(v)
                log.info("sysid %d (%s, %s, %s) on %s [local %s:%d]", v.sysid, v.cfg.role,
                         v.flavour.name, v.mode, v.cfg.connection, *v.link.local_address)
        except BaseException:
            for v in opened:
                await v.link.close()
            self.loop = None
            raise
        for v in self.vehicles:
            v.emit_due(self.t)  # heartbeat and friends at t = 0

    async def run(self, duration: float | None = None) -> None:
        """Fly until stop() or until `duration` s of simulation time have passed."""
        await self.start()
        loop = self.loop
        assert loop is not None and self._wake is not None
        self._wall_start = self._wall_anchor = loop.time()
        self._t_anchor = self.t
        self.started.set()
        last_summary = self._wall_start
        try:
            while not self._stopping:
                if duration is not None and self.t >= duration - 1e-9:
                    break
                now = loop.time()
                target = self._t_anchor + (now - self._wall_anchor) * self.speedup
                if duration is not None:
                    target = min(target, duration)
                n = 0
                while self.t + self.dt <= target + 1e-9 and n < MAX_BATCH:
                    self.step()
                    n += 1
                if now - last_summary >= SUMMARY_PERIOD:
                    last_summary = now
                    self.log_bad_input()
                if n >= MAX_BATCH:
                    await asyncio.sleep(0)  # let datagrams in, then catch up
                    continue
                next_wall = self._wall_anchor + (self.t + self.dt - self._t_anchor) / self.speedup
                delay = max(next_wall - loop.time(), MIN_SLEEP)
                try:
                    await asyncio.wait_for(self._wake.wait(), delay)
                except TimeoutError:
                    pass
        finally:
            self._wall_end = loop.time()
            self.log_bad_input()
            for v in self.vehicles:
                await v.link.close()
            self.loop = None
            log.info("stopped at t=%.2f s sim after %.2f s wall", self.t,
                     self._wall_end - self._wall_start)

    def stop(self) -> None:
        """Ask run() to return; safe from any thread."""
        self._stopping = True
        loop, wake = self.loop, self._wake
        if loop is not None and wake is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(wake.set)
            except RuntimeError:
                pass

    def log_bad_input(self) -> None:
        for v in self.vehicles:
            line = v.bad_input_summary()
            if line:
                log.warning(line)

    def stats(self) -> dict[str, float]:
        end = self._wall_end if self._wall_end is not None else (
            self.loop.time() if self.loop is not None else self._wall_start)
        wall = max(end - self._wall_start, 1e-9)
        return {"sim_s": self.t, "wall_s": wall, "real_time_factor": self.t / wall,
                "speedup": self.speedup}


class BackgroundWorld:
    """Run a World on its own thread and event loop (for synchronous callers and tests).

        with BackgroundWorld(World.from_config(cfg)) as world:
            ...   # endpoints are open here
    """

    def __init__(self, world: World, duration: float | None = None, timeout: float = 10.0):
        self.world = world
        self.duration = duration
        self.timeout = timeout
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="sitl-stub", daemon=True)

    def _main(self) -> None:
        try:
            asyncio.run(self.world.run(self.duration))
        except BaseException as exc:  # noqa: BLE001 - reported to the caller by start()
            self.error = exc
            self.world.started.set()

    def start(self) -> World:
        self._thread.start()
        if not self.world.started.wait(self.timeout):
            self.stop()
            raise TimeoutError("sitl_stub world did not start")
        if self.error is not None:
            raise self.error
        return self.world

    def stop(self) -> None:
        self.world.stop()
        self._thread.join(self.timeout)

    def __enter__(self) -> World:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
