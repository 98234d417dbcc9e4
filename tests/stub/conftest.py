"""Fixtures for the stub tests: a stub world on its own thread, a ground-station socket."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest
from stub_helpers import Gcs

from sitl_stub.config import parse_config
from sitl_stub.world import BackgroundWorld, World


@pytest.fixture
def gcs() -> Iterator[Gcs]:
    g = Gcs()
    yield g
    g.close()


@pytest.fixture
def start_stub() -> Iterator[Callable[..., World]]:
    """start_stub(config_dict) -> running World (stopped at teardown)."""
    running: list[BackgroundWorld] = []

    def start(raw: dict[str, Any], duration: float | None = None) -> World:
        bg = BackgroundWorld(World(parse_config(raw)), duration=duration)
        running.append(bg)
        return bg.start()

    yield start
    for bg in running:
        bg.stop()
