"""The stub's parameter set: a few real ArduPilot parameters whose values drive the model.

Names, units and ranges are ArduPilot's (ArduCopter/Parameters.cpp GUID_TIMEOUT 0.1..5 s;
ArduPlane AIRSPEED_MIN / AIRSPEED_MAX / AIRSPEED_CRUISE m/s, WP_LOITER_RAD m;
libraries/SITL/SITL.cpp SIM_WIND_SPD m/s, SIM_WIND_DIR deg "direction the wind is coming from",
SIM_SPEEDUP). ArduPilot itself stores any value it is sent; the stub refuses NaN and values
outside the documented range (and AIRSPEED_MIN >= AIRSPEED_MAX) by answering with the value it
keeps, which is how the parameter protocol says "not set" (PARAM_SET has no ACK).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT16 = mavlink.MAV_PARAM_TYPE_INT16


@dataclass(frozen=True)
class ParamSpec:
    name: str
    lo: float
    hi: float
    mav_type: int = REAL32


COMMON = (
    ParamSpec("SYSID_THISMAV", 1, 255, INT16),
    ParamSpec("AIRSPEED_MIN", 0.5, 200.0),
    ParamSpec("AIRSPEED_MAX", 0.5, 200.0),
    ParamSpec("AIRSPEED_CRUISE", 0.0, 200.0),
    ParamSpec("WP_LOITER_RAD", -32767.0, 32767.0),
    ParamSpec("SIM_WIND_SPD", 0.0, 50.0),
    ParamSpec("SIM_WIND_DIR", 0.0, 360.0),
    ParamSpec("SIM_SPEEDUP", 0.01, 1000.0),
)
GUID_TIMEOUT = ParamSpec("GUID_TIMEOUT", 0.1, 5.0)


class Params:
    """Ordered parameter store; some entries live elsewhere (world wind, speedup) via hooks."""

    def __init__(
        self,
        specs: tuple[ParamSpec, ...],
        values: dict[str, float],
        hooks: dict[str, tuple[Callable[[], float], Callable[[float], None]]] | None = None,
    ) -> None:
        self.specs = specs
        self.index = {s.name: i for i, s in enumerate(specs)}
        self._values = dict(values)
        self._hooks = hooks or {}

    def __len__(self) -> int:
        return len(self.specs)

    def __contains__(self, name: str) -> bool:
        return name in self.index

    def __getitem__(self, name: str) -> float:
        hook = self._hooks.get(name)
        if hook is not None:
            return hook[0]()
        return self._values[name]

    def spec(self, name: str) -> ParamSpec:
        return self.specs[self.index[name]]

    def check(self, name: str, value: float) -> str | None:
        """Why `value` may not be set (None: it may)."""
        spec = self.spec(name)
        if not math.isfinite(value):
            return "not a finite number"
        if not spec.lo <= value <= spec.hi:
            return f"outside [{spec.lo:g}, {spec.hi:g}]"
        if spec.mav_type == INT16 and value != int(value):
            return "not an integer"
        if name == "AIRSPEED_MIN" and value >= self["AIRSPEED_MAX"]:
            return "not below AIRSPEED_MAX"
        if name == "AIRSPEED_MAX" and value <= self["AIRSPEED_MIN"]:
            return "not above AIRSPEED_MIN"
        if name == "WP_LOITER_RAD" and abs(value) < 1.0:
            return "|radius| below 1 m"
        return None

    def set(self, name: str, value: float) -> str | None:
        """Set a value; returns the refusal reason, or None when it was stored."""
        reason = self.check(name, value)
        if reason is not None:
            return reason
        hook = self._hooks.get(name)
        if hook is not None:
            hook[1](value)
        else:
            self._values[name] = float(value)
        return None
