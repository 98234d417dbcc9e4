"""Helpers for the stub tests: free loopback ports, vehicle tables, and a minimal pymavlink
ground station on a raw UDP socket (no recv_match loops, bounded waits)."""

from __future__ import annotations

import collections
import math
import socket
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def vehicle(sysid: int, port: int, **kw: Any) -> dict[str, Any]:
    return {"sysid": sysid, "connection": f"udpout:127.0.0.1:{port}", **kw}


class Gcs:
    """A ground station listening on 127.0.0.1:port for stubs configured udpout to it."""

    def __init__(self, port: int | None = None, sysid: int = 255) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port or 0))
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=190)
        self.mav.robust_parsing = True
        self.peers: dict[int, tuple[str, int]] = {}  # sysid -> stub address
        # a datagram can hold several messages (the stub sends a step's telemetry together):
        # what recv() has not consumed yet waits here
        self.pending: collections.deque[mavlink.MAVLink_message] = collections.deque()

    def close(self) -> None:
        self.sock.close()

    def poll(self, timeout: float) -> list[mavlink.MAVLink_message]:
        if self.pending:
            out = list(self.pending)
            self.pending.clear()
            return out
        self.sock.settimeout(max(timeout, 1e-3))
        try:
            data, addr = self.sock.recvfrom(65536)
        except TimeoutError:
            return []
        msgs = self.mav.parse_buffer(data) or []
        out = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                continue
            self.peers.setdefault(m.get_srcSystem(), addr)
            out.append(m)
        return out

    def recv(self, mtype: str | None = None, timeout: float = 5.0,
             cond: Callable[[mavlink.MAVLink_message], bool] | None = None,
             sysid: int | None = None) -> mavlink.MAVLink_message | None:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            msgs = self.poll(left)
            for i, m in enumerate(msgs):
                if mtype is not None and m.get_type() != mtype:
                    continue
                if sysid is not None and m.get_srcSystem() != sysid:
                    continue
                if cond is None or cond(m):
                    self.pending.extend(msgs[i + 1:])  # the rest of the datagram, for later
                    return m
        return None

    def collect(self, seconds: float) -> list[mavlink.MAVLink_message]:
        deadline = time.monotonic() + seconds
        out = []
        while (left := deadline - time.monotonic()) > 0:
            out.extend(self.poll(left))
        return out

    def wait_peer(self, sysid: int, timeout: float = 5.0) -> tuple[str, int]:
        assert self.recv("HEARTBEAT", timeout, sysid=sysid) is not None, "no heartbeat"
        return self.peers[sysid]

    def send(self, msg: mavlink.MAVLink_message, sysid: int = 1) -> None:
        self.sock.sendto(msg.pack(self.mav), self.peers[sysid])
        self.mav.seq = (self.mav.seq + 1) % 256

    def send_raw(self, data: bytes, sysid: int = 1) -> None:
        self.sock.sendto(data, self.peers[sysid])

    def ack(self, command: int, timeout: float = 3.0, sysid: int = 1) -> int | None:
        m = self.recv("COMMAND_ACK", timeout, cond=lambda a: a.command == command, sysid=sysid)
        return None if m is None else m.result

    def command_long(self, sysid: int, command: int, *params: float, timeout: float = 3.0
                     ) -> int | None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(sysid, 1, command, 0, *p), sysid)
        return self.ack(command, timeout, sysid)

    def command_int(self, sysid: int, command: int, p1: float = 0, p2: float = 0,
                    p3: float = 0, p4: float = 0, x: int = 0, y: int = 0, z: float = 0,
                    frame: int = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                    timeout: float = 3.0) -> int | None:
        self.send(self.mav.command_int_encode(sysid, 1, frame, command, 0, 0, p1, p2, p3, p4,
                                              x, y, z), sysid)
        return self.ack(command, timeout, sysid)

    def set_mode(self, sysid: int, custom_mode: int) -> int | None:
        return self.command_long(sysid, mavlink.MAV_CMD_DO_SET_MODE,
                                 mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode)


def course_deg(gpi: mavlink.MAVLink_message) -> float:
    """Course over ground of a GLOBAL_POSITION_INT, degrees in [0, 360)."""
    return math.degrees(math.atan2(gpi.vy, gpi.vx)) % 360.0


def ground_speed(gpi: mavlink.MAVLink_message) -> float:
    return math.hypot(gpi.vx, gpi.vy) / 100.0


def angle_diff(a: float, b: float) -> float:
    """|a - b| in degrees on the circle."""
    return abs((a - b + 180.0) % 360.0 - 180.0)


def track(gcs: Gcs, sysid: int, until_s: float, timeout: float = 30.0
          ) -> list[mavlink.MAVLink_message]:
    """GLOBAL_POSITION_INT of `sysid` until its time_boot_ms reaches until_s (simulation time)."""
    out: list[mavlink.MAVLink_message] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for m in gcs.poll(0.2):
            if m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == sysid:
                out.append(m)
                if m.time_boot_ms >= until_s * 1000:
                    return out
    raise AssertionError(f"simulation did not reach {until_s} s")
