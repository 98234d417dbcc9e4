"""The stub's parameter set: real ArduPilot parameters (names of the 4.5 series the stub reports).

Names, units and documented ranges are ArduPilot's: ArduCopter/Parameters.cpp (GUID_TIMEOUT
0.1..5 s), AC_WPNav (WPNAV_SPEED cm/s, WPNAV_RADIUS cm, WPNAV_SPEED_UP / _DN cm/s, WPNAV_ACCEL
cm/s/s), ArduCopter LAND_SPEED cm/s and RTL_ALT cm; ArduPlane AIRSPEED_MIN / _MAX / _CRUISE
m/s, WP_LOITER_RAD m, WP_RADIUS m, AP_L1_Control NAVL1_PERIOD s and NAVL1_DAMPING; AP_Arming
ARMING_CHECK (bitmask, 1 = all checks); GCS_MAVLINK SR0_* stream rates (Hz, see streams.py);
libraries/SITL/SITL.cpp SIM_WIND_SPD m/s, SIM_WIND_DIR deg ("direction the wind is coming
from"), SIM_SPEEDUP. MAVProxy reads ARMING_CHECK at connect (modules/mavproxy_arm.py: without
it every arming prints "Arming checks disabled").

PARAM_SET stores any finite value, as ArduPilot does (GCS_Param.cpp `handle_param_set`: a
NaN or infinite value is dropped without a reply, anything else goes to `user_set_value`;
integer types are rounded and clamped to the type, as AP_Param::set_float does). The documented
range is the meaning, not a gate: where a value outside it would break the model, the *user*
of the parameter constrains it (as ArduPilot's code constrains GUID_TIMEOUT in
`ModeGuided::get_timeout_ms`), see Vehicle.model_params.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT8 = mavlink.MAV_PARAM_TYPE_INT8
INT16 = mavlink.MAV_PARAM_TYPE_INT16
INT32 = mavlink.MAV_PARAM_TYPE_INT32
INT_LIMITS = {INT8: (-128, 127), INT16: (-32768, 32767), INT32: (-(2**31), 2**31 - 1)}


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, documented range (@Range), units, MAVLink type."""

    name: str
    lo: float
    hi: float
    mav_type: int = REAL32
    units: str = ""


COMMON = (
    ParamSpec("SYSID_THISMAV", 1, 255, INT16),
    ParamSpec("ARMING_CHECK", 0, 2**24, INT32, "bitmask"),
    ParamSpec("SR0_EXT_STAT", 0, 50, INT16, "Hz"),
    ParamSpec("SR0_POSITION", 0, 50, INT16, "Hz"),
    ParamSpec("SR0_EXTRA1", 0, 50, INT16, "Hz"),
    ParamSpec("SR0_EXTRA2", 0, 50, INT16, "Hz"),
    ParamSpec("SR0_EXTRA3", 0, 50, INT16, "Hz"),
    ParamSpec("AIRSPEED_MIN", 5.0, 100.0, REAL32, "m/s"),
    ParamSpec("AIRSPEED_MAX", 5.0, 100.0, REAL32, "m/s"),
    ParamSpec("AIRSPEED_CRUISE", 0.0, 100.0, REAL32, "m/s"),
    ParamSpec("WP_LOITER_RAD", -32767.0, 32767.0, REAL32, "m"),  # ArduPlane: INT16
    ParamSpec("SIM_WIND_SPD", 0.0, 50.0, REAL32, "m/s"),
    ParamSpec("SIM_WIND_DIR", 0.0, 360.0, REAL32, "deg"),
    ParamSpec("SIM_SPEEDUP", 0.01, 1000.0),
)
COPTER = (
    ParamSpec("GUID_TIMEOUT", 0.1, 5.0, REAL32, "s"),
    ParamSpec("WPNAV_SPEED", 20.0, 2000.0, REAL32, "cm/s"),
    ParamSpec("WPNAV_RADIUS", 5.0, 1000.0, REAL32, "cm"),
    ParamSpec("WPNAV_SPEED_UP", 10.0, 1000.0, REAL32, "cm/s"),
    ParamSpec("WPNAV_SPEED_DN", 10.0, 500.0, REAL32, "cm/s"),
    ParamSpec("WPNAV_ACCEL", 50.0, 500.0, REAL32, "cm/s/s"),
    ParamSpec("LAND_SPEED", 30.0, 200.0, INT16, "cm/s"),
    ParamSpec("RTL_ALT", 200.0, 300000.0, INT32, "cm"),
)
PLANE = (
    ParamSpec("WP_RADIUS", 1.0, 32767.0, INT16, "m"),
    ParamSpec("NAVL1_PERIOD", 1.0, 60.0, REAL32, "s"),
    ParamSpec("NAVL1_DAMPING", 0.6, 1.0, REAL32),
    ParamSpec("TKOFF_ALT", 0.0, 200.0, INT16, "m"),
)


def stored_value(spec: ParamSpec, value: float) -> float:
    """What AP_Param keeps of a finite value: integer types rounded and clamped to the type."""
    if spec.mav_type in INT_LIMITS:
        lo, hi = INT_LIMITS[spec.mav_type]
        return float(max(lo, min(hi, round(value))))
    return float(value)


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
        self._values = {k: v for k, v in values.items() if k in self.index}
        self._hooks = hooks or {}
        self.version = 0  # counts stores: users cache what they derive from the values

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

    def set(self, name: str, value: float) -> bool:
        """Store a value (GCS_Param.cpp handle_param_set); False for NaN / infinity (dropped)."""
        if not math.isfinite(value):
            return False
        v = stored_value(self.spec(name), value)
        self.version += 1
        hook = self._hooks.get(name)
        if hook is not None:
            hook[1](v)
        else:
            self._values[name] = v
        return True
