"""`companion run` and `companion demo`: argument handling around service.Service."""

from __future__ import annotations

import asyncio
import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from companion.config import Config, ConfigError, load

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_INFEASIBLE = 0, 1, 2, 3

# ArduPilot SITL's default home (CMAC, Canberra), what `sim_vehicle.py` starts at.
DEMO_HOME = (-35.3632621, 149.1652374, 584.0)
REPO = Path(__file__).resolve().parents[2]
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
    if s.get("error") and "state" not in s:  # failed before the engagement existed
        return f"ERROR: {s['error']}"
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


def formation_result_lines(s: dict) -> str:
    """One line per follower, then one for the formation (companion run/demo, [[followers]])."""

    def f(v, fmt=".3f"):
        return "-" if v is None else format(v, fmt)

    form = s.get("formation") or {}
    if form.get("refusal"):
        return f"REFUSED: {form['refusal']}"
    if not form and s.get("error"):  # failed before the formation existed (links not open)
        return f"ERROR: {s['error']}"
    lines = []
    for fs in s.get("followers", []):
        lines.append(f"follower {fs['sysid']}: " + result_line(dict(fs, model="mavlink")))
    sep = (form.get("min_separation") or {}).get("measured") or {}
    pair = sep.get("pair")
    lines.append(
        f"formation: {form.get('reached', 0)} of {form.get('followers')} followers in their "
        f"slots; arrival spread {f(form.get('arrival_spread_s'))} s; minimum separation "
        f"{f(sep.get('distance'), '.2f')} m"
        + (f" ({pair[0]} / {pair[1]} at t = {f(sep.get('time'), '.2f')} s)" if pair else "")
        + f" (min_separation {f((form.get('min_separation') or {}).get('limit'), 'g')} m)"
        + (f"; aborted: {form['aborted']}" if form.get("aborted") else "")
    )
    return "\n".join(lines)


def _service_for(cfg: Config):
    """The one-follower Service, or the formation's with [[followers]]."""
    from companion.service.runner import FleetService, Service

    return FleetService if cfg.followers else Service


# ------------------------------------------------------------------------------- run


def cmd_run(args) -> int:
    cfg = _apply_engagement_time(load(args.config), args.engagement_time)
    if cfg.followers and args.engagement_time is not None:
        cfg = replace(cfg, formation=replace(cfg.formation, engagement_time=args.engagement_time))
    if cfg.mavlink.record:
        Path(cfg.mavlink.record).parent.mkdir(parents=True, exist_ok=True)
    service = _service_for(cfg)(cfg, status=sys.stderr)
    report = asyncio.run(service.run())
    line = formation_result_lines if cfg.followers else result_line
    _print_summary(report.summary, args.json, line(report.summary))
    return report.exit_code


# ------------------------------------------------------------------------------ demo


EPHEMERAL_RANGE_FILE = Path("/proc/sys/net/ipv4/ip_local_port_range")
_PORT_PICKER = random.Random()  # its own generator: a test's random.seed() must not repeat ports


