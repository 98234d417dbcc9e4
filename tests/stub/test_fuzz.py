"""Acceptance: >= 10,000 random and corrupted datagrams at the stub's endpoint; it keeps
streaming and answering, and counts what it threw away."""

from __future__ import annotations

import logging
import random
import struct
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from stub_helpers import Gcs, vehicle

from sitl_stub.config import parse_config
from sitl_stub.world import BackgroundWorld, World

N_DATAGRAMS = 10_500


def corpus(gcs: Gcs, rng: random.Random) -> list[bytes]:
    """Valid messages of the kinds the stub handles, to corrupt."""
    m = gcs.mav
    f = lambda: rng.choice([0.0, -1.0, 1e9, float("nan"), float("inf"), rng.uniform(-1e4, 1e4)])  # noqa: E731
    msgs = [
        m.command_long_encode(1, 1, rng.choice([176, 400, 410, 511, 512, 43000, 192, 31337]), 0,
                              f(), f(), f(), f(), f(), f(), f()),
        m.command_int_encode(1, 1, rng.randrange(20), rng.choice([43000, 43001, 43002, 192, 178]),
                             0, 0, f(), f(), f(), f(), rng.randrange(-2**31, 2**31),
                             rng.randrange(-2**31, 2**31), f()),
        m.set_position_target_local_ned_encode(0, 1, 1, rng.randrange(30), rng.randrange(65536),
                                               f(), f(), f(), f(), f(), f(), f(), f(), f(),
                                               f(), f()),
        m.set_position_target_global_int_encode(0, 1, 1, rng.randrange(30), rng.randrange(65536),
                                                rng.randrange(-2**31, 2**31),
                                                rng.randrange(-2**31, 2**31), f(), f(), f(), f(),
                                                f(), f(), f(), f(), f()),
        m.param_set_encode(1, 1, rng.choice([b"GUID_TIMEOUT", b"SIM_WIND_SPD", b"\xff\xfe",
                                             b"AIRSPEED_MAX", b"SIM_SPEEDUP"]),
                           rng.choice([float("nan"), -1.0, 1e6, 0.0]), rng.randrange(12)),
        m.set_mode_encode(1, rng.randrange(256), rng.randrange(2**32)),
        m.request_data_stream_encode(1, 1, rng.randrange(20), rng.randrange(65536),
                                     rng.randrange(2)),
        m.file_transfer_protocol_encode(0, 1, 1, bytes(rng.randrange(256) for _ in range(251))),
        m.param_request_read_encode(1, 1, b"X" * 16, rng.randrange(-5, 50)),
        m.heartbeat_encode(6, 8, 0, 0, 0),
        m.command_long_encode(9, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),  # another system
    ]
    out = []
    for msg in msgs:
        out.append(bytes(msg.pack(m)))
        m.seq = (m.seq + 1) % 256
    return out


def mutate(rng: random.Random, frames: list[bytes]) -> bytes:
    kind = rng.randrange(7)
    base = bytearray(rng.choice(frames))
    if kind == 0:  # random bytes
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
    if kind == 1:  # one flipped byte (bad CRC, or a bad header)
        i = rng.randrange(len(base))
        base[i] ^= 1 << rng.randrange(8)
        return bytes(base)
    if kind == 2:  # truncated
        return bytes(base[: rng.randrange(1, len(base))])
    if kind == 3:  # unknown message id with a plausible header
        return bytes([0xFD, 4, 0, 0, 1, 255, 0]) + struct.pack("<I", 99999)[:3] + b"\0" * 6
    if kind == 4:  # several frames and garbage glued together
        return b"".join(rng.choice(frames) for _ in range(3)) + bytes([0xFD, 0xFF])
    if kind == 5:  # a lone MAVLink 2 start byte with a huge length
        return bytes([0xFD, 0xFF]) + bytes(rng.randrange(256) for _ in range(10))
    return bytes(base)  # valid, with hostile values


def test_ten_thousand_bad_datagrams(start_stub, gcs, caplog):
    caplog.set_level(logging.WARNING, logger="sitl_stub")
    world = start_stub({"speedup": 5.0, "vehicle": [vehicle(1, gcs.port, flavour="arducopter")]})
    gcs.wait_peer(1)
    rng = random.Random(20240601)
    frames = corpus(gcs, rng)
    for i in range(N_DATAGRAMS):
        if i % 25 == 0:
            frames = corpus(gcs, rng)
        gcs.send_raw(mutate(rng, frames), 1)
        if i % 100 == 0:
            gcs.collect(0.002)  # drain what the stub sends, pace the flood a little
    gcs.collect(0.5)
    v = world.vehicle(1)
    # The flood holds valid requests too, which ArduPilot obeys: PARAM_SET SIM_SPEEDUP 1e6 (the
    # pace goes to its 1000x limit) and REQUEST_DATA_STREAM(ALL, 0) (every stream stops, as
    # handle_request_data_stream does). A client that wants telemetry asks again:
    gcs.send(gcs.mav.param_set_encode(1, 1, b"SIM_SPEEDUP", 5.0,
                                      mavlink.MAV_PARAM_TYPE_REAL32), 1)
    gcs.send(gcs.mav.request_data_stream_encode(1, 1, mavlink.MAV_DATA_STREAM_ALL, 10, 1), 1)
    assert gcs.recv("PARAM_VALUE", 3, sysid=1, cond=lambda p: p.param_id == "SIM_SPEEDUP")
    gcs.collect(0.5)  # what was queued before
    # still streaming ...
    before = gcs.recv("GLOBAL_POSITION_INT", 3, sysid=1)
    after = gcs.recv("GLOBAL_POSITION_INT", 3, sysid=1,
                     cond=lambda m: m.time_boot_ms > before.time_boot_ms + 500)
    assert after is not None
    # ... and answering, with sane state
    assert gcs.command_long(1, mavlink.MAV_CMD_REQUEST_MESSAGE,
                            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mavlink.MAV_RESULT_ACCEPTED
    gcs.send(gcs.mav.param_request_read_encode(1, 1, b"SYSID_THISMAV", -1), 1)
    assert gcs.recv("PARAM_VALUE", 3, sysid=1).param_value == 1
    assert v.counters["handler_errors"] == 0
    assert v.counters["bad_crc"] > 100 and v.counters["bad_data"] > 100
    assert v.counters["other_system"] > 0
    world.log_bad_input()
    assert any("bad input" in r.getMessage() for r in caplog.records)
    assert all(map(lambda x: x == x, v.state.__dict__.values()))  # no NaN got into the model


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=0, max_size=300))
def test_any_bytes_never_raise(data):
    """Hypothesis: the vehicle's receive path on arbitrary bytes, without sockets."""
    world = _offline_world()
    v = world.vehicles[0]
    from sitl_stub.links import parse

    v.handle_messages(parse(v._parser(), data))
    assert v.counters["handler_errors"] == 0


_WORLD: list[World] = []


def _offline_world() -> World:
    if not _WORLD:
        _WORLD.append(World(parse_config({"vehicle": [{"sysid": 1}]})))
    return _WORLD[0]


def test_background_world_stops_cleanly():
    world = World(parse_config({"speedup": 50.0, "vehicle": [{"sysid": 1,
                               "connection": "udpin:127.0.0.1:0"}]}))
    with BackgroundWorld(world, duration=2.0) as w:
        assert w.started.is_set()
        time.sleep(0.5)  # 2 s of simulation at 50x: run() returns by itself
    assert world.loop is None and world.t == pytest.approx(2.0)
