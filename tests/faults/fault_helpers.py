"""Helpers for the fault-proxy tests: loopback UDP peers that collect datagrams on a thread, and
GLOBAL_POSITION_INT frames numbered by time_boot_ms."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.testing.faultproxy import FaultModel, Faults, Frame, split_frames

Address = tuple[str, int]


class Peer:
    """A fake vehicle or service: a UDP socket on 127.0.0.1 and a collector thread."""

    def __init__(self, sysid: int = 1, port: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.address: Address = self.sock.getsockname()[:2]
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.received: list[tuple[float, bytes, Address]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._collect, name="fault-peer", daemon=True)
        self._thread.start()

    def _collect(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                self.received.append((time.monotonic(), data, addr[:2]))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()

    def send(self, data: bytes, addr: Address) -> float:
        t = time.monotonic()
        self.sock.sendto(data, addr)
        return t

    def gpi(self, i: int) -> bytes:
        """A GLOBAL_POSITION_INT numbered i (time_boot_ms = i)."""
        msg = self.mav.global_position_int_encode(i, -353632621, 1491652374, 100000, 50000,
                                                  100, 200, 0, 9000)
        return msg.pack(self.mav)

    def heartbeat(self) -> bytes:
        return self.mav.heartbeat_encode(mavlink.MAV_TYPE_FIXED_WING,
                                         mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4).pack(self.mav)

    def datagrams(self) -> list[tuple[float, bytes, Address]]:
        with self._lock:
            return list(self.received)

    def wait(self, count: int | None = None, *, quiet: float = 0.3, timeout: float = 5.0
             ) -> list[tuple[float, bytes, Address]]:
        """Wait until `count` datagrams arrived (then `quiet` more, for extras), or nothing new
        came for `quiet` seconds, or `timeout`; return them."""
        deadline = time.monotonic() + timeout
        last_n, last_change = -1, time.monotonic()
        while (now := time.monotonic()) < deadline:
            n = len(self.received)
            if n != last_n:
                last_n, last_change = n, now
            elif now - last_change >= quiet and (count is None or n >= count):
                break
            time.sleep(0.01)
        return self.datagrams()


def send_paced(peer: Peer, frames: Iterable[bytes], addr: Address, every: int = 20,
               pause: float = 0.002) -> list[float]:
    """Send frames with a short pause every few, so no loopback socket buffer overflows."""
    times = []
    for k, f in enumerate(frames):
        times.append(peer.send(f, addr))
        if k % every == every - 1:
            time.sleep(pause)
    return times


def decode(data: bytes) -> tuple[list[mavlink.MAVLink_message], list[mavlink.MAVLink_message]]:
    """(good messages, BAD_DATA records) of one datagram, parsed on its own."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    msgs = parser.parse_buffer(data) or []
    good = [m for m in msgs if m.get_type() != "BAD_DATA"]
    bad = [m for m in msgs if m.get_type() == "BAD_DATA"]
    return good, bad


def numbers(datagrams: Iterable[tuple[float, bytes, Address]]) -> list[int]:
    """time_boot_ms of the GLOBAL_POSITION_INT received, in arrival order."""
    out = []
    for _, data, _ in datagrams:
        good, _ = decode(data)
        out.extend(m.time_boot_ms for m in good if m.get_type() == "GLOBAL_POSITION_INT")
    return out


def replay(faults: Faults, seed: int | str, direction: str, frames: Iterable[bytes],
           matches: Callable[[Frame], bool] | None = None) -> dict[str, int]:
    """The counts the proxy must report for these frames (no cuts, no reorder timeouts)."""
    model = FaultModel(seed, direction)  # type: ignore[arg-type]
    c = dict.fromkeys(("matched", "dropped", "duplicated", "corrupted", "corrupted_bytes",
                       "forwarded", "reordered"), 0)
    held = False
    for data in frames:
        for frame in split_frames(data):
            if not faults.matches(frame):
                c["forwarded"] += 1
                held = False
                continue
            c["matched"] += 1
            d = model.decide(frame, faults)
            if d.drop:
                c["dropped"] += 1
                continue
            if d.reorder and not held:
                c["reordered"] += 1
                held = True
            else:
                held = False
            c["forwarded"] += 2 if d.duplicate else 1
            c["duplicated"] += d.duplicate
            c["corrupted"] += d.flipped > 0
            c["corrupted_bytes"] += d.flipped
    return c
