"""Shared test setup.

Test modules import pymavlink directly (dialects, mavutil, mavwp); importing
``qpsfly.mavlink`` first selects MAVLink 2 for all of them, as it does for users, whatever
order pytest collects the modules in.
"""

import qpsfly.mavlink  # noqa: F401  (MAVLINK20=1 before pymavlink.mavutil loads)
