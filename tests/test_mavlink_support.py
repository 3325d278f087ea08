"""Shared helpers for the ground-link tests (no tests here).

* :func:`free_udp_port`, :class:`LossyRelay` -- from :mod:`qpsfly.testing`;
* :class:`SitlProcess` -- :class:`qpsfly.testing.SitlProcess` run from the repository root;
* :func:`short_plan` -- a 3-waypoint plan starting at the SITL's default home.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import qpsfly.mavlink  # noqa: F401  (MAVLink 2 before pymavlink.mavutil)
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.plan import Plan
from qpsfly.testing.net import free_udp_port
from qpsfly.testing.relay import LossyRelay
from qpsfly.testing.sitl import SitlProcess as _SitlProcess

__all__ = ["PAPER_ORIGIN", "REPO", "SITL_HOME", "LossyRelay", "SitlProcess", "free_udp_port",
           "short_plan"]

REPO = Path(__file__).resolve().parents[1]
#: The SITL's home without --mission/--home (sim.config.DEFAULT_HOME, the paper's start).
SITL_HOME = GeoPoint(32.2318344, -110.9543101, 753.0)
#: The paper's UTM origin.
PAPER_ORIGIN = GeoPoint(32.2333, -110.9504, 0.0)


def short_plan(origin: GeoPoint = SITL_HOME, legs=((6.0, 0.0, 2.0, 5.0), (0.0, 6.0, 0.0, 4.5))
               ) -> Plan:
    """Waypoints from the SITL home by ENU offsets (dx, dy, dz, T) per leg."""
    frame = LocalFrame(origin)
    p = [frame.to_enu(SITL_HOME)]
    t = [0.0]
    for dx, dy, dz, dur in legs:
        p.append(p[-1] + np.array([dx, dy, dz]))
        t.append(t[-1] + dur)
    return Plan(origin=origin, positions_enu=np.array(p), arrival_times_s=np.array(t))


class SitlProcess(_SitlProcess):
    """:class:`qpsfly.testing.SitlProcess` run from the repository root."""

    def __init__(self, port: int, sysid: int, **kwargs) -> None:
        kwargs.setdefault("cwd", REPO)
        super().__init__(port, sysid, **kwargs)
