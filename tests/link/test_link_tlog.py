from __future__ import annotations

import random
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as m2

from companion.link.tlog import NotATlogError, TlogReader, message_ids

T0 = 1_700_000_000_000_000


def mav(sysid: int = 1) -> Any:
    return m2.MAVLink(None, srcSystem=sysid, srcComponent=1)


def base_frames(n: int = 20) -> list[bytes]:
    mv = mav()
    out = []
    for i in range(n):
        if i % 2 == 0:
            msg = m2.MAVLink_global_position_int_message(i * 100, -353621474 + i, 1491651746,
                                                         584000, 1000, 200, -30, 5, 9000)
        else:
            msg = m2.MAVLink_heartbeat_message(1, 3, 217, 15, 4, 3)
        out.append(bytes(msg.pack(mv)))
    return out


def rec(ts_us: int, frame: bytes) -> bytes:
    return struct.pack(">Q", ts_us) + frame


def write(path: Path, records: list[bytes]) -> Path:
    path.write_bytes(b"".join(records))
    return path


def clean_records(n: int = 20) -> list[bytes]:
    return [rec(T0 + i * 100_000, f) for i, f in enumerate(base_frames(n))]


def read_all(path: Path, **kw: Any) -> tuple[list[tuple[int, Any]], Any]:
    with TlogReader(path, **kw) as r:
        out = list(r)
    return out, r.stats


def test_clean_file_agrees_with_pymavlink(tmp_path: Path) -> None:
    p = write(tmp_path / "c.tlog", clean_records())
    ours, st = read_all(p)
    assert st.bad_frames == 0 and st.records == 20 and st.decoded == 20 and not st.counters
    conn = mavutil.mavlink_connection(str(p))
    theirs = []
    while (m := conn.recv_match()) is not None:
        theirs.append(m)
    conn.close()
    assert len(ours) == len(theirs) == 20
    for (ts, a), b in zip(ours, theirs, strict=True):
        assert a.to_dict() == b.to_dict()
        assert a._timestamp == pytest.approx(b._timestamp) and ts == round(b._timestamp * 1e6)
        assert a.get_srcSystem() == b.get_srcSystem() and a.get_seq() == b.get_seq()


def test_only_requested_ids_decoded(tmp_path: Path) -> None:
    p = write(tmp_path / "c.tlog", clean_records())
    out, st = read_all(p, types=["HEARTBEAT"])
    assert len(out) == 10 and all(m.get_type() == "HEARTBEAT" for _, m in out)
    assert (st.records, st.decoded, st.skipped) == (20, 10, 10)
    out, _ = read_all(p, msg_ids=message_ids(["GLOBAL_POSITION_INT"]))
    assert len(out) == 10
    with pytest.raises(ValueError):
        message_ids(["NOT_A_MESSAGE"])


def test_one_corrupted_payload_byte(tmp_path: Path) -> None:
    recs = clean_records()
    r = bytearray(recs[6])
    r[8 + 10 + 3] ^= 0x40  # a payload byte of a GLOBAL_POSITION_INT
    recs[6] = bytes(r)
    out, st = read_all(write(tmp_path / "x.tlog", recs))
    assert len(out) == 19
    assert st.bad_frames == 1 and dict(st.counters) == {"crc_mismatch": 1}
    assert 600 not in [m.time_boot_ms for _, m in out if m.get_type() == "GLOBAL_POSITION_INT"]


def test_one_corrupted_length_byte(tmp_path: Path) -> None:
    recs = clean_records()
    r = bytearray(recs[6])
    r[8 + 1] += 3  # payload length byte
    recs[6] = bytes(r)
    out, st = read_all(write(tmp_path / "x.tlog", recs))
    assert len(out) == 19  # only the damaged record is lost
    assert st.bad_frames == 1 and dict(st.counters) == {"crc_mismatch": 1}


def test_truncated_last_record(tmp_path: Path) -> None:
    data = b"".join(clean_records())[:-5]
    p = tmp_path / "t.tlog"
    p.write_bytes(data)
    out, st = read_all(p)
    assert len(out) == 19
    assert st.bad_frames == 1 and dict(st.counters) == {"truncated": 1}


