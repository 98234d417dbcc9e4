"""Issue 6, security: MAVLink 2 signing against forged frames from another process."""

import math
import subprocess
import sys
import textwrap
from dataclasses import replace

from companion.config import load
from companion.core.engagement import FollowerMode, LeaderFix
from tests.harness import assert_reached

from .proxied import DEMO, fly_proxied

KEY = "passphrase:formation flight"
WRONG = "passphrase:not the key"

FORGER = textwrap.dedent("""
    import sys, time, hashlib
    from pymavlink.dialects.v20 import ardupilotmega as m
    host, port, sysid, kind, key = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5]
    import socket
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = m.MAVLink(None, srcSystem=sysid, srcComponent=1)
    if key != "-":
        mav.signing.secret_key = bytearray(hashlib.sha256(key.encode()).digest())
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = int((time.time() - 1420070400) * 100000)
    for i in range(200):
        if kind == "position":
            # 0.01 deg north of home: about 1.1 km from anything real
            msg = m.MAVLink_global_position_int_message(50 * i, int(-35.3532621e7),
                int(149.1652374e7), 684000, 100000, 0, 1200, 0, 9000)
        else:
            msg = m.MAVLink_heartbeat_message(1, 3, 1 | 128, 5, 4, 3)  # "LOITER", armed
        s.sendto(msg.pack(mav), (host, port))
        time.sleep(0.005)
    print("sent", 200)
""")


FORGERS: list[subprocess.Popen] = []


