"""`companion run` and `companion demo`: argument handling around service.Service."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

from .config import Config, ConfigError, load

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_INFEASIBLE = 0, 1, 2, 3

# ArduPilot SITL's default home (CMAC, Canberra), what `sim_vehicle.py` starts at.
DEMO_HOME = (-35.3632621, 149.1652374, 584.0)
REPO = Path(__file__).resolve().parents[1]
DEFAULT_DEMO_CONFIG = REPO / "configs" / "demo" / "case2.toml"


def _print_summary(summary: dict, as_json: bool, line: str) -> None:
    if as_json:
        print(json.dumps(summary, default=str))
    else:
        print(line)


def _apply_engagement_time(cfg: Config, t_f) -> Config:
    if t_f is None:
        return cfg
    return replace(cfg, scenario=replace(cfg.scenario, engagement_time=t_f))


def result_line(s: dict) -> str:
    def f(v, fmt=".3f"):
        return "-" if v is None else format(v, fmt)

    if s.get("refusal"):
        return f"REFUSED: {s['refusal']}"
    if s.get("reached"):
        head = f"formation reached after {f(s['engagement_time_actual'])} s"
    else:
        head = f"formation NOT reached ({s.get('end_reason') or s.get('state')})"
    return (
        f"[{s.get('model', 'mavlink')}/{s.get('output', '-')}] {head} "
        f"(planned {f(s.get('engagement_time'))} s, "
        f"e_t {f(s.get('engagement_time_error_pct'), '+.3f')} %, "
        f"{f(s.get('engagement_time_error_s'), '+.3f')} s); distance to the slot at the planned "
        f"time {f(s.get('distance_at_planned_time'), '.3f')} m; k = {f(s.get('k'))} m; "
        f"{s.get('setpoints_sent', 0)} setpoints"
        + _start_text(s)
    )


def _start_text(s: dict) -> str:
    g = s.get("start_geometry")
    if not g:
        return ""
    turn = s.get("turn_in_s") or 0.0
    return (
        f"; engaged with the leader at ({g['leader_x0']:.1f}, {g['leader_y0']:.1f}) m, "
        f"y_f {g['y_final']:.1f} m" + (f", {turn:.1f} s turn onto the path first" if turn else "")
    )


def _refuse_formation(cfg: Config) -> Config:
    """Several followers are planned and simulated offline; over MAVLink the service flies one
    follower. Say so rather than silently fly only the first."""
    if cfg.followers:
        raise ConfigError(
            "followers", f"{len(cfg.followers)} tables",
            "over MAVLink (run, demo) one follower for now: [[followers]] work with plan and "
            "simulate",
        )
    return cfg


# ------------------------------------------------------------------------------- run


def cmd_run(args) -> int:
    from .service import Service

    cfg = _refuse_formation(_apply_engagement_time(load(args.config), args.engagement_time))
    if cfg.mavlink.record:
        Path(cfg.mavlink.record).parent.mkdir(parents=True, exist_ok=True)
    service = Service(cfg, status=sys.stderr)
    report = asyncio.run(service.run())
    _print_summary(report.summary, args.json, result_line(report.summary))
    return report.exit_code


# ------------------------------------------------------------------------------ demo


def free_udp_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def stub_config_text(
    cfg: Config,
    leader_port: int,
    follower_port: int,
    speedup: float,
    home: tuple[float, float, float] = DEMO_HOME,
) -> str:
    """The stub's TOML for a companion config: the leader at (x_l0, y_l0) of the engagement
    frame, the follower at home flying its initial heading and speed in AUTO, the wind."""
    from .geo import LocalFrame
    from .guidance.frame import EngagementFrame

    s, f = cfg.scenario, cfg.scenario.follower
    course = math.radians(s.leader_course_deg)
    n, e = EngagementFrame(0.0, 0.0, course).to_local(s.leader_x0, s.leader_y0)
    lat, lon, _ = LocalFrame(home[0], home[1], home[2]).from_ned(n, e, 0.0)
    heading = f.initial_heading_deg if f.initial_heading_deg is not None else s.leader_course_deg
    speed = f.initial_speed if f.initial_speed is not None else s.leader_speed
    flavour = "arduplane" if cfg.mavlink.output == "arduplane" else "arducopter"
    m = cfg.mavlink
    return f"""# written by companion demo
