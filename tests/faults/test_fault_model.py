"""The proxy's pure parts: frame splitting, settings validation, seeded decisions."""

from __future__ import annotations

import pytest
from fault_helpers import decode
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.testing.faultproxy import (
    Cut,
    FaultModel,
    FaultProxy,
    Faults,
    Frame,
    parse_address,
    split_frames,
)


def _mav(sysid: int = 1) -> mavlink.MAVLink:
    return mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)


def _gpi(mav: mavlink.MAVLink, i: int) -> bytes:
    return mav.global_position_int_encode(i, 1, 2, 3, 4, 5, 6, 7, 8).pack(mav)


def test_split_v2_v1_signed_and_junk() -> None:
    v2 = _gpi(_mav(7), 1)
    v1mav = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    v1mav.WIRE_PROTOCOL_VERSION = "1.0"
    v1 = v1mav.heartbeat_encode(1, 3, 0, 0, 4).pack(v1mav, force_mavlink1=True)
    signed_mav = _mav(9)
    signed_mav.signing.secret_key = bytes(range(32))
    signed_mav.signing.sign_outgoing = True
    signed = _gpi(signed_mav, 2)
    data = b"\x00junk" + v2 + v1 + signed + v2[:7]
    frames = split_frames(data)
    assert [f.version for f in frames] == [0, 2, 1, 2, 0]
    assert b"".join(f.data for f in frames) == data
    assert frames[1].msgid == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    assert (frames[1].sysid, frames[2].sysid, frames[3].sysid) == (7, 3, 9)
    assert frames[2].msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT
    assert frames[3].signed and frames[3].trailer_len == 13 and not frames[1].signed
    assert frames[1].data == v2 and frames[3].data == signed


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400))
def test_split_never_loses_or_reorders_bytes(data: bytes) -> None:
    frames = split_frames(data)
    assert b"".join(f.data for f in frames) == data
    assert all(f.data for f in frames)


def test_addresses_loopback_only() -> None:
    assert parse_address("udpin:127.0.0.1:14550", allow_port_0=False) == ("127.0.0.1", 14550)
    assert parse_address("localhost:0", allow_port_0=True) == ("127.0.0.1", 0)
    for bad in ("0.0.0.0:14550", "10.0.0.1:1", "example.com:1", "127.0.0.1"):
        with pytest.raises(ValueError):
            parse_address(bad, allow_port_0=True)
    with pytest.raises(ValueError):
        FaultProxy(("127.0.0.1", 0), ("127.0.0.1", 0))
    with pytest.raises(ValueError):
        FaultProxy(target="127.0.0.1:1", max_duration_s=float("inf"))


@pytest.mark.parametrize("kw", [{"loss": 1.5}, {"delay_s": -1.0}, {"jitter_s": float("nan")},
                                {"corrupt_region": "header"}, {"msg_ids": ["NO_SUCH_MSG"]},
                                {"sysids": [300]}])
def test_faults_validation(kw: dict) -> None:
    with pytest.raises(ValueError):
        Faults(**kw)


def test_faults_normalise_names_and_windows() -> None:
    f = Faults(msg_ids=["GLOBAL_POSITION_INT", 0], sysids=1, cut_at=(2.0, 3.0))
    assert f.msg_ids == frozenset({33, 0}) and f.sysids == frozenset({1})
    assert f.cut_at == (Cut(2.0, 3.0),)
    g = Faults(cut_at=[(1, 2), Cut(5, None, msg_ids=["HEARTBEAT"])])
    assert g.cut_at[1].msg_ids == frozenset({0}) and g.cut_at[1].duration_s is None


def _decisions(seed: int, faults: Faults, n: int = 500):
    mav = _mav()
    model = FaultModel(seed, "up")
    return [model.decide(split_frames(_gpi(mav, i))[0], faults) for i in range(n)]


def test_decisions_reproducible_per_seed_and_direction() -> None:
    f = Faults(loss=0.2, duplicate=0.1, reorder=0.1, delay_s=0.1, jitter_s=0.05,
               corrupt_per_byte=0.01)
    a, b, c = _decisions(1, f), _decisions(1, f), _decisions(2, f)
    assert a == b
    assert a != c
    up, down = FaultModel(1, "up"), FaultModel(1, "down")
    frame = Frame(b"x" * 20, 0)
    assert [up.decide(frame, f) for _ in range(20)] != [down.decide(frame, f) for _ in range(20)]


def test_loss_decisions_independent_of_corruption() -> None:
    plain = _decisions(5, Faults(loss=0.3, duplicate=0.2))
    noisy = _decisions(5, Faults(loss=0.3, duplicate=0.2, corrupt_per_byte=0.05))
    assert [(d.drop, d.duplicate) for d in plain] == [(d.drop, d.duplicate) for d in noisy]


def test_rates_and_delay_bounds() -> None:
    f = Faults(loss=0.2, duplicate=0.1, reorder=0.05, delay_s=0.1, jitter_s=0.05)
    ds = _decisions(3, f, 4000)
    assert 0.17 < sum(d.drop for d in ds) / len(ds) < 0.23
    assert 0.08 < sum(d.duplicate for d in ds) / len(ds) < 0.12
    assert 0.03 < sum(d.reorder for d in ds) / len(ds) < 0.07
    delays = [d.delay_s for d in ds]
    assert min(delays) >= 0.05 and max(delays) <= 0.15
    assert 0.095 < sum(delays) / len(delays) < 0.105
    clipped = _decisions(3, Faults(delay_s=0.01, jitter_s=0.05), 200)
    assert min(d.delay_s for d in clipped) == 0.0


def test_corruption_rate_and_payload_region_fails_crc() -> None:
    mav = _mav()
    model = FaultModel(11, "up")
    f = Faults(corrupt_per_byte=0.02, corrupt_region="payload")
    n_bytes = flipped = bad_frames = 0
    for i in range(2000):
        data = _gpi(mav, i)
        frame = split_frames(data)[0]
        d = model.decide(frame, f)
        n_bytes += len(data) - frame.header_len
        flipped += d.flipped
        assert d.data[:frame.header_len] == data[:frame.header_len]  # header intact
        diff = sum(bin(x ^ y).count("1") for x, y in zip(d.data, data, strict=True))
        assert diff == d.flipped  # one bit per corrupted byte
        good, bad = decode(d.data)
        if d.flipped:
            bad_frames += 1
            assert not good and bad and "CRC" in bad[0].reason
        else:
            assert len(good) == 1 and not bad
    assert 0.017 < flipped / n_bytes < 0.023
    assert bad_frames > 500
    every = FaultModel(1, "up").decide(split_frames(_gpi(mav, 0))[0],
                                       Faults(corrupt_per_byte=1.0))
    assert every.flipped == len(every.data)
