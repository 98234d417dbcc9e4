"""free_udp_ports: the ports the service will bind come from where no bind to port 0 can
land, so a stub vehicle or a fault proxy bound meanwhile cannot take one (a benchmark run
and, likely, CI flights failed with EADDRINUSE when it could)."""

import socket
import sys

import pytest

import companion.service.commands as commands
from companion.service.commands import free_udp_ports


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the ephemeral range is Linux's")
def test_ports_are_below_the_ephemeral_range_and_never_handed_to_port_0():
    low, high = map(int, commands.EPHEMERAL_RANGE_FILE.read_text().split()[:2])
    ports = free_udp_ports(9)
    assert len(set(ports)) == 9
    assert all(1024 < p < low for p in ports), (ports, low)
    autobound = []
    try:
        for _ in range(64):  # what a stub's nine vehicles and two proxies do, several times
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            autobound.append(s)
        assert not {s.getsockname()[1] for s in autobound} & set(ports)
        assert all(low <= s.getsockname()[1] <= high for s in autobound)
    finally:
        for s in autobound:
            s.close()
    # and each one is free: the service's udpin can bind it
    for p in ports:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", p))


def test_without_the_range_file_the_kernel_picks(monkeypatch, tmp_path):
    monkeypatch.setattr(commands, "EPHEMERAL_RANGE_FILE", tmp_path / "no such file")
    ports = free_udp_ports(3)
    assert len(set(ports)) == 3 and all(p > 0 for p in ports)
