"""Test-only tooling: the MAVLink-aware fault proxy (`companion.testing.faultproxy`).

Names are imported lazily so that `python -m companion.testing.faultproxy` does not import the
module twice (runpy would warn).
"""

from __future__ import annotations

from typing import Any

__all__ = ["BackgroundProxy", "Cut", "Decision", "FaultModel", "FaultProxy", "Faults",
           "Frame", "split_frames"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from companion.testing import faultproxy

        return getattr(faultproxy, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
