"""Issue 11: followers behind ONE connection (interfaces.md "Several followers": each follower
on its own link or on a shared one). The left wing of configs/demo/formation.toml alone,
followers 4 and 5 (ArduPlane faces), shares one service link, as vehicles on one radio channel do: a broadcast hub (FaultProxy, peers="all") carries
both vehicles' frames to one service port and every service frame to both vehicles; each
vehicle acts only on frames addressed to its own sysid (as ArduPilot's MAVLink routing does).
Both must arrive, each commanded by its own sysid, checked from the tlog."""

import subprocess
import sys
from collections import Counter
from dataclasses import replace

from companion.config import load
from companion.link.tlog import TlogReader
from companion.service.commands import _stop_process, formation_stub_config_text, free_udp_ports

from .harness import FORMATION, ROOT, events, fly, slot_distance, tracks_from

SPEEDUP = 10.0
SHARED = (4, 5)
HEADING, ACK_OK = 43002, 0  # MAV_CMD_GUIDED_CHANGE_HEADING, MAV_RESULT_ACCEPTED


def _shared_config(tmp):
    cfg = load(FORMATION)
    # Only the two that share: three vehicles are as few as show it (and light on CI).
    cfg = replace(cfg, followers=tuple(fc for fc in cfg.followers if fc.sysid in SHARED))
    leader = cfg.mavlink.leader_sysid
    own = [fc.sysid for fc in cfg.followers if fc.sysid not in SHARED]
    ports = free_udp_ports(len(own) + 3)  # leader, own links (none here), shared link, hub
    port_of = {leader: ports[0], **dict(zip(own, ports[1:], strict=False))}
    shared_port, hub_port = ports[-2], ports[-1]
    def link(sysid):
        return f"udpin:127.0.0.1:{shared_port if sysid in SHARED else port_of[sysid]}"

    followers = tuple(replace(fc, connection=link(fc.sysid)) for fc in cfg.followers)
    m = replace(cfg.mavlink, leader=f"udpin:127.0.0.1:{port_of[leader]}", takeover=True,
                record=str(tmp / "flight.tlog"), duration=150.0, hold_after_arrival=3.0)
    cfg = replace(cfg, mavlink=m, followers=followers)
    stub_ports = {s: port_of[s] for s in own} | {s: hub_port for s in SHARED}
    stub = formation_stub_config_text(cfg, port_of[leader], stub_ports, SPEEDUP)
    return cfg, stub, (hub_port, shared_port)


def _start_hub(hub_port: int, shared_port: int) -> subprocess.Popen:
    """The hub in a process of its own (as a radio or router is): in the service's process
    it would share the interpreter lock with the service."""
    hub = subprocess.Popen(
        [sys.executable, "-m", "companion.testing.faultproxy", "--listen",
         f"127.0.0.1:{hub_port}", "--target", f"127.0.0.1:{shared_port}", "--peers", "all",
         "--max-duration", "150"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT)
    line = hub.stdout.readline()  # bounded: the hub prints READY or exits (EOF)
    assert line.startswith("READY"), line
    return hub


def test_two_followers_on_one_link_arrive_each_commanded_by_its_sysid(tmp_path):
    cfg, stub, ports = _shared_config(tmp_path)
    hub = _start_hub(*ports)
    try:
        report, service = fly(tmp_path, cfg, stub)
    finally:
        _stop_process(hub)
    # One link object carries both; the leader has its own.
    assert service._link_for(4) is service._link_for(5)
    assert service._link_for(1) is not service._link_for(4)
    per = {f["sysid"]: f for f in report.summary["followers"]}
    for sysid in SHARED:
        assert per[sysid]["reached"], (sysid, per[sysid]["end_reason"])
    evs = events(tmp_path / "flight.events.jsonl")
    acked = {e["follower"] for e in evs if e["kind"] == "mode_ack" and e["mode"] == "GUIDED"
             and e["result"] == "MAV_RESULT_ACCEPTED"}
    assert acked == set(SHARED)
    tracks = tracks_from(tmp_path, evs, master=SHARED[0])
    engs = {e["follower"]: e for e in evs if e["kind"] == "engagement"}
    for sysid in SHARED:
        eng = engs[sysid]
        assert slot_distance(tracks, eng, sysid, 1, eng["arrival_due"]) <= 1.0, sysid
    # Every heading command on the shared link names one of the two, and each vehicle
    # accepted those addressed to it (and only it answers for them): a command routed to the
    # wrong vehicle would be dropped there, unanswered.
    sent, acks = Counter(), Counter()
    with TlogReader(tmp_path / "flight.tlog", types=["COMMAND_INT", "COMMAND_ACK"]) as reader:
        for _, m in reader:
            if m.get_type() == "COMMAND_INT" and m.command == HEADING:
                sent[m.target_system] += 1
            elif m.get_type() == "COMMAND_ACK" and m.command == HEADING and m.result == ACK_OK:
                acks[m.get_srcSystem()] += 1
    for sysid in SHARED:
        assert sent[sysid] > 100, sent
        assert acks[sysid] >= 0.95 * sent[sysid], (sysid, sent, acks)