def test_truncated_inside_timestamp(tmp_path: Path) -> None:
    p = tmp_path / "t.tlog"
    p.write_bytes(b"".join(clean_records()) + b"\x00\x01\x02")
    out, st = read_all(p)
    assert len(out) == 20 and dict(st.counters) == {"truncated": 1}


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_100_garbage_bytes_between_records(tmp_path: Path, seed: int) -> None:
    recs = clean_records()
    rnd = random.Random(seed)
    garbage = bytes(rnd.randrange(256) for _ in range(100))
    garbage = garbage[:10] + b"\xfd" + garbage[11:50] + b"\xfe" + garbage[51:]  # decoy magic
    recs.insert(10, garbage)
    out, st = read_all(write(tmp_path / "g.tlog", recs))
    assert len(out) == 20
    assert st.bad_frames == 1
    assert dict(st.counters) == {"garbage": 1, "garbage_bytes": 100}


def unknown_frame(msgid: int = 0xABCDE) -> bytes:
    payload = b"\x01\x02\x03\x04"
    hdr = bytes([0xFD, len(payload), 0, 0, 7, 1, 1, msgid & 0xFF, (msgid >> 8) & 0xFF,
                 msgid >> 16])
    return hdr + payload + b"\x55\xaa"  # CRC unknowable without CRC_EXTRA


def test_unknown_msgid(tmp_path: Path) -> None:
    recs = clean_records()
    recs.insert(5, rec(T0 + 450_000, unknown_frame()))
    out, st = read_all(write(tmp_path / "u.tlog", recs))
    assert len(out) == 20
    assert st.bad_frames == 0 and dict(st.counters) == {"unknown_msgid": 1}


def test_backwards_timestamp(tmp_path: Path) -> None:
    frames = base_frames()
    recs = [rec(T0 + i * 100_000, f) for i, f in enumerate(frames)]
    recs[7] = rec(T0 + 6 * 100_000 - 1_000_000, frames[7])  # 1 s before its predecessor
    out, st = read_all(write(tmp_path / "b.tlog", recs))
    assert len(out) == 20
    assert st.bad_frames == 0 and dict(st.counters) == {"timestamp_backwards": 1}
    assert out[7][0] == T0 + 600_000 - 1_000_000


def test_mavlink1_frame(tmp_path: Path) -> None:
    recs = clean_records()
    v1 = bytes(m2.MAVLink_attitude_message(5, 0.1, 0.2, 0.3, 0, 0, 0).pack(
        mav(), force_mavlink1=True))
    assert v1[0] == 0xFE
    recs.insert(3, rec(T0 + 250_000, v1))
    out, st = read_all(write(tmp_path / "v1.tlog", recs))
    assert len(out) == 21 and out[3][1].get_type() == "ATTITUDE" and out[3][1].roll == \
        pytest.approx(0.1)
    assert st.bad_frames == 0 and dict(st.counters) == {"mavlink1": 1}


def test_signed_frame(tmp_path: Path) -> None:
    recs = clean_records()
    mv = mav()
    mv.signing.secret_key = bytes(range(32))
    mv.signing.sign_outgoing = True
    mv.signing.link_id = 3
    mv.signing.timestamp = 1234
    signed = bytes(m2.MAVLink_attitude_message(5, 0.1, 0.2, 0.3, 0, 0, 0).pack(mv))
    assert signed[2] & m2.MAVLINK_IFLAG_SIGNED
    recs.insert(3, rec(T0 + 250_000, signed))
    out, st = read_all(write(tmp_path / "s.tlog", recs))
    assert len(out) == 21 and out[3][1].get_type() == "ATTITUDE"
    assert st.bad_frames == 0 and dict(st.counters) == {"signed": 1}


def test_all_corruptions_together(tmp_path: Path) -> None:
    recs = clean_records(40)
    r = bytearray(recs[6])
    r[8 + 12] ^= 0xFF
    recs[6] = bytes(r)
    recs.insert(20, bytes(range(100)))
    recs.insert(30, rec(T0 + 2_850_000, unknown_frame()))
    data = b"".join(recs)[:-4]
    p = tmp_path / "all.tlog"
    p.write_bytes(data)
    out, st = read_all(p)
    assert len(out) == 40 - 2
    assert st.bad_frames == 3
    assert dict(st.counters) == {"crc_mismatch": 1, "garbage": 1, "garbage_bytes": 100,
                                 "unknown_msgid": 1, "truncated": 1}


