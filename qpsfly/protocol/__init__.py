"""The MAVLink protocol as both ends of the link speak it.

Shared by the ground side (:mod:`qpsfly.mavlink`) and the SITL vehicle (``sim/``), so the two
cannot disagree on a number or an item layout:

* :mod:`qpsfly.protocol.enums` -- frames, commands, modes, mission and landed states, from
  pymavlink's dialect;
* :mod:`qpsfly.protocol.mission_items` -- :class:`MissionItem` (one item as quantised on the
  wire), :func:`plan_to_items` and :func:`decode_route` (the timed-waypoint contract);
* :mod:`qpsfly.protocol.fence` -- geofence and rally points as values and as
  MAV_MISSION_TYPE_FENCE / _RALLY items;
* :mod:`qpsfly.protocol.signing` -- signing key files.

Importing this package selects MAVLink 2 for pymavlink (``MAVLINK20=1``) unless the
environment already chose; it must therefore be imported before ``pymavlink.mavutil``.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")
