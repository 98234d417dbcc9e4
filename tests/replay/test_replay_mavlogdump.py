"""`companion replay` counts what pymavlink's own `mavlogdump.py` counts on damaged tlogs.

mavlogdump (installed with pymavlink, beside the interpreter) prints every good message and a
BAD_DATA for every frame whose CRC (with CRC_EXTRA) fails -- of any id. Replay's `messages`
must equal mavlogdump's good messages and its `crc_mismatch` mavlogdump's BAD_DATA. The one
difference, by design: a record cut short at the end of the file is a bad frame for replay
(`truncated`), while pymavlink's parser waits at EOF for the rest of the frame and so never
reports it; `bad_frames` is therefore mavlogdump's BAD_DATA plus the truncated tail.
"""

from __future__ import annotations

import collections
import json
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as m

from .conftest import build_records, run_replay, write_tlog

MAVLOGDUMP = Path(sys.executable).parent / "mavlogdump.py"
MSG_ATTITUDE, MSG_GPI, MSG_HEARTBEAT = 30, 33, 0

pytestmark = pytest.mark.skipif(not MAVLOGDUMP.exists(),
                                reason=f"{MAVLOGDUMP} not installed with pymavlink")


def _mavlogdump(path: Path) -> collections.Counter[str]:
    """Message types as mavlogdump.py --format json prints them (one JSON object a line)."""
    out = subprocess.run([sys.executable, str(MAVLOGDUMP), "--format", "json", str(path)],
                         capture_output=True, text=True, timeout=60, check=True).stdout
    return collections.Counter(json.loads(line)["meta"]["type"] for line in out.splitlines()
                               if line.startswith("{"))


def _corrupt(records: list[tuple[int, bytes]], msgid: int, picks: range, at: int) -> int:
    """Flip a bit of byte `at` in the frames of `msgid` numbered by `picks`; how many."""
    idx = [i for i, (_, fr) in enumerate(records) if fr[7] == msgid][picks.start:picks.stop]
    for i in idx:
        ts, fr = records[i]
        fr = bytearray(fr)
        fr[at if at >= 0 else len(fr) + at] ^= 0x40
        records[i] = (ts, bytes(fr))
    return len(idx)


def _extras(records: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
    """A MAVLink 1 and a signed MAVLink 2 frame among the records (both must count too)."""
    t = records[-1][0]
    v1 = m.MAVLink(None, srcSystem=7, srcComponent=1)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    hb = m.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    signed = m.MAVLink(None, srcSystem=8, srcComponent=1)
    signed.signing.secret_key = bytes(range(32))
    signed.signing.sign_outgoing = True
    signed.signing.link_id = 1
    signed.signing.timestamp = 1
    return [(t + 1, bytes(hb.pack(v1, force_mavlink1=True))), (t + 2, bytes(hb.pack(signed)))]


def _compare(capsys, path: Path, truncated: int) -> tuple[dict, collections.Counter[str]]:
    rc, res, err = run_replay(capsys, str(path))
    assert rc == 0, err
    dump = _mavlogdump(path)
    bad_data = dump.pop("BAD_DATA", 0)
    assert res["messages"] == sum(dump.values())
    assert res["bad_frame_kinds"].get("crc_mismatch", 0) == bad_data
    assert res["bad_frames"] == bad_data + truncated
    return res, dump


def test_seven_crc_corrupt_attitude_records_and_a_truncated_tail(tmp_path, capsys):
    """ATTITUDE is not an id replay decodes: its CRC is checked all the same."""
    recs = build_records(50)
    assert _corrupt(recs, MSG_ATTITUDE, range(3, 10), at=14) == 7  # a payload byte
    p = write_tlog(tmp_path / "attitude.tlog", recs)
    p.write_bytes(p.read_bytes()[:-7])
    res, dump = _compare(capsys, p, truncated=1)
    assert res["bad_frame_kinds"] == {"crc_mismatch": 7, "truncated": 1}
    assert dump["ATTITUDE"] == 100 - 7 - 1  # the last record (cut short) is an ATTITUDE


@pytest.mark.parametrize("at", [14, -1, 4], ids=["payload", "crc-byte", "header-sysid"])
def test_corrupt_decoded_and_undecoded_ids_v1_and_signed(tmp_path, capsys, at):
    recs = build_records(60)
    n_bad = _corrupt(recs, MSG_GPI, range(5, 9), at)
    n_bad += _corrupt(recs, MSG_HEARTBEAT, range(1, 3), at)
    n_bad += _corrupt(recs, MSG_ATTITUDE, range(20, 30), at)
    recs += _extras(recs)
    p = write_tlog(tmp_path / "mixed.tlog", recs)
    res, dump = _compare(capsys, p, truncated=0)
    assert res["bad_frames"] == n_bad == 16
    assert res["counters"].get("mavlink1") == 1 and res["counters"].get("signed") == 1
    assert res["leader_samples"] + res["follower_samples"] == 2 * 60 - 4
