"""`python -m sitl_stub --config FILE [--speedup N] [--duration S]` (also `sitl-stub`).

Exit status: 0 ok; 2 bad usage or configuration (one stderr line: key, value, what is
allowed); 1 anything else (e.g. an endpoint that cannot be opened).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
import signal
import sys

from sitl_stub.config import ConfigError, load_config
from sitl_stub.world import World

log = logging.getLogger("sitl_stub")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sitl-stub", description=__doc__.splitlines()[0])
    p.add_argument("--config", required=True, help="stub TOML file (interfaces.md)")
    p.add_argument("--speedup", type=float, help="simulation speed / wall speed (overrides file)")
    p.add_argument("--duration", type=float, help="stop after S seconds of simulation time")
    p.add_argument("--log-level", default="INFO",
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="stderr log level")
    return p


async def _run(world: World, duration: float | None) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, world.stop)
    await world.run(duration)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)  # usage errors: argparse exits with 2
    try:
        if args.speedup is not None and not (math.isfinite(args.speedup)
                                             and 0 < args.speedup <= 1000):
            raise ConfigError("--speedup", args.speedup, "a number in (0, 1000]")
        if args.duration is not None and not (math.isfinite(args.duration)
                                              and args.duration > 0):
            raise ConfigError("--duration", args.duration, "a positive number of seconds")
        try:
            config = load_config(args.config)
        except OSError as exc:
            raise ConfigError("--config", args.config, f"a readable file ({exc.strerror})") \
                from exc
    except ConfigError as exc:
        print(f"sitl-stub: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(stream=sys.stderr, level=args.log_level,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    world = World.from_config(config, speedup=args.speedup)
    try:
        asyncio.run(_run(world, args.duration))
    except KeyboardInterrupt:
        pass
    except OSError as exc:
        log.error("cannot run: %s", exc)
        return 1
    s = world.stats()
    log.info("simulated %.1f s in %.2f s wall: real-time factor %.1f (speedup %g)",
             s["sim_s"], s["wall_s"], s["real_time_factor"], s["speedup"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
