"""Bad files: every damaged record costs only itself, with exact counts; not a tlog: exit 2."""

from __future__ import annotations

import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as m

from .conftest import TS, build_records, run_replay, write_tlog

N_TICKS = 50
PER_TICK = 4  # two vehicles x (GLOBAL_POSITION_INT + ATTITUDE)
N = N_TICKS * PER_TICK + 2 * (N_TICKS // 10)  # + heartbeats
N_GPI = N_TICKS  # per vehicle


def _gpi_index(records, nth: int, sysid: int = 2) -> int:
    seen = 0
    for i, (_, fr) in enumerate(records):
        if fr[7] == 33 and fr[5] == sysid:
            if seen == nth:
                return i
            seen += 1
    raise AssertionError


def test_clean_file_counts(tmp_path, capsys):
    p = write_tlog(tmp_path / "clean.tlog", build_records(N_TICKS))
    rc, res, err = run_replay(capsys, str(p))
    assert rc == 0, err
    assert res["messages"] == N
    assert res["bad_frames"] == 0 and "timestamp_backwards" not in res["counters"]
    assert (res["leader_samples"], res["follower_samples"]) == (N_GPI, N_GPI)
    assert (res["leader_sysid"], res["follower_sysid"]) == (1, 2)
    assert res["sysid_source"] == "detected"


def test_one_corrupted_byte_costs_one_record(tmp_path, capsys):
    recs = build_records(N_TICKS)
    i = _gpi_index(recs, 20)
    ts, fr = recs[i]
    fr = bytearray(fr)
    fr[14] ^= 0x40  # a payload byte (lat): the CRC no longer matches
    recs[i] = (ts, bytes(fr))
    p = write_tlog(tmp_path / "flip.tlog", recs)
    rc, res, err = run_replay(capsys, str(p))
    assert rc == 0, err
    assert res["bad_frames"] == 1
    assert res["bad_frame_kinds"] == {"crc_mismatch": 1}
    assert res["messages"] == N - 1
    assert res["follower_samples"] == N_GPI - 1 and res["leader_samples"] == N_GPI


def test_truncated_last_record(tmp_path, capsys):
    p = write_tlog(tmp_path / "trunc.tlog", build_records(N_TICKS))
    data = p.read_bytes()
    p.write_bytes(data[:-7])
    rc, res, err = run_replay(capsys, str(p))
    assert rc == 0, err
    assert res["bad_frames"] == 1
    assert res["bad_frame_kinds"] == {"truncated": 1}
    assert res["messages"] == N - 1


def test_garbage_between_records(tmp_path, capsys):
    recs = build_records(N_TICKS)
    p = tmp_path / "garbage.tlog"
    with open(p, "wb") as f:
        for k, (ts, fr) in enumerate(recs):
            f.write(TS.pack(ts) + fr)
            if k in (30, 90):
                f.write(b"\x00\x13garbage that is not a record\xfd\x01")
    rc, res, err = run_replay(capsys, str(p))
    assert rc == 0, err
    assert res["bad_frames"] == 2
    assert res["bad_frame_kinds"] == {"garbage": 2}
    assert res["messages"] == N


def test_unknown_message_id(tmp_path, capsys):
    recs = build_records(N_TICKS)
    # a well-formed MAVLink 2 frame with an id no dialect knows (0xABCDE), from sysid 1
    payload = b"\x01\x02\x03\x04"
    hdr = bytes([0xFD, len(payload), 0, 0, 7, 1, 1, 0xDE, 0xBC, 0x0A])
    frame = hdr + payload + b"\x00\x00"
    recs.insert(40, (recs[40][0], frame))
    p = write_tlog(tmp_path / "unknown.tlog", recs)
    rc, res, err = run_replay(capsys, str(p))
    assert rc == 0, err
    assert res["bad_frames"] == 0
    assert res["counters"]["unknown_msgid"] == 1
    assert res["messages"] == N + 1  # well-formed: counted, skipped


def test_timestamp_going_backwards(tmp_path, capsys):
    recs = build_records(N_TICKS)
    ts, fr = recs[60]
    recs[60] = (ts - 10_000_000, fr)  # 10 s into the past
    p = write_tlog(tmp_path / "back.tlog", recs)
    rc, res, err = run_replay(capsys, str(p))
    assert rc == 0, err
    assert res["bad_frames"] == 0
    # only that record is older than its predecessor; it is still read
    assert res["counters"]["timestamp_backwards"] == 1
    assert res["messages"] == N


def test_all_damage_at_once(tmp_path, capsys):
    recs = build_records(N_TICKS)
    i = _gpi_index(recs, 10, sysid=1)
    fr = bytearray(recs[i][1])
    fr[15] ^= 0x01
    recs[i] = (recs[i][0], bytes(fr))
    p = tmp_path / "all.tlog"
    with open(p, "wb") as f:
        for k, (ts, fr) in enumerate(recs):
            f.write(TS.pack(ts) + fr)
            if k == 100:
                f.write(b"\xfe\xfe\xfe junk \xfd")
        f.write(TS.pack(recs[-1][0] + 1) + recs[-1][1][:5])
    rc, res, err = run_replay(capsys, str(p))
    assert rc == 0, err
    assert res["bad_frame_kinds"] == {"crc_mismatch": 1, "garbage": 1, "truncated": 1}
    assert res["bad_frames"] == 3
    assert res["messages"] == N - 1
    assert res["leader_samples"] == N_GPI - 1


@pytest.mark.parametrize(
    "content,needle",
    [
        (b"this is a text file, not a tlog\n" * 50, "not a tlog"),
        (b"\xa3\x95\x80\x80" + bytes(400), "DataFlash"),
        (b"", "no MAVLink record"),
    ],
)
def test_not_a_tlog_exits_2(tmp_path, capsys, content, needle):
    p = tmp_path / "x.tlog"
    p.write_bytes(content)
    rc, res, err = run_replay(capsys, str(p))
    assert rc == 2 and res["exit_code"] == 2  # --json: the one object, the error in it
    assert needle in err and len(err.strip().splitlines()) == 1


def test_missing_file_exits_2(tmp_path, capsys):
    rc, res, err = run_replay(capsys, str(tmp_path / "nope.tlog"))
    assert rc == 2 and "no such file" in err


def test_fast_decoder_agrees_with_pymavlink():
    """The GLOBAL_POSITION_INT fast path: MAVLink 2 (incl. a trimmed payload), 1, signed."""
    from companion.link.frames import crc_ok
    from companion.offline.replay import _FastDecoder

    mav2 = m.MAVLink(None, srcSystem=3, srcComponent=1)
    ref = m.MAVLink(None)
    fast = _FastDecoder(ref)
    msg = m.MAVLink_global_position_int_message(123456, -353632621, 1491652374, 584000,
                                                 100000, -150, 1200, 3, 0)  # hdg 0: trimmed
    frames = [bytes(msg.pack(mav2))]
    mav1 = m.MAVLink(None, srcSystem=4, srcComponent=1)
    mav1.WIRE_PROTOCOL_VERSION = "1.0"
    frames.append(bytes(msg.pack(mav1, force_mavlink1=True)))
    mavs = m.MAVLink(None, srcSystem=5, srcComponent=1)
    mavs.signing.secret_key = bytes(range(32))
    mavs.signing.sign_outgoing = True
    mavs.signing.link_id = 1
    mavs.signing.timestamp = 1
    frames.append(bytes(msg.pack(mavs)))
    assert frames[0][1] < 28 and frames[1][0] == 0xFE and frames[2][2] & 1
    for fr in frames:
        a = fast.decode(bytearray(fr))
        b = m.MAVLink(None).decode(bytearray(fr))
        for f in ("time_boot_ms", "lat", "lon", "alt", "relative_alt", "vx", "vy", "vz", "hdg"):
            assert getattr(a, f) == getattr(b, f), f
        assert a.get_srcSystem() == b.get_srcSystem()
        assert crc_ok(fr, 0)
        bad = bytearray(fr)
        bad[12] ^= 1
        assert not crc_ok(bad, 0)  # the splitter rejects it before any decoder sees it
        with pytest.raises(ValueError):
            fast.decode(bad[:-1])
    assert struct.calcsize("<IiiiihhhH") == 28
    others = [
        m.MAVLink_heartbeat_message(1, 3, 217, 15, 4, 3),
        m.MAVLink_system_time_message(1_800_000_000_123_456, 98765),
        m.MAVLink_wind_message(-116.57, 2.236, 0.1),
        m.MAVLink_wind_message(0.0, 0.0, 0.0),  # all-zero payload: trimmed to one byte
    ]
    for msg in others:
        fr = bytes(msg.pack(m.MAVLink(None, srcSystem=6, srcComponent=1)))
        a = fast.decode(bytearray(fr))
        b = m.MAVLink(None).decode(bytearray(fr))
        assert a.get_type() == b.get_type() and a.get_srcComponent() == 1
        for f in b.fieldnames:
            assert getattr(a, f) == getattr(b, f), (b.get_type(), f)
