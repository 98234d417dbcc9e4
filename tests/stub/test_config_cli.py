"""Stub configuration and the command line: exit codes 0 / 2 / 1, one-line diagnostics."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from stub_helpers import free_udp_port

from sitl_stub.config import ConfigError, load_config, parse_config

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "configs" / "stub" / "two_vehicles.toml"
INTERFACES_EXAMPLE = """
speedup = 1.0
position_rate_hz = 20
[[vehicle]]
sysid = 1
role = "leader"
connection = "udpout:127.0.0.1:14550"
lat = -35.3632621
lon = 149.1652374
alt = 100.0
course_deg = 90.0
speed = 12.0
mode = "AUTO"
[[vehicle]]
sysid = 2
role = "follower"
connection = "udpout:127.0.0.1:14550"
flavour = "arducopter"
model = "fixed_wing"
mode = "GUIDED"
min_turn_radius = 25.0
stall_speed = 8.0
max_speed = 30.0
[wind]
north = 1.0
east = 2.0
"""


def run_cli(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sitl_stub", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def test_interfaces_md_example_parses(tmp_path):
    f = tmp_path / "stub.toml"
    f.write_text(INTERFACES_EXAMPLE)
    cfg = load_config(f)
    assert [v.sysid for v in cfg.vehicles] == [1, 2]
    assert cfg.vehicles[1].flavour == "arducopter" and cfg.vehicles[1].min_turn_radius == 25.0
    assert (cfg.wind_north, cfg.wind_east) == (1.0, 2.0)
    assert load_config(EXAMPLE).vehicles[0].role == "leader"


@pytest.mark.parametrize("raw,key", [
    ({"vehicle": [{"sysid": 1}], "spedup": 2}, "spedup"),
    ({"vehicle": [{"sysid": 1, "flavor": "arduplane"}]}, "vehicle[0].flavor"),
    ({"vehicle": [{"sysid": 1, "flavour": "px4"}]}, "vehicle[0].flavour"),
    ({"vehicle": [{"sysid": 1, "connection": "udp:1.2.3.4"}]}, "vehicle[0].connection"),
    ({"vehicle": [{"sysid": 1, "mode": "ACRO"}]}, "vehicle[0].mode"),
    ({"vehicle": [{"sysid": 1, "stall_speed": 30, "max_speed": 20}]}, "vehicle[0].stall_speed"),
    ({"vehicle": [{"sysid": 1}, {"sysid": 1}]}, "vehicle[1].sysid"),
    ({"vehicle": [{"sysid": 1, "turns": [{"time": 5, "angle": 3}]}]}, "vehicle[0].turns[0].angle"),
    ({"vehicle": [{"sysid": 1}], "speedup": 0}, "speedup"),
    ({"vehicle": [{"sysid": 1}], "wind": {"up": 1}}, "wind.up"),
    ({}, "vehicle"),
])
def test_bad_config_names_the_key(raw, key):
    with pytest.raises(ConfigError) as err:
        parse_config(raw)
    assert err.value.key == key
    assert key in str(err.value) and "\n" not in str(err.value)


def test_cli_exit_2_on_bad_config_and_usage(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[vehicle]]\nsysid = 1\nrole = "wingman"\n')
    r = run_cli("--config", str(bad))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "vehicle[0].role" in lines[0] and "wingman" in lines[0]
    assert "leader" in lines[0]  # what is allowed
    r = run_cli("--config", str(EXAMPLE), "--speedup", "0")
    assert r.returncode == 2 and "--speedup" in r.stderr
    r = run_cli("--config", str(tmp_path / "missing.toml"))
    assert r.returncode == 2 and "--config" in r.stderr
    r = run_cli()
    assert r.returncode == 2  # argparse usage error


def test_cli_runs_for_duration_and_exits_0(tmp_path):
    port = free_udp_port()
    f = tmp_path / "one.toml"
    f.write_text(f'[[vehicle]]\nsysid = 7\nconnection = "udpout:127.0.0.1:{port}"\n')
    t0 = time.monotonic()
    r = run_cli("--config", str(f), "--speedup", "50", "--duration", "10")
    assert r.returncode == 0, r.stderr
    assert time.monotonic() - t0 < 10
    assert "real-time factor" in r.stderr


def test_cli_exit_1_when_endpoint_cannot_open(tmp_path):
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        f = tmp_path / "busy.toml"
        f.write_text(f'[[vehicle]]\nsysid = 7\nconnection = "udpin:127.0.0.1:{port}"\n')
        r = run_cli("--config", str(f), "--duration", "1")
    assert r.returncode == 1
    assert "cannot run" in r.stderr


def test_benchmark_smoke():
    """bench_stub.py --quick runs and prints its table; timings are the benchmark's business
    (issue 10: a test only bounds a hang)."""
    r = subprocess.run([sys.executable, str(ROOT / "tests" / "benchmarks" / "bench_stub.py"),
                        "--quick"], capture_output=True, text=True, timeout=180, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    for row in ("paced 20x, 2 vehicles", "unpaced, 2 vehicles, fixed_wing",
                "unpaced, 5 vehicles, fixed_wing", "unpaced, 5 vehicles, multirotor"):
        assert row in r.stdout, r.stdout
    assert "CPUs" in r.stdout and "RTF" in r.stdout


def test_readme_reference_is_generated():
    """sitl_stub/README.md's reference is exactly what the validator's KEYS generate."""
    from sitl_stub.config import reference_markdown

    text = (ROOT / "sitl_stub" / "README.md").read_text()
    start, end = "<!-- config-reference:start -->\n", "<!-- config-reference:end -->"
    section = text[text.index(start) + len(start):text.index(end)]
    assert section == reference_markdown(), "regenerate it: python -m sitl_stub.config"


def test_every_key_is_a_config_field_and_back():
    """One place for every key: KEYS names exactly the fields the frozen values carry."""
    from dataclasses import fields

    from sitl_stub.config import KEYS, StubConfig, VehicleConfig

    vehicle_keys = {k.name for k in KEYS if k.section == "vehicle"}
    assert vehicle_keys == {f.name for f in fields(VehicleConfig)}
    top = {k.name for k in KEYS if not k.section} | {f"wind_{k.name}" for k in KEYS
                                                       if k.section == "wind"}
    assert top == {f.name for f in fields(StubConfig)} - {"vehicles"}
    defaults = VehicleConfig(sysid=1)
    for k in KEYS:
        if k.section == "vehicle" and k.name not in ("sysid", "connection"):
            assert getattr(defaults, k.name) == k.default, k.name
    assert str(defaults.connection) == next(k.default for k in KEYS if k.name == "connection")
