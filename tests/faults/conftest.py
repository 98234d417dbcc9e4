"""Fixtures for the fault-proxy tests: loopback peers closed at teardown."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
from fault_helpers import Peer


@pytest.fixture
def peers() -> Iterator[Callable[..., Peer]]:
    """peers(sysid=1) -> a new Peer, closed at teardown."""
    made: list[Peer] = []

    def make(sysid: int = 1, port: int = 0) -> Peer:
        p = Peer(sysid, port)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()
