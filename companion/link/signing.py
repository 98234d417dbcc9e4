"""MAVLink 2 message signing (https://mavlink.io/en/guide/message_signing.html).

A 32-byte secret key; every outgoing frame carries a 13-byte signature (link id, 48-bit
timestamp in 10 us units since 2015-01-01, SHA-256 based). With `require`, frames that are
unsigned or signed with another key are dropped by the parser and counted, as ArduPilot does
once a key is set (it then accepts unsigned frames only for RADIO_STATUS).
"""

from __future__ import annotations

import hashlib
import struct
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

SIGNING_EPOCH = 1420070400  # 2015-01-01T00:00:00Z, the MAVLink signing epoch
RADIO_STATUS = 109


def parse_key(text: str) -> bytes:
    """A key given as 64 hex digits, as a file holding 32 raw bytes or 64 hex digits, or as
    `passphrase:WORDS` (SHA-256 of the passphrase, what MAVProxy's `signing setup` does)."""
    s = text.strip()
    if s.startswith("passphrase:"):
        return hashlib.sha256(s[len("passphrase:") :].encode("utf-8")).digest()
    if len(s) == 64:
        try:
            return bytes.fromhex(s)
        except ValueError:
            pass
    path = Path(s).expanduser()
    if path.is_file():
        raw = path.read_bytes()
        if len(raw) == 32:
            return raw
        try:
            key = bytes.fromhex(raw.decode("ascii").strip())
        except (UnicodeDecodeError, ValueError):
            key = b""
        if len(key) == 32:
            return key
        raise ValueError(f"signing key file {path}: 32 raw bytes or 64 hex digits expected")
    raise ValueError("signing key: 64 hex digits, a key file, or passphrase:WORDS expected")


def start_timestamp(unix_s: float) -> int:
    """The signing timestamp (10 us units since 2015-01-01) a link starts from at
    `unix_s`; 0 for a clock before 2015."""
    return max(int((unix_s - SIGNING_EPOCH) * 100_000), 0)


def configure(
    mav: Any,
    key: bytes,
    *,
    require: bool,
    link_id: int = 0,
    wall_clock: Callable[[], float] = time.time,
) -> None:
    """Sign everything `mav` sends; with `require`, reject unsigned and badly signed frames."""
    sig = mav.signing
    sig.secret_key = bytearray(key)
    mav.check_signature = types.MethodType(check_signature, mav)
    sig.sign_outgoing = True
    sig.link_id = link_id & 0xFF
    # A companion computer without a real-time clock (a Raspberry Pi before NTP) boots in
    # 1970: a negative timestamp would make every signed send raise. Start at 0 then; the
    # first verified frame moves it up (the spec's 'greater of the clock and the stored
    # timestamp', mavlink.io guide/message_signing, with nothing stored).
    sig.timestamp = start_timestamp(wall_clock())
    if require:
        sig.allow_unsigned_callback = lambda _mav, msg_id: msg_id == RADIO_STATUS
    else:
        sig.allow_unsigned_callback = lambda _mav, msg_id: True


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


def counters(mav: Any) -> dict[str, int]:
    """Frames verified, frames with a bad signature, frames dropped (unsigned or badly signed
    while signing is required), and unsigned frames accepted (signing not required)."""
    sig = mav.signing
    return {"signed": sig.goodsig_count, "bad_signature": sig.badsig_count,
            "rejected": getattr(sig, "reject_count", 0), "unsigned_accepted": sig.unsigned_count}
