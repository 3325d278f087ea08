"""The ground side of the MAVLink link and the mission codec.

One protocol area per module, after MAVSDK's split:

* :mod:`qpsfly.mavlink.link` -- :class:`MavlinkLink`, the only place with sockets on the
  ground side (heartbeat out, waits for the vehicle, optional signing).
* :mod:`qpsfly.mavlink.mission` -- upload / download / clear / set current.
* :mod:`qpsfly.mavlink.action` -- arm, disarm, modes, takeoff, land, RTL, COMMAND_LONG.
* :mod:`qpsfly.mavlink.offboard` -- SET_POSITION_TARGET_LOCAL_NED streaming of a plan.
* :mod:`qpsfly.mavlink.telemetry` -- subscriptions and wait helpers.

Mission items, enums and signing keys live in :mod:`qpsfly.protocol`, shared with the
vehicle; importing this package imports that one first, which selects MAVLink 2.
"""

from __future__ import annotations

import qpsfly.protocol  # noqa: F401  (MAVLINK20=1 before pymavlink.mavutil loads)
