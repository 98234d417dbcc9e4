"""Single import point for pymavlink inside companion.link.

We always use the MAVLink 2 build of the ardupilotmega dialect
(``pymavlink.dialects.v20.ardupilotmega``).  It emits MAVLink 2 frames and still
parses MAVLink 1 frames, so we never have to set the process-wide ``MAVLINK20``
environment variable that ``mavutil.set_dialect`` reads.
"""

from __future__ import annotations

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

MAVLinkMessage = mavlink2.MAVLink_message

__all__ = ["mavutil", "mavlink2", "MAVLinkMessage"]
