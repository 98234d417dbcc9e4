"""One test-vector suite for both copies of the MAVLink 2 signature check.

`companion/link/signing.py` and `sitl_stub/signing.py` hold the same `check_signature` (the
stub must not import companion, so the copy stays); every vector here runs against both, so
the copies cannot drift. Each vector: frames a sender puts on the wire (signed by pymavlink
itself, with a chosen key, link id and timestamp, or damaged after signing) and whether the
receiver -- a pymavlink parser configured by the implementation under test, signing required
or not -- accepts each one. What the vectors encode is the MAVLink signing spec
(mavlink.io/en/guide/message_signing.html) and the C library's `mavlink_signature_check`
order: signature first, then the stream's timestamp.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as m

import companion.link.signing as companion_signing
import sitl_stub.signing as stub_signing

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
RX_TIMESTAMP = 10**12  # the receiver's clock (10 us units since 2015-01-01)
MINUTE = 6000 * 1000  # 60 s in 10 us units: how old a new stream may start


def _configure_companion(mav: Any, key: bytes, require: bool) -> None:
    companion_signing.configure(mav, key, require=require)


def _configure_stub(mav: Any, key: bytes, require: bool) -> None:
    stub_signing.configure(mav, key, require)


IMPLEMENTATIONS = {"companion": _configure_companion, "sitl_stub": _configure_stub}


@dataclass(frozen=True)
class Sent:
    """One frame on the wire: a HEARTBEAT signed with `key` (None: unsigned)."""

    key: bytes | None = KEY
    timestamp: int = RX_TIMESTAMP
    link_id: int = 0
    sysid: int = 1
    damage: Callable[[bytes], bytes] | None = None  # applied after signing
    msg: str = "heartbeat"

    def frame(self) -> bytes:
        mav = m.MAVLink(None, srcSystem=self.sysid, srcComponent=1)
        if self.key is not None:
            mav.signing.secret_key = bytearray(self.key)
            mav.signing.sign_outgoing = True
            mav.signing.link_id = self.link_id
            mav.signing.timestamp = self.timestamp
        if self.msg == "radio_status":
            out = m.MAVLink_radio_status_message(200, 180, 90, 10, 12, 0, 0)
        else:
            out = m.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
        data = bytes(out.pack(mav))
        return data if self.damage is None else self.damage(data)


def _flip_link_id(frame: bytes) -> bytes:
    b = bytearray(frame)
    b[-13] ^= 1  # the link id is signed data: changing it breaks the signature
    return bytes(b)


def _flip_signature(frame: bytes) -> bytes:
    b = bytearray(frame)
    b[-1] ^= 0x80
    return bytes(b)


def _cut_signature(frame: bytes) -> bytes:
    return frame[:-3]  # the signed flag promises 13 bytes; 10 arrive


# (name, require signing, frames sent in order, accepted?)
VECTORS: list[tuple[str, bool, list[Sent], list[bool]]] = [
    ("good signature", True, [Sent()], [True]),
    ("a stream of good signatures", True,
     [Sent(timestamp=RX_TIMESTAMP + k) for k in range(3)], [True, True, True]),
    ("wrong key", True, [Sent(key=OTHER_KEY)], [False]),
    ("signature bytes damaged", True, [Sent(damage=_flip_signature)], [False]),
    ("link id changed after signing", True, [Sent(damage=_flip_link_id)], [False]),
    ("another link id is another stream", True,
     [Sent(timestamp=RX_TIMESTAMP + 5), Sent(link_id=1, timestamp=RX_TIMESTAMP + 1)],
     [True, True]),
    ("replayed frame", True, [Sent(), Sent()], [True, False]),
    ("older timestamp on the same stream", True,
     [Sent(timestamp=RX_TIMESTAMP + 10), Sent(timestamp=RX_TIMESTAMP + 9)], [True, False]),
    ("new stream more than a minute old", True,
     [Sent(timestamp=RX_TIMESTAMP - MINUTE - 1)], [False]),
    ("new stream less than a minute old", True,
     [Sent(timestamp=RX_TIMESTAMP - MINUTE + 1)], [True]),
    ("a forged future timestamp does not block the genuine stream", True,
     [Sent(key=OTHER_KEY, timestamp=RX_TIMESTAMP + 10**9), Sent(timestamp=RX_TIMESTAMP + 1)],
     [False, True]),
    ("truncated signature", True, [Sent(damage=_cut_signature)], [False]),
    ("unsigned, signing required", True, [Sent(key=None)], [False]),
    ("unsigned RADIO_STATUS, signing required", True,
     [Sent(key=None, msg="radio_status")], [True]),
    ("unsigned, signing not required", False, [Sent(key=None)], [True]),
    ("good signature, signing not required", False, [Sent()], [True]),
]


def _accepted(rx: Any, frame: bytes) -> bool:
    """Did the receiver's parser deliver the frame as a message? pymavlink raises MAVError
    ("Invalid signature") for a frame it drops; a damaged frame is BAD_DATA or nothing."""
    try:
        msgs = rx.parse_buffer(frame) or []
    except m.MAVError:
        return False
    return any(msg.get_type() != "BAD_DATA" for msg in msgs)


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
@pytest.mark.parametrize(("name", "require", "sent", "expected"), VECTORS,
                         ids=[v[0] for v in VECTORS])
def test_vector(impl: str, name: str, require: bool, sent: list[Sent],
                expected: list[bool]) -> None:
    rx = m.MAVLink(None, srcSystem=255, srcComponent=190)
    IMPLEMENTATIONS[impl](rx, KEY, require)
    rx.signing.timestamp = RX_TIMESTAMP  # not the wall clock: the vectors are fixed
    got = [_accepted(rx, s.frame()) for s in sent]
    assert got == expected, name


@pytest.mark.parametrize("impl", [companion_signing, stub_signing], ids=IMPLEMENTATIONS)
def test_check_signature_rejects_a_short_buffer(impl: Any) -> None:
    """Called directly (as pymavlink does) with a frame whose signature is cut short."""
    rx = m.MAVLink(None)
    rx.signing.secret_key = bytearray(KEY)
    rx.signing.timestamp = RX_TIMESTAMP
    frame = Sent().frame()
    assert impl.check_signature(rx, bytearray(frame), 1, 1)
    rx.signing.stream_timestamps.clear()
    assert not impl.check_signature(rx, bytearray(_cut_signature(frame)), 1, 1)


def test_the_copies_are_the_same_check() -> None:
    """The two check_signature (and start_timestamp) bodies are word for word the same
    (docstrings aside)."""
    import ast
    import inspect

    def body(fn: Any) -> str:
        tree = ast.parse(inspect.getsource(fn))
        f = tree.body[0]
        assert isinstance(f, ast.FunctionDef)
        stmts = f.body[1:] if isinstance(f.body[0], ast.Expr) else f.body
        return "\n".join(ast.unparse(s) for s in stmts)

    assert body(companion_signing.check_signature) == body(stub_signing.check_signature)
    assert body(companion_signing.start_timestamp) == body(stub_signing.start_timestamp)


@pytest.mark.parametrize("impl", [companion_signing, stub_signing], ids=IMPLEMENTATIONS)
def test_a_board_without_a_clock_signs_from_zero_and_adopts_its_peers_time(impl: Any) -> None:
    """A Raspberry Pi without a real-time clock boots in 1970, before the signing epoch: the
    link starts at timestamp 0 instead of raising on its first signed send, and the first
    verified frame from a peer with the time moves its clock up (mavlink.io, message
    signing, timestamp handling)."""
    assert impl.start_timestamp(0.0) == 0
    assert impl.start_timestamp(impl.SIGNING_EPOCH + 1.0) == 100_000
    boot_1970 = m.MAVLink(None, srcSystem=2, srcComponent=191)
    if impl is companion_signing:
        impl.configure(boot_1970, KEY, require=True, wall_clock=lambda: 86_400.0)
    else:
        impl.configure(boot_1970, KEY, True, wall_clock=lambda: 86_400.0)
    assert boot_1970.signing.timestamp == 0
    frame = m.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(boot_1970)  # did not raise
    peer = m.MAVLink(None, srcSystem=1, srcComponent=1)
    _configure_companion(peer, KEY, True)
    peer.signing.timestamp = 0  # a peer as young: a new stream at 0 is not a minute old
    assert _accepted(peer, frame)
    assert _accepted(boot_1970, Sent(timestamp=RX_TIMESTAMP).frame())
    assert boot_1970.signing.timestamp >= RX_TIMESTAMP