def _below_ephemeral_range() -> range | None:
    """Ports the kernel never hands to a socket bound to port 0: the 16,384 below its
    ephemeral range (Linux: 32768-60999 by default, so 16384-32767), above the MAVLink
    ports people use by hand (14550, 5760). None off Linux or with a range too low."""
    try:
        low = int(EPHEMERAL_RANGE_FILE.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    start = max(low - 16384, 15000)
    return range(start, low) if low - start >= 1024 else None


def free_udp_ports(n: int) -> list[int]:
    """n distinct loopback UDP ports that are free now, for the links the service will bind.

    They come from below the kernel's ephemeral range: the stub vehicles, fault proxies and
    other clients bind port 0, and the kernel may give one of them a port just released here
    before the service has bound it (the service then fails: EADDRINUSE). Off Linux: ports
    the kernel picked (bound to port 0, released)."""
    pool = _below_ephemeral_range()
    socks: list[socket.socket] = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            for _try in range(100 if pool is not None else 0):
                try:
                    s.bind(("127.0.0.1", _PORT_PICKER.choice(pool)))
                    break
                except OSError:
                    continue
            else:
                s.bind(("127.0.0.1", 0))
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
    m = cfg.mavlink
    follower = _StubFollower(m.follower_sysid, follower_port, m.output, cfg.scenario.follower,
                             None)
    return _stub_text(cfg, leader_port, (follower,), speedup, home, header="",
                      physics_rate_hz=None, leader_model="fixed_wing")


FORMATION_PHYSICS_HZ = 100.0  # sitl_stub's default physics_rate_hz


def formation_stub_config_text(
    cfg: Config,
    leader_port: int,
    follower_ports: dict[int, int],
    speedup: float,
    home: tuple[float, float, float] = DEMO_HOME,
) -> str:
    """The stub's TOML for a formation: the leader at (x_l0, y_l0) of the formation frame,
    each follower at its (x0, y0) of the same frame (the first at home), flying its initial
    heading and speed in AUTO; ArduPlane's face for the arduplane profile, ArduCopter's (on
    the fixed-wing model, said explicitly) for velocity."""
    followers = tuple(
        _StubFollower(fc.sysid, follower_ports[fc.sysid], fc.output, fc.limits,
                      (0.0 if fc.x0 is None else fc.x0, 0.0 if fc.y0 is None else fc.y0))
        for fc in cfg.followers
    )
    # The stub's own physics rate (100 Hz, as for one follower): at 50 Hz the arrival error
    # of the velocity followers grows several-fold (measured: e_t up to 0.9 %). The leader
    # keeps the stub's default model, as the formation tests and figures were measured.
    return _stub_text(cfg, leader_port, followers, speedup, home, header=" (a formation)",
                      physics_rate_hz=FORMATION_PHYSICS_HZ, leader_model=None)


@dataclass(frozen=True)
class _StubFollower:
    """One follower of a stub config; `at` is (x0, y0) in the engagement frame, None: home."""

    sysid: int
    port: int
    output: str
    limits: Any  # guidance.scenario.FollowerLimits
    at: tuple[float, float] | None


def _stub_text(cfg: Config, leader_port: int, followers: tuple[_StubFollower, ...],
               speedup: float, home: tuple[float, float, float], *, header: str,
               physics_rate_hz: float | None, leader_model: str | None) -> str:
    """The one writer behind stub_config_text and formation_stub_config_text."""
    from companion.geo import LocalFrame
    from companion.guidance.frame import EngagementFrame

    s, m = cfg.scenario, cfg.mavlink
    frame = EngagementFrame(0.0, 0.0, math.radians(s.leader_course_deg))
    local = LocalFrame(home[0], home[1], home[2])
    n, e = frame.to_local(s.leader_x0, s.leader_y0)
    lat, lon, _ = local.from_ned(n, e, 0.0)
    physics = "" if physics_rate_hz is None else f"physics_rate_hz = {physics_rate_hz!r}\n"
    model = "" if leader_model is None else f'model = "{leader_model}"\n'
    text = f"""# written by companion demo{header}
speedup = {speedup!r}
position_rate_hz = {m.rate_hz!r}
{physics}
[[vehicle]]
sysid = {m.leader_sysid}
role = "leader"
connection = "udpout:127.0.0.1:{leader_port}"
{model}lat = {float(lat)!r}
lon = {float(lon)!r}
alt = 100.0
course_deg = {s.leader_course_deg!r}
speed = {s.leader_speed!r}
accel = {s.leader_accel!r}
mode = "AUTO"
"""
    for fv in followers:
        lim = fv.limits
        if fv.at is None:
            lat, lon = home[0], home[1]
        else:
            lat, lon, _ = local.from_ned(*frame.to_local(*fv.at), 0.0)
        heading = lim.initial_heading_deg if lim.initial_heading_deg is not None else (
            s.leader_course_deg)
        speed = lim.initial_speed if lim.initial_speed is not None else s.leader_speed
        flavour = "arduplane" if fv.output == "arduplane" else "arducopter"
        # follower.model flies the same airframe as `simulate --model kinematic`; the stub's
        # AIRSPEED_MIN floor is 0.5 m/s, which a multirotor (flown by velocity) never uses.
        stall = lim.stall_speed if lim.model == "fixed_wing" else max(lim.stall_speed, 0.5)
        text += f"""
[[vehicle]]
sysid = {fv.sysid}
role = "follower"
connection = "udpout:127.0.0.1:{fv.port}"
flavour = "{flavour}"
model = "{lim.model}"
lat = {float(lat)!r}
lon = {float(lon)!r}
alt = 100.0
course_deg = {heading % 360.0!r}
speed = {speed!r}
mode = "AUTO"
min_turn_radius = {lim.min_turn_radius!r}
stall_speed = {stall!r}
max_speed = {lim.max_speed!r}
"""
    return text + f"""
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
    path = Path(args.config) if args.config else DEFAULT_DEMO_CONFIG
    if not path.exists():
        raise ConfigError("CONFIG", str(path), "an existing companion config")
    if not (1.0 <= args.speedup <= 200.0):
        raise ConfigError("--speedup", args.speedup, ">= 1 and <= 200")
    cfg = load(path)
    Service = _service_for(cfg)  # noqa: N806 - a class
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_f = cfg.formation.engagement_time if cfg.followers else cfg.scenario.engagement_time
    horizon = (t_f if isinstance(t_f, float) else 100.0) * 1.5 + 60.0  # telemetry seconds
    stub_toml = out / "stub.toml"
    cfg, leader_port, follower_port = _write_demo_stub(cfg, stub_toml, args.speedup)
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
        [sys.executable, "-m", "sitl_stub", "--config", str(stub_toml),
         "--speedup", str(args.speedup), "--duration", str(horizon + 30.0)],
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
    files = _formation_figures(out, service) if cfg.followers else _demo_figures(out, service)
    summary["figures"] = [str(p) for p in files]
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    lines = formation_result_lines(summary) if cfg.followers else result_line(summary)
    _print_summary(
        summary,
        args.json,
        lines + f"; {wall:.1f} s wall at "
        f"{args.speedup:g}x; tlog {tlog}; {len(files)} figures in {out}",
    )
    if report.exit_code != EXIT_OK:
        return report.exit_code
    if cfg.followers:
        form = summary.get("formation") or {}
        return EXIT_OK if form.get("reached") == len(cfg.followers) else EXIT_ERROR
    return EXIT_OK if summary.get("reached") else EXIT_ERROR


def _write_demo_stub(cfg: Config, stub_toml: Path, speedup: float) -> tuple[Config, int, int]:
    """Free loopback ports for the demo and the stub's TOML on them: the config (each
    follower of a formation on its own port, as each would be on its own radio), the leader's
    port and the (first) follower's."""
    ports = free_udp_ports(1 + max(1, len(cfg.followers)))
    leader_port, follower_port = ports[0], ports[1]
    if cfg.followers:
        by_sysid = {fc.sysid: p for fc, p in zip(cfg.followers, ports[1:], strict=True)}
        cfg = replace(cfg, followers=tuple(
            replace(fc, connection=f"udpin:127.0.0.1:{by_sysid[fc.sysid]}")
            for fc in cfg.followers
        ))
        stub_toml.write_text(formation_stub_config_text(cfg, leader_port, by_sysid, speedup))
    else:
        stub_toml.write_text(stub_config_text(cfg, leader_port, follower_port, speedup))
    return cfg, leader_port, follower_port


