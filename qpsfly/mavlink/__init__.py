"""The ground side of the MAVLink link and the mission codec.

One protocol area per module, after MAVSDK's split:

* :mod:`qpsfly.mavlink.mission_codec` -- Plan <-> MAVLink mission items <-> WPL / .plan files
  (pure, no sockets; the vehicle in ``sim/`` decodes missions with it too).
* :mod:`qpsfly.mavlink.link` -- :class:`MavlinkLink`, the only place with sockets on the
  ground side (heartbeat out, waits for the vehicle, optional signing).
* :mod:`qpsfly.mavlink.mission` -- upload / download / clear / set current.
* :mod:`qpsfly.mavlink.action` -- arm, disarm, modes, takeoff, land, RTL, COMMAND_LONG.
* :mod:`qpsfly.mavlink.offboard` -- SET_POSITION_TARGET_LOCAL_NED streaming of a plan.
* :mod:`qpsfly.mavlink.telemetry` -- subscriptions and wait helpers.
* :mod:`qpsfly.mavlink.fly` -- the ``qpsfly fly`` orchestration.

Importing this package selects MAVLink 2 for pymavlink (``MAVLINK20=1``) unless the
environment already chose; it must therefore be imported before ``pymavlink.mavutil``.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")