def _forge(address, sysid, kind, key):
    """Start the forger as another process; never block the service's event loop on it."""
    p = subprocess.Popen(
        [sys.executable, "-c", FORGER, address[0], str(address[1]), str(sysid), kind, key],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    FORGERS.append(p)
    return p


def _forge_then_finish(link, sysid, kind, key, counter):
    """An action: forge at the service's `link` port, then wait (bounded) until the forger has
    finished and the link has counted its frames, and until formation is reached; then stop
    the flight. Conditions, not times: the flight cannot end before the forgery is seen."""

    async def act(proxies, world):
        import asyncio

        service = act.service
        p = _forge(proxies[link].target_address, sysid, kind, key)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + 60.0
        while p.poll() is None or counter(service) < 20:
            assert loop.time() < deadline, ("forged frames not seen", counter(service))
            await asyncio.sleep(0.01)
        while service.core.engaged is None or service.core.engaged.arrival is None:
            assert loop.time() < deadline and not service._done.is_set(), "not reached"
            await asyncio.sleep(0.01)
        service.request_stop("test: forgery seen and formation reached")

    return act


def _hooked(store, act):
    def hook(service):
        act.service = service
        _watch(store)(service)

    return hook


def _forgers_done() -> int:
    """Wait (bounded) for this test's forgers, which stop by themselves after 200 frames;
    how many there were."""
    done = 0
    while FORGERS:
        p = FORGERS.pop()
        out, err = p.communicate(timeout=30)
        assert p.returncode == 0, err
        done += 1
    return done


def _signed_config(hold_after_arrival=None):
    cfg = load(DEMO)
    # By default no hold_after_arrival: the forgery tests end the flight themselves, once they
    # have seen what they wait for.
    return replace(cfg, mavlink=replace(cfg.mavlink, signing_key=KEY, require_signing=True,
                                        hold_after_arrival=hold_after_arrival))


STUB_SIGNING = {1: {"signing_key": KEY, "require_signing": True},
                2: {"signing_key": KEY, "require_signing": True}}


def _watch(store):
    def hook(service):
        handle = service.core.handle

        def watched(event):
            store.append(event)
            return handle(event)

        service.core.handle = watched

    return hook


def test_forged_unsigned_leader_position_changes_nothing(tmp_path):
    events = []

    # Straight at the service's leader port, from another process, unsigned.
    forge = _forge_then_finish("leader", 1, "position", "-",
                               lambda s: s.links.leader.signing_counters()["rejected"])
    report, service, _, _ = fly_proxied(tmp_path, cfg=_signed_config(), stub_extra=STUB_SIGNING,
                                        actions=[(30.0, forge)],
                                        service_hook=_hooked(events, forge))
    forged = _forgers_done()
    assert_reached(report, tmp_path / "flight.events.jsonl")
    assert forged, "formation reached without the forgery"
    s = report.summary
    leader = [e.fix for e in events if isinstance(e, LeaderFix)]
    assert leader
    north0 = leader[0].north
    # Not one forged fix reached the engagement core (they are 1.1 km north): so not one
    # setpoint was computed from one.
    assert max(abs(f.north - north0) for f in leader) < 5.0
    # Counted as rejected (the in-process harness shares one GIL between stub, proxies and
    # service, so the kernel may drop some of the burst before it is read: exact counts are
    # checked on a bare link below).
    assert s["links"]["leader"]["rejected"] >= 20
    assert s["links"]["leader"]["signed"] > 1000  # the real leader's frames, verified
    assert abs(s["engagement_time_error_pct"]) <= 0.5


def test_third_system_with_the_wrong_key_cannot_take_the_follower(tmp_path):
    events = []

    # A HEARTBEAT claiming the follower's sysid is now LOITER, signed with another key.
    forge = _forge_then_finish("follower", 2, "heartbeat", WRONG[len("passphrase:"):],
                               lambda s: s.links.follower.signing_counters()["bad_signature"])
    report, service, _, _ = fly_proxied(tmp_path, cfg=_signed_config(), stub_extra=STUB_SIGNING,
                                        actions=[(30.0, forge)],
                                        service_hook=_hooked(events, forge))
    forged = _forgers_done()
    assert_reached(report, tmp_path / "flight.events.jsonl")
    assert forged, "formation reached without the forgery"
    s = report.summary
    modes = {e.mode for e in events if isinstance(e, FollowerMode)}
    assert "LOITER" not in modes
    assert s["links"]["follower"]["bad_signature"] >= 20
    assert s["links"]["follower"]["rejected"] == s["links"]["follower"]["bad_signature"]


def test_outgoing_frames_are_signed(tmp_path):
    from companion.link.tlog import TlogReader

    report, service, world, _ = fly_proxied(tmp_path, cfg=_signed_config(10.0),
                                            stub_extra=STUB_SIGNING)
    assert_reached(report, tmp_path / "flight.events.jsonl")
    with TlogReader(tmp_path / "flight.tlog", types=["SET_POSITION_TARGET_LOCAL_NED"]) as r:
        n = sum(1 for _ in r)
        signed = r.stats.counters.get("signed", 0)
    assert n > 1000 and signed >= n
    assert not math.isnan(report.summary["engagement_time_actual"])


async def test_link_rejects_every_unsigned_and_wrongly_signed_frame():
    import asyncio

    from companion.link.connection import Link
    from companion.link.signing import parse_key
    from companion.service.commands import free_udp_ports

    (port,) = free_udp_ports(1)
    link = Link(f"udpin:127.0.0.1:{port}", source_system=2, signing_key=parse_key(KEY),
                require_signing=True)
    await link.start(heartbeat_period_s=None)
    try:
        _forge(("127.0.0.1", port), 1, "position", "-")
        _forge(("127.0.0.1", port), 1, "heartbeat", WRONG[len("passphrase:"):])
        _forge(("127.0.0.1", port), 1, "position", KEY[len("passphrase:"):])
        for _ in range(200):
            c = link.signing_counters()
            if c["rejected"] + c["signed"] >= 600:
                break
            await asyncio.sleep(0.05)
        _forgers_done()
        await asyncio.sleep(0.2)
        c = link.signing_counters()
        assert c == {"signed": 200, "bad_signature": 200, "rejected": 400, "unsigned_accepted": 0}
        assert link.stats.accepted == 200  # only the correctly signed ones got through
    finally:
        link.close()
