"""MAVLink 2 signing for a stub vehicle, as ArduPilot does it once a key is set
(libraries/GCS_MAVLink/GCS_Signing.cpp): outgoing frames signed; incoming unsigned frames
rejected except RADIO_STATUS when signing is required. Keys: 64 hex digits or
`passphrase:WORDS` (SHA-256 of the words, MAVProxy's `signing setup`)."""

from __future__ import annotations

import hashlib
import struct
import time
import types
from collections.abc import Callable
from typing import Any

SIGNING_EPOCH = 1420070400  # 2015-01-01, MAVLink's signing epoch
RADIO_STATUS = 109


def key_bytes(text: str) -> bytes:
    s = text.strip()
    if s.startswith("passphrase:"):
        return hashlib.sha256(s[len("passphrase:"):].encode("utf-8")).digest()
    key = bytes.fromhex(s)
    if len(key) != 32:
        raise ValueError("32 bytes expected")
    return key


def start_timestamp(unix_s: float) -> int:
    """As companion.link.signing.start_timestamp: 0 for a clock before 2015 (a board
    without a real-time clock), so that signed sends never raise."""
    return max(int((unix_s - SIGNING_EPOCH) * 100_000), 0)


def configure(mav: Any, key: bytes, require: bool,
              wall_clock: Callable[[], float] = time.time) -> None:
    sig = mav.signing
    sig.secret_key = bytearray(key)
    mav.check_signature = types.MethodType(check_signature, mav)
    sig.sign_outgoing = True
    sig.timestamp = start_timestamp(wall_clock())
    sig.allow_unsigned_callback = (
        (lambda _m, msg_id: msg_id == RADIO_STATUS) if require else (lambda _m, msg_id: True)
    )


def check_signature(mav: Any, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """pymavlink's check with its steps in the safe order: the signature first, then the
    stream's timestamp. pymavlink 2.4.50 records a frame's timestamp before checking its
    signature, so one forged frame with a future timestamp would block a genuine stream as
    "old"; the MAVLink C library (mavlink_signature_check) checks first, as done here."""
    sig = mav.signing
    h = hashlib.sha256()
    h.update(sig.secret_key)
    h.update(msgbuf[:-6])
    if h.digest()[:6] != bytes(msgbuf[-6:]):
        return False
    tlow, thigh = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
    timestamp = tlow + (thigh << 32)
    stream = (msgbuf[-13], src_system, src_component)
    last = sig.stream_timestamps.get(stream)
    if last is not None and timestamp <= last:
        return False  # a replay
    if last is None and timestamp + 6000 * 1000 < sig.timestamp:
        return False  # a new stream more than a minute old
    sig.stream_timestamps[stream] = timestamp
    sig.timestamp = max(sig.timestamp, timestamp)
    return True
