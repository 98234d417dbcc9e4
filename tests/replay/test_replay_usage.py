"""Replay's usage and sysid errors say what is wrong, and nothing is silently ignored."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from pymavlink.dialects.v20 import ardupilotmega as m

from companion.offline import replay

from .conftest import build_records, run_replay, write_tlog


@pytest.mark.parametrize("option, what", [("--leader-sysid", "leader"),
                                          ("--follower-sysid", "follower")])
def test_absent_sysid_names_the_systems_present(demo_flight, capsys, option, what):
    rc, res, err = run_replay(capsys, str(demo_flight["tlog"]), option, "7")
    assert rc == 3
    line = err.strip()
    assert len(line.splitlines()) == 1
    assert f"{what} (sysid 7)" in line and "positions: 1, 2" in line and "none" not in line
    assert res["exit_code"] == 3 and res["error"] == line


def test_sysids_with_no_positions_at_all_exit_3_naming_the_present(demo_flight, capsys):
    rc, res, err = run_replay(capsys, str(demo_flight["tlog"]), "--leader-sysid", "5",
                              "--follower-sysid", "6")
    assert rc == 3
    assert "sysid 5" in err and "systems with positions: 1, 2" in err


def test_swapped_sysids_warn(demo_flight, capsys):
    rc, res, err = run_replay(capsys, str(demo_flight["tlog"]), "--leader-sysid", "2",
                              "--follower-sysid", "1")
    assert rc == 0, err
    assert res["setpoints_computed"] == 0
    text = " ".join(res["warnings"])
    assert "no setpoints" in text and "--leader-sysid" in text
    # the log's own setpoints went to sysid 2: named as the likely follower
    assert "sysid 2" in text


def test_right_sysids_do_not_warn_about_setpoints(demo_flight, capsys):
    rc, res, err = run_replay(capsys, str(demo_flight["tlog"]), "--leader-sysid", "1",
                              "--follower-sysid", "2")
    assert rc == 0, err
    assert res["setpoints_computed"] > 1000
    assert not [w for w in res["warnings"] if "no setpoints" in w]


def companion(*args):
    return subprocess.run([sys.executable, "-m", "companion", *map(str, args)],
                          capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize(
    "extra, needles",
    [
        (["--rate", "2"], ["--rate", "--live"]),
        (["--live", "udpout:127.0.0.1:9", "--out", "OUT"], ["--out", "--live"]),
        (["--live", "bogus:xyz"], ["--live", "bogus:xyz", "udpout:"]),
        (["--live", "udpout:127.0.0.1:port"], ["--live", "udpout:127.0.0.1:port", "port"]),
    ],
    ids=["rate-without-live", "out-with-live", "bogus-url", "bad-port"],
)
def test_live_options_misused_are_one_line_exit_2(tmp_path, extra, needles):
    tlog = write_tlog(tmp_path / "a.tlog", build_records(5))
    extra = [str(tmp_path / "out") if a == "OUT" else a for a in extra]
    p = companion("replay", tlog, *extra)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert all(n in lines[0] for n in needles), lines[0]
    assert "invalid literal" not in lines[0]
    assert not (tmp_path / "out").exists()
    p = companion("replay", tlog, *extra, "--json")
    assert json.loads(p.stdout)["exit_code"] == 2


def test_is_guided_reads_the_mode():
    light = replay._light_class(m.MAVLink_heartbeat_message)
    ok = m.MAVLink_heartbeat_message(1, 3, 217, 15, 4, 3)  # ArduPlane GUIDED = 15
    msg = light()
    msg._t = tuple(getattr(ok, f) for f in m.MAVLink_heartbeat_message.ordered_fieldnames)
    assert replay._is_guided(msg)
    msg._t = tuple(10 if f == "custom_mode" else getattr(ok, f)
                   for f in m.MAVLink_heartbeat_message.ordered_fieldnames)  # AUTO
    assert not replay._is_guided(msg)


def test_is_guided_does_not_hide_a_decoder_bug():
    """A light message with a short wire tuple is a decoder bug: it must surface, not read
    as "not GUIDED"."""
    light = replay._light_class(m.MAVLink_heartbeat_message)
    broken = light()
    broken._t = ()
    with pytest.raises(IndexError):
        replay._is_guided(broken)
