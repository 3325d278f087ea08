"""Terrain-aware return-to-launch altitude (beyond the paper; ArduPilot's terrain RTL).

A plain RTL climbs to a fixed height above home and flies straight back. Over a city that
straight line can cross a roof higher than home plus RTL_ALT. Here the cruise altitude is
the lowest one at which the horizontal leg back to home stays in the planner's free band
over every column it crosses (the same exact supercover :func:`~qpsfly.planning.simplify.
connectable` uses, against M_E'), so a return flown within the tracking bound keeps the
clearance epsilon the mission planned with. The climb is vertical over the current
reference, which is already above its own column.

Pure numpy: the SITL calls :func:`rtl_cruise_altitude` when RTL engages.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qpsfly.planning.grid import SearchGrid
from qpsfly.planning.simplify import segment_cells

__all__ = ["RtlAltitude", "rtl_cruise_altitude"]


@dataclass(frozen=True)
class RtlAltitude:
    """Result of :func:`rtl_cruise_altitude`.

    Attributes
    ----------
    cruise_z_m : float
        Altitude of the return leg, metres (ENU z, AMSL).
    terrain_floor_m : float
        Lowest free altitude over the return corridor, ``max (M_E' + 1/2) D`` over its
        cells, metres; ``-inf`` for an empty corridor.
    terrain_limited : bool
        Whether the terrain, not ``min_z_m``, set the cruise altitude.
    leaves_map : bool
        The corridor crosses cells outside the map; they count as the map's highest column.
    n_cells : int
        Columns the return leg crosses.
    """

    cruise_z_m: float
    terrain_floor_m: float
    terrain_limited: bool
    leaves_map: bool
    n_cells: int


def rtl_cruise_altitude(
    grid: SearchGrid, here_m, home_m, *, min_z_m: float, margin_m: float = 0.0
) -> RtlAltitude:
    """Lowest safe altitude for a straight horizontal return from ``here`` to ``home``.

    Parameters
    ----------
    grid : SearchGrid
        The mission's free space (M_E' per column). Its ceiling is ignored: a return home
        outranks an altitude limit.
    here_m, home_m : array_like, shape (3,)
        Current reference position and home, metres local ENU (only x, y are used).
    min_z_m : float
        Altitude the return must not go below anyway (current altitude, home + RTL_ALT).
    margin_m : float
        Added to the terrain floor, metres.

    Returns
    -------
    RtlAltitude
    """
    here = np.asarray(here_m, dtype=float)
    home = np.asarray(home_m, dtype=float)
    d = grid.resolution_m
    cells = segment_cells(grid, [here[0], here[1], 0.0], [home[0], home[1], 0.0])
    i = cells[:, 0].astype(np.int64) - grid.i0
    j = cells[:, 1].astype(np.int64) - grid.j0
    ny, nx = grid.discrete.shape
    inside = (i >= 0) & (j >= 0) & (i < nx) & (j < ny)
    leaves = bool((~inside).any())
    floors_k = grid.discrete[j[inside], i[inside]].astype(np.float64)
    if leaves:
        floors_k = np.append(floors_k, float(grid.discrete.max()))
    floor_m = (float(floors_k.max()) + 0.5) * d if floors_k.size else -np.inf
    needed = floor_m + margin_m
    cruise = max(float(min_z_m), needed)
    return RtlAltitude(
        cruise_z_m=cruise,
        terrain_floor_m=floor_m,
        terrain_limited=needed > float(min_z_m),
        leaves_map=leaves,
        n_cells=int(cells.shape[0]),
    )
