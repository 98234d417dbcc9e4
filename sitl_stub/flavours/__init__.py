"""GUIDED flavours, one file each: which autopilot's semantics a vehicle follows."""

from __future__ import annotations

from sitl_stub.flavours.arducopter import ArduCopter
from sitl_stub.flavours.arduplane import ArduPlane
from sitl_stub.flavours.base import Flavour

FLAVOURS: dict[str, type] = {"arducopter": ArduCopter, "arduplane": ArduPlane}


def make_flavour(name: str) -> Flavour:
    return FLAVOURS[name]()


__all__ = ["FLAVOURS", "Flavour", "make_flavour"]
