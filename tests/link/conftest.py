"""Shared helpers: free ports and a pymavlink 'fake vehicle' polled from asyncio."""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink import mavutil


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    try:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
    finally:
        s.close()


class FakeVehicle:
    """A pymavlink connection acting as an autopilot; never blocks the event loop."""

    def __init__(self, device: str, sysid: int = 1, compid: int = 1) -> None:
        self.conn: Any = mavutil.mavlink_connection(
            device, source_system=sysid, source_component=compid
        )
        # speak MAVLink 2 like ArduPilot does
        self.conn.WIRE_PROTOCOL_VERSION = "2.0"
        from pymavlink.dialects.v20 import ardupilotmega as m2

        mav = m2.MAVLink(self.conn, srcSystem=sysid, srcComponent=compid)
        mav.robust_parsing = True
        self.conn.mav = mav
        self.mav = mav

    async def recv(self, type: str | list[str] | None = None, timeout: float = 2.0) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.conn.recv_match(type=type, blocking=False)
            if m is not None:
                return m
            await asyncio.sleep(0.001)
        return None

    def close(self) -> None:
        self.conn.close()


@pytest.fixture
def udp_port() -> int:
    return free_port()


@pytest.fixture
def vehicles() -> Iterator[list[FakeVehicle]]:
    made: list[FakeVehicle] = []
    yield made
    for v in made:
        v.close()