@pytest.mark.parametrize("window", [1, 37, 97, 1000])
def test_walk_windows_do_not_change_the_result(tmp_path: Path, monkeypatch, window: int) -> None:
    """The reader walks the file a window of bytes at a time (4 MiB); a record that starts in
    one window and ends in the next, damage at a window's edge: same messages, same counts."""
    import companion.link.tlog as tlog

    recs = clean_records(60)
    r = bytearray(recs[6])
    r[8 + 12] ^= 0xFF  # CRC
    recs[6] = bytes(r)
    r = bytearray(recs[15])
    r[9] ^= 0x05  # the length byte
    recs[15] = bytes(r)
    recs.insert(20, bytes(range(100)))
    recs.insert(30, rec(T0 + 2_850_000, unknown_frame()))
    p = write(tmp_path / "w.tlog", recs)
    p.write_bytes(p.read_bytes()[:-4])
    ref, ref_st = read_all(p)
    monkeypatch.setattr(tlog, "_WINDOW", window)
    out, st = read_all(p)
    assert [(ts, m.get_msgbuf()) for ts, m in out] == [(ts, m.get_msgbuf()) for ts, m in ref]
    assert (st.records, st.decoded, st.bad_frames, dict(st.counters)) == (
        ref_st.records, ref_st.decoded, ref_st.bad_frames, dict(ref_st.counters))
    assert ref_st.bad_frames >= 4 and len(ref) >= 50


def test_not_a_tlog(tmp_path: Path) -> None:
    p = tmp_path / "random.bin"
    p.write_bytes(bytes(random.Random(5).randrange(256) for _ in range(5000)).replace(
        b"\xfd", b"\x00").replace(b"\xfe", b"\x00"))
    with pytest.raises(NotATlogError, match="not a tlog"):
        TlogReader(p)
    raw = tmp_path / "raw.mavlink"
    raw.write_bytes(b"".join(base_frames()))
    with pytest.raises(NotATlogError, match="without the 8-byte tlog timestamps"):
        TlogReader(raw)
    df = tmp_path / "log.bin"
    df.write_bytes(b"\xa3\x95\x80\x80" + bytes(200))
    with pytest.raises(NotATlogError, match="DataFlash"):
        TlogReader(df)


def test_empty_file(tmp_path: Path) -> None:
    p = tmp_path / "e.tlog"
    p.write_bytes(b"")
    out, st = read_all(p)
    assert out == [] and st.records == 0


def test_bulk_unpack_agrees_with_pymavlink_on_trimmed_v1_and_signed_frames(tmp_path: Path) -> None:
    """`TlogReader.unpack` (many payloads at once, what the replay's tracks use) gives
    pymavlink's field values: MAVLink 2 frames whose zero tail is trimmed (hdg, vz, vy = 0),
    MAVLink 1 frames, signed frames, magic bytes inside payloads and timestamps; and the
    records it unpacks count as decoded."""
    rng = random.Random(15)
    from pymavlink.dialects.v10 import ardupilotmega as m1

    v2, v1 = mav(3), m1.MAVLink(None, srcSystem=4, srcComponent=1)
    signed = mav(5)
    signed.signing.secret_key = bytes(range(32))
    signed.signing.sign_outgoing = True
    signed.signing.link_id = 1
    records = []
    for i in range(300):
        fields = (i * 20, rng.choice([-353621474, 0xFDFEFD, -0x0203FE]), rng.randrange(-2**31, 2**31),
                  rng.randrange(-10**6, 10**6), rng.choice([0, 0xFEFE]), rng.choice([0, -253]),
                  rng.choice([0, 0x7EFD]), 0 if i % 3 else -2, 0 if i % 2 else 35999)
        who = (v2, v1, signed)[i % 3]
        d = m1 if who is v1 else m2
        msg = d.MAVLink_global_position_int_message(*fields)
        records.append(rec(T0 + i * 0xFD00 + 0xFE, bytes(msg.pack(who))))
        records.append(rec(T0 + i * 0xFD00 + 0xFF,
                           bytes(d.MAVLink_heartbeat_message(1, 3, 217, 15, 4, 3).pack(who))))
    p = write(tmp_path / "bulk.tlog", records)
    gpi = m2.MAVLink_global_position_int_message
    with TlogReader(p) as r:
        rows = []
        for blk in r.blocks():
            sel = np.flatnonzero(blk.msgid == gpi.id)
            rows.extend(r.unpack(blk, sel, gpi).tolist())
        st = r.stats
    assert st.bad_frames == 0 and st.records == 600 and st.decoded == 300
    assert st.counters["mavlink1"] == 200 and st.counters["signed"] == 200
    assert any(r_[8] == 0xFD and r_[9] < 28 and r_[15] == gpi.id for r_ in records)  # trimmed
    conn = mavutil.mavlink_connection(str(p))
    theirs = []
    while (m := conn.recv_match(type="GLOBAL_POSITION_INT")) is not None:
        theirs.append(tuple(getattr(m, f) for f in gpi.ordered_fieldnames))
    assert rows == theirs and len(rows) == 300
