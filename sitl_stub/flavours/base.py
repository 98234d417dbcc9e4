"""What a flavour is: one autopilot's GUIDED semantics, mode numbers and vehicle type.

A flavour never touches the network or the clock; it reads a decoded message and calls the
vehicle's narrow guided interface (`GuidedVehicle`). Adding an autopilot face = one new file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_stub.models.fixed_wing import CourseReference

# SET_POSITION_TARGET_* type_mask bits (common.xml POSITION_TARGET_TYPEMASK), as ArduPilot
# groups them (ArduCopter/GCS_MAVLink_Copter.cpp MAVLINK_SET_POS_TYPE_MASK_*).
POS_IGNORE = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
VEL_IGNORE = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
)
ACC_IGNORE = (
    mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
)
FORCE_SET = mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET
Z_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
FAILED = mavlink.MAV_RESULT_FAILED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED


# How the stub flies each mode it knows: CIRCLE and ArduCopter's BRAKE (what MAVSDK's hold()
# selects on Copter) hold position, which for a fixed wing means circling where it is.
# Without pilot sticks ALT_HOLD and POSHOLD hold position as LOITER does.
BEHAVIOUR = {
    "AUTO": "AUTO",
    "GUIDED": "GUIDED",
    "LOITER": "LOITER",
    "RTL": "RTL",
    "CIRCLE": "LOITER",
    "BRAKE": "LOITER",
    "ALT_HOLD": "LOITER",
    "POSHOLD": "LOITER",
    "LAND": "LAND",
    "TAKEOFF": "TAKEOFF",
    "FBWA": "FBWA",
}


def ignores(type_mask: int, bits: int) -> bool:
    """ArduPilot treats a group as ignored when any of its bits is set (`mask & GROUP`)."""
    return bool(type_mask & bits)


@dataclass(frozen=True)
class Command:
    """COMMAND_LONG and COMMAND_INT in one shape, as ArduPilot converts them.

    GCS_Common.cpp try_command_long_as_command_int(): a COMMAND_LONG becomes a COMMAND_INT with
    x/y = param5/param6 * 1e7 and frame MAV_FRAME_GLOBAL; the handlers only see COMMAND_INT.
    """

    command: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: float  # COMMAND_INT x (lat * 1e7 for location commands)
    y: float
    z: float
    frame: int
    is_int: bool


def alt_frame(frame: int) -> str | None:
    """mavlink_coordinate_frame_to_location_alt_frame(): 'amsl', 'home', 'terrain' or None."""
    if frame in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
        return "amsl"
    if frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
        return "home"
    if frame in (mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT):
        return "terrain"
    return None


def finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class GuidedVehicle(Protocol):
    """The part of the vehicle a flavour may use."""

    sysid: int
    mode: str  # a key of the flavour's mode_numbers

    def in_guided(self) -> bool: ...
    def heading(self) -> float: ...
    def position_ned(self) -> tuple[float, float, float]: ...  # north, east, down from home
    def local_from_global(self, lat: float, lon: float) -> tuple[float, float]: ...
    def altitude_from(self, alt: float, frame: str) -> float | None: ...  # model altitude
    def set_mode(self, mode: str) -> bool: ...
    def guided_stop(self, reason: str) -> None: ...
    def guided_velocity(self, north: float, east: float, down: float) -> None: ...
    def guided_goto(self, north: float, east: float, altitude: float | None,
                    radius: float | None = None, direction: int = 1) -> None: ...
    def guided_course(self, direction: float, reference: CourseReference) -> None: ...
    def guided_course_clear(self) -> None: ...
    def guided_airspeed(self, airspeed: float) -> bool: ...
    def guided_altitude(self, altitude: float, rate: float | None = None) -> None: ...
    def change_speed(self, speed_type: int, speed: float) -> bool: ...
    def note_ignored(self, what: str) -> None: ...
    def user_takeoff(self, altitude_above_home: float) -> int: ...


class Flavour(Protocol):
    name: str
    mav_type: int
    # the real autopilot's custom_mode numbers of the modes the stub flies
    mode_numbers: dict[str, int]
    # every mode number the real autopilot has (pymavlink's tables), for "exists but not simulated"
    all_modes: dict[int, str]
    capabilities: int
    has_guided_timeout: bool
    # modes the autopilot refuses to arm in (Mode::allows_arming false)
    not_armable: frozenset[str]

    def handle_position_target_local(self, v: GuidedVehicle, m: mavlink.MAVLink_message) -> None:
        ...

    def handle_position_target_global(self, v: GuidedVehicle, m: mavlink.MAVLink_message) -> None:
        ...

    def handle_command(self, v: GuidedVehicle, c: Command) -> int | None:
        """MAV_RESULT for the commands whose semantics differ per autopilot, None otherwise."""
        ...