speedup = {speedup!r}
position_rate_hz = {m.rate_hz!r}

[[vehicle]]
sysid = {m.leader_sysid}
role = "leader"
connection = "udpout:127.0.0.1:{leader_port}"
model = "fixed_wing"
lat = {lat!r}
lon = {lon!r}
alt = 100.0
course_deg = {s.leader_course_deg!r}
speed = {s.leader_speed!r}
accel = {s.leader_accel!r}
mode = "AUTO"

[[vehicle]]
sysid = {m.follower_sysid}
role = "follower"
connection = "udpout:127.0.0.1:{follower_port}"
flavour = "{flavour}"
model = "fixed_wing"
lat = {home[0]!r}
lon = {home[1]!r}
alt = 100.0
course_deg = {heading % 360.0!r}
speed = {speed!r}
mode = "AUTO"
min_turn_radius = {f.min_turn_radius!r}
stall_speed = {f.stall_speed!r}
max_speed = {f.max_speed!r}

[wind]
north = {s.wind_north!r}
east = {s.wind_east!r}
"""


def _stop_process(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def cmd_demo(args) -> int:
    from .service import Service

    path = Path(args.config) if args.config else DEFAULT_DEMO_CONFIG
    if not path.exists():
        raise ConfigError("CONFIG", str(path), "an existing companion config")
    if not (1.0 <= args.speedup <= 200.0):
        raise ConfigError("--speedup", args.speedup, ">= 1 and <= 200")
    cfg = _refuse_formation(load(path))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_f = cfg.scenario.engagement_time
    horizon = (t_f if isinstance(t_f, float) else 100.0) * 1.5 + 60.0  # telemetry seconds
    leader_port, follower_port = free_udp_ports(2)
    stub_toml = out / "stub.toml"
    stub_toml.write_text(stub_config_text(cfg, leader_port, follower_port, args.speedup))
    tlog = out / "demo.tlog"
    m = replace(
        cfg.mavlink,
        leader=f"udpin:127.0.0.1:{leader_port}",
        follower=f"udpin:127.0.0.1:{follower_port}",
        takeover=True,
        record=str(tlog),
        duration=horizon,
        hold_after_arrival=cfg.mavlink.hold_after_arrival
        if cfg.mavlink.hold_after_arrival is not None
        else 10.0,
    )
    svc_cfg = replace(cfg, mavlink=m)
    wall_limit = horizon / args.speedup + 30.0
    started = time.monotonic()
    log = open(out / "stub.log", "w")  # noqa: SIM115 - closed below
    stub = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sitl_stub",
            "--config",
            str(stub_toml),
            "--speedup",
            str(args.speedup),
            "--duration",
            str(horizon + 30.0),
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    try:
        service = Service(
            svc_cfg,
            status=None if args.json else sys.stderr,
            trace=True,
            expected_time_rate=args.speedup,
        )

        async def bounded():
            try:
                return await asyncio.wait_for(service.run(), wall_limit)
            except TimeoutError:
                return None

        report = asyncio.run(bounded())
    finally:
        _stop_process(stub)
        log.close()
    wall = time.monotonic() - started
    if report is None:
        print(f"companion demo: no result within {wall_limit:.0f} s wall", file=sys.stderr)
        return EXIT_ERROR
    summary = dict(
        report.summary,
        wall_time_s=wall,
        speedup=args.speedup,
        tlog=str(tlog),
        events=str(tlog.with_suffix(".events.jsonl")),
        out=str(out),
    )
    files = _demo_figures(out, service)
    summary["figures"] = [str(p) for p in files]
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    _print_summary(
        summary,
        args.json,
        result_line(summary) + f"; {wall:.1f} s wall at "
        f"{args.speedup:g}x; tlog {tlog}; {len(files)} figures in {out}",
    )
    if report.exit_code != EXIT_OK:
        return report.exit_code
    return EXIT_OK if summary.get("reached") else EXIT_ERROR


def _demo_figures(out: Path, service) -> list[Path]:
    eng = service.core.engaged
    if eng is None or not service.trace:
        return []
    from .report import write_service_figures

    return write_service_figures(out, eng.plan, eng.frame, service.trace, "demo")
