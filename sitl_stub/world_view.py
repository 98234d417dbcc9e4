"""What a vehicle sees of the world it flies in: a structural type, so that vehicle.py need not
import world.py (which builds the vehicles) and the two modules form no import cycle.

`World` (world.py) satisfies it without naming it; the vehicle and its mixins (telemetry.py,
commands.py, mission_face.py) use exactly these members.
"""

from __future__ import annotations

import asyncio
from typing import Protocol


class WorldView(Protocol):
    """The shared simulation: clock anchors, the event loop, wind and pace."""

    epoch: float  # unix time of simulation time 0 (SYSTEM_TIME)
    position_rate_hz: float  # default position stream rate (SR0_POSITION)
    speedup: float
    wind: tuple[float, float]  # north, east (m/s, the air mass's velocity)
    loop: asyncio.AbstractEventLoop | None  # set while the world runs

    def wall_time(self) -> float: ...

    def wind_speed(self) -> float: ...

    def wind_direction(self) -> float: ...

    def set_wind_speed(self, speed: float) -> None: ...

    def set_wind_direction(self, from_deg: float) -> None: ...

    def set_speedup(self, speedup: float) -> None: ...
