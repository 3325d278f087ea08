"""The vehicle's fence enforcement: where a breach returns to.

Pure (no sockets, no clock). The geometry is :class:`qpsfly.protocol.local_fence.LocalFence`
(shared with ``qpsfly check``); :func:`return_point` is where a breach returns to: the
nearest rally point, else home (ArduCopter's RTL with rally points).
"""

from __future__ import annotations

import numpy as np

from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.protocol.fence import RallyPoint

__all__ = ["return_point"]


def return_point(position_m: np.ndarray, home_m: np.ndarray, rally: tuple[RallyPoint, ...],
                 frame: LocalFrame, home_alt_m: float) -> tuple[np.ndarray, str]:
    """Where a breach returns to: the nearest rally point (horizontally), else home.

    Returns the ENU point (its z: the rally point's altitude above home, AMSL; home's own)
    and a name for the STATUSTEXT.
    """
    best, best_d, name = np.asarray(home_m, float), np.inf, "home"
    for k, r in enumerate(rally):
        p = frame.to_enu(GeoPoint(r.lat_deg, r.lon_deg, home_alt_m + r.alt_m))
        d = float(np.hypot(p[0] - position_m[0], p[1] - position_m[1]))
        if d < best_d:
            best, best_d, name = np.asarray(p, float), d, f"rally point {k}"
    return best, name
