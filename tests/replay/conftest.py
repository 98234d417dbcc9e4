"""Fixtures for the replay tests: small hand-built tlogs and one `companion demo` flight."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as m

T0_US = 1_800_000_000_000_000
TS = struct.Struct(">Q")


def gpi(mav: m.MAVLink, tb_ms: int, lat: float = -35.3632621, lon: float = 149.1652374,
        hdg: int = 9000) -> bytes:
    msg = m.MAVLink_global_position_int_message(
        tb_ms, int(lat * 1e7), int(lon * 1e7), 100000, 100000, 0, 1200, 0, hdg)
    return bytes(msg.pack(mav))


def heartbeat(mav: m.MAVLink, custom_mode: int = 10) -> bytes:
    return bytes(m.MAVLink_heartbeat_message(1, 3, 217, custom_mode, 4, 3).pack(mav))


def attitude(mav: m.MAVLink, tb_ms: int) -> bytes:
    return bytes(m.MAVLink_attitude_message(tb_ms, 0.1, 0.0, 1.5, 0, 0, 0).pack(mav))


def build_records(n_ticks: int = 50, sysids: tuple[int, ...] = (1, 2),
                  guided: tuple[int, ...] = (2,)) -> list[tuple[int, bytes]]:
    """(timestamp us, frame): per tick and vehicle one GLOBAL_POSITION_INT and one ATTITUDE;
    a HEARTBEAT (GUIDED = 15 for the sysids in `guided`) every 10 ticks."""
    mavs = {s: m.MAVLink(None, srcSystem=s, srcComponent=1) for s in sysids}
    out = []
    for k in range(n_ticks):
        ts = T0_US + k * 50_000
        for j, s in enumerate(sysids):
            mav = mavs[s]
            t = ts + 10 * j
            if k % 10 == 0:
                out.append((t, heartbeat(mav, 15 if s in guided else 10)))
            out.append((t + 1, gpi(mav, k * 50, lon=149.1652374 + 1e-5 * k + 1e-3 * s)))
            out.append((t + 2, attitude(mav, k * 50)))
            mav.seq = (mav.seq + 1) % 256
    return out


def write_tlog(path: Path, records: list[tuple[int, bytes]]) -> Path:
    with open(path, "wb") as f:
        for ts, frame in records:
            f.write(TS.pack(ts) + frame)
    return path


def run_replay(capsys, *argv: str) -> tuple[int, dict | None, str]:
    """`companion replay ... --json` in-process: (exit code, JSON or None, stderr)."""
    from companion.cli import main

    rc = main(["replay", *argv, "--json"])
    cap = capsys.readouterr()
    out = cap.out.strip()
    return rc, (json.loads(out) if out else None), cap.err


@pytest.fixture(scope="session")
def demo_flight(tmp_path_factory) -> dict:
    """One `companion demo` run (Case 2 against the stub at 20x): its tlog, events, summary."""
    out = tmp_path_factory.mktemp("demo")
    proc = subprocess.run(
        [sys.executable, "-m", "companion", "demo", "--speedup", "20", "--out", str(out),
         "--json"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads(proc.stdout)
    return {"tlog": out / "demo.tlog", "events": out / "demo.events.jsonl", "summary": summary,
            "dir": out}