def _demo_figures(out: Path, service) -> list[Path]:
    eng = service.core.engaged
    if eng is None or not service.trace:
        return []
    from companion.figures.report import write_service_figures

    return write_service_figures(out, eng.plan, eng.frame, service.trace, "demo")


def _formation_figures(out: Path, service) -> list[Path]:
    """Each follower's figures (as for one follower, prefixed by its sysid), and the
    formation's: every track in the local frame, and the closest pair's distance over time
    against min_separation."""
    from companion.figures.report import write_service_figures

    files: list[Path] = []
    for sysid, rows in service.traces.items():
        eng = service.fleet.followers[sysid].core.engaged
        if eng is not None and rows:
            files += write_service_figures(out, eng.plan, eng.frame, rows, f"demo-f{sysid}")
    sep = service.fleet.separation_trace
    if not sep or not any(service.traces.values()):
        return files
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 5))
    leader_done = False
    for sysid, rows in service.traces.items():
        if not rows:
            continue
        ax1.plot([r.follower_east for r in rows], [r.follower_north for r in rows],
                 label=f"follower {sysid}")
        if not leader_done:
            leader_done = True
            ax1.plot([r.leader_east for r in rows], [r.leader_north for r in rows], "k--",
                     label="leader (estimate)")
    ax1.set_xlabel("east (m)")
    ax1.set_ylabel("north (m)")
    ax1.set_aspect("equal", adjustable="datalim")
    ax1.legend(fontsize=8)
    ax1.set_title("formation tracks (local frame)")
    t0 = service.fleet.release_time or sep[0][0]
    ax2.plot([t - t0 for t, _ in sep], [d for _, d in sep], label="closest pair")
    d_min = service.cfg.formation.min_separation
    ax2.axhline(d_min, color="r", ls="--", label=f"min_separation {d_min:g} m")
    ax2.axhline(service.cfg.formation.abort_distance, color="r", ls=":",
                label="separation_abort")
    ax2.set_xlabel("time since release (s)")
    ax2.set_ylabel("distance (m)")
    ax2.legend(fontsize=8)
    ax2.set_title("separation of the closest pair")
    path = out / "demo-formation.png"
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return files + [path]
