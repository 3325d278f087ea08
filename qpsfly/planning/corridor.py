"""Search grids over a tiled map: a corridor around the start-goal line, widened on demand.

A city map does not fit in memory as M_E' (4 bytes a cell, 3.6 GB for 30 km x 30 km at
1 m), and a mission needs only the ground near its line. :func:`corridor_grid` builds the
:class:`~qpsfly.planning.grid.SearchGrid` of the cells whose centres lie within
``half_width_m`` of the start-goal segment (horizontally): it reads (and expands, through
:class:`~qpsfly.terrain.tiled.TiledLayers`) only the map tiles that meet the corridor, and
marks every other cell of the corridor's bounding box as a blocked column (no free k), as a
geofence would. :func:`plan_in_corridor` searches that grid and doubles the width while A*
finds the goal unreachable inside the corridor or the path it found runs
along the corridor's edge (some node next to a cell the corridor left out) and is longer
than the search's own bound allows (w times the straight start-goal distance, which bounds
the optimum over the whole map from below): the corridor may then have shaped the path, not
the terrain. It stops when the corridor holds the whole map, when A* ran out of its node
budget (a wider corridor needs more nodes, not fewer), and before a corridor whose box
would exceed :data:`MAX_CORRIDOR_CELLS` cells. Only A* is repeated: the simplification and
the timing run once, on the final grid.

Memory is that of the corridor's bounding box (about 9 bytes a cell: M_E', the ceiling, the
blocked mask), not of the map.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from qpsfly.errors import PlanningError
from qpsfly.planning.grid import SearchGrid, index_of_point

__all__ = ["CORRIDOR_HALF_WIDTH_M", "CorridorGrid", "corridor_grid", "plan_in_corridor"]

#: Default half width of the first corridor, metres (a 1 km wide corridor).
CORRIDOR_HALF_WIDTH_M = 500.0

#: Widening stops before a corridor whose bounding box exceeds this many cells (about 9
#: bytes a cell: 1.8 GB).
MAX_CORRIDOR_CELLS = 200_000_000



@dataclass(frozen=True)
class CorridorGrid:
    """A search grid restricted to a corridor.

    Attributes
    ----------
    grid : SearchGrid
        Over the corridor's bounding box (clipped to the map); cells outside the corridor
        and cells without data are blocked columns.
    half_width_m : float
        The corridor's half width, metres.
    covers_map : bool
        Whether every map cell lies in the corridor (widening cannot help).
    tiles_read : int
        Map tiles read (and expanded) for it.
    """

    grid: SearchGrid
    half_width_m: float
    covers_map: bool
    tiles_read: int


def _segment_distance(x, y, a, b) -> np.ndarray:
    """Horizontal distance (metres) of points (x, y) to the segment a-b (each (2,))."""
    ab = b - a
    den = float(ab @ ab)
    if den == 0.0:
        return np.hypot(x - a[0], y - a[1])
    t = np.clip(((x - a[0]) * ab[0] + (y - a[1]) * ab[1]) / den, 0.0, 1.0)
    return np.hypot(x - (a[0] + t * ab[0]), y - (a[1] + t * ab[1]))


def _corridor_rows(a, b, hw: float, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where each horizontal line y of ``ys`` (m,) crosses the capsule of points within
    ``hw`` of the segment a-b: (x_lo, x_hi), each (m,), +inf / -inf where it misses.

    The capsule is convex, so each line meets it in one interval: the union of the
    intervals it cuts from the two end discs and from the rectangle between them."""
    lo = np.full(ys.shape, np.inf)
    hi = np.full(ys.shape, -np.inf)
    for c in (a, b):
        dy = ys - c[1]
        reach = np.sqrt(np.maximum(hw * hw - dy * dy, 0.0))
        on = np.abs(dy) <= hw
        lo = np.where(on, np.minimum(lo, c[0] - reach), lo)
        hi = np.where(on, np.maximum(hi, c[0] + reach), hi)
    ab = b - a
    length = float(np.hypot(*ab))
    if length > 0.0:
        n = np.array([-ab[1], ab[0]]) / length * hw
        corners = [a + n, b + n, b - n, a - n]
        for p, q in zip(corners, corners[1:] + corners[:1]):
            if p[1] == q[1]:
                on = ys == p[1]
                lo = np.where(on, np.minimum(lo, min(p[0], q[0])), lo)
                hi = np.where(on, np.maximum(hi, max(p[0], q[0])), hi)
                continue
            t = (ys - p[1]) / (q[1] - p[1])
            on = (t >= 0.0) & (t <= 1.0)
            x = p[0] + t * (q[0] - p[0])
            lo = np.where(on, np.minimum(lo, x), lo)
            hi = np.where(on, np.maximum(hi, x), hi)
    return lo, hi


def corridor_grid(
    layers,
    start_m,
    goal_m,
    half_width_m: float,
    *,
    max_altitude_agl_m: float | None = None,
) -> CorridorGrid:
    """The SearchGrid of the cells within ``half_width_m`` of the start-goal segment.

    Parameters
    ----------
    layers : qpsfly.terrain.tiled.TiledLayers
        The tiled map with the mission's clearance.
    start_m, goal_m : array_like, shape (3,)
        True start and goal, metres ENU.
    half_width_m : float
        Corridor half width, metres (> 0).
    max_altitude_agl_m : float, optional
        The ceiling above M, as :meth:`SearchGrid.build`.

    Returns
    -------
    CorridorGrid
    """
    tiled = layers.tiled
    d = layers.resolution
    start = np.asarray(start_m, dtype=float).reshape(3)
    goal = np.asarray(goal_m, dtype=float).reshape(3)
    a, b = start[:2], goal[:2]
    hw = float(half_width_m)
    if not (math.isfinite(hw) and hw > 0):
        raise PlanningError(f"corridor half width must be > 0 metres, got {half_width_m!r}")
    xmin, ymin = min(a[0], b[0]) - hw, min(a[1], b[1]) - hw
    xmax, ymax = max(a[0], b[0]) + hw, max(a[1], b[1]) + hw
    i_lo = max(tiled.i0, math.floor(xmin / d + 0.5))
    j_lo = max(tiled.j0, math.floor(ymin / d + 0.5))
    i_hi = min(tiled.i0 + tiled.nx, math.floor(xmax / d + 0.5) + 1)
    j_hi = min(tiled.j0 + tiled.ny, math.floor(ymax / d + 0.5) + 1)
    if i_lo >= i_hi or j_lo >= j_hi:
        si, gi = index_of_point(start, d), index_of_point(goal, d)
        raise PlanningError(f"start {si[:2]} and goal {gi[:2]} are outside the map")
    half_diag = tiled.block * d / math.sqrt(2.0)
    read = set()

    def want(tx: int, ty: int) -> bool:
        ti_lo, ti_hi, tj_lo, tj_hi = tiled.tile_cells(tx, ty)
        cx, cy = 0.5 * (ti_lo + ti_hi - 1) * d, 0.5 * (tj_lo + tj_hi - 1) * d
        near = float(_segment_distance(np.array(cx), np.array(cy), a, b)) <= hw + half_diag
        if near:
            read.add((tx, ty))
        return near

    discrete = layers.window("discrete", i_lo, i_hi, j_lo, j_hi, want=want)
    no_data = np.iinfo(np.int32).max
    # a cell is in the corridor iff its centre (i D, j D) is: one interval of i per row
    blocked = np.ones(discrete.shape, dtype=bool)
    x_lo, x_hi = _corridor_rows(a, b, hw, np.arange(j_lo, j_hi, dtype=np.float64) * d)
    first = np.clip(np.ceil(x_lo / d), i_lo, i_hi).astype(np.int64) - i_lo
    last = np.clip(np.floor(x_hi / d) + 1, i_lo, i_hi).astype(np.int64) - i_lo
    for r in np.flatnonzero(last > first):
        blocked[r, first[r]:last[r]] = False
    blocked |= discrete == no_data
    if blocked.all():
        raise PlanningError("the corridor holds no map cell with data")
    # (in place and without boolean-indexed copies: the box can be 10^8 cells)
    floor_max = int(np.max(discrete, where=~blocked, initial=np.iinfo(np.int32).min))
    np.putmask(discrete, blocked, np.int32(floor_max))
    if max_altitude_agl_m is not None:
        elevation = layers.window("elevation", i_lo, i_hi, j_lo, j_hi, want=want)
        ceiling = np.floor((elevation.astype(np.float64) + float(max_altitude_agl_m)) / d)
        del elevation
        big = np.iinfo(np.int32).max // 4
        ceiling = np.clip(np.where(np.isfinite(ceiling), ceiling, -big), -big, big)
        ceiling = ceiling.astype(np.int32)
        has_ceiling = True
    else:
        # The top layer of SearchGrid.build, raised to the endpoints as the planner would.
        top = max(floor_max + 1, index_of_point(start, d)[2], index_of_point(goal, d)[2])
        ceiling = np.full(discrete.shape, top, dtype=np.int32)
        has_ceiling = False
    np.putmask(ceiling, blocked, np.int32(floor_max - 1))
    for arr in (discrete, ceiling, blocked):
        arr.setflags(write=False)
    grid = SearchGrid(discrete, ceiling, int(i_lo), int(j_lo), float(d), has_ceiling,
                      blocked, None)
    corners = np.array([[tiled.i0, tiled.j0], [tiled.i0 + tiled.nx - 1, tiled.j0],
                        [tiled.i0, tiled.j0 + tiled.ny - 1],
                        [tiled.i0 + tiled.nx - 1, tiled.j0 + tiled.ny - 1]], dtype=float) * d
    covers = bool(np.all(_segment_distance(corners[:, 0], corners[:, 1], a, b) <= hw))
    return CorridorGrid(grid, hw, covers, len(read))


def path_meets_edge(grid: SearchGrid, path, start_m, goal_m, half_width_m: float,
                    map_contains: Callable) -> bool:
    """Whether a grid path (N, 3) passes next to a map cell the corridor left out."""
    p = np.asarray(path, dtype=np.int64)
    d = grid.resolution_m
    start = np.asarray(start_m, dtype=float)[:2]
    goal = np.asarray(goal_m, dtype=float)[:2]
    offsets = np.array([(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1)], dtype=np.int64)
    ni = (p[:, 0][:, None] + offsets[None, :, 0]).ravel()
    nj = (p[:, 1][:, None] + offsets[None, :, 1]).ravel()
    in_map = np.asarray(map_contains(ni, nj))
    outside = _segment_distance(ni * d, nj * d, start, goal) > half_width_m
    return bool(np.any(in_map & outside))


class _AlongEdge(Exception):
    """The path found runs along the corridor's edge (raised through the planner)."""


def plan_in_corridor(
    layers,
    start_m,
    goal_m,
    search: Callable,
    *,
    half_width_m: float = CORRIDOR_HALF_WIDTH_M,
    max_altitude_agl_m: float | None = None,
    restrict: Callable[[SearchGrid], SearchGrid] | None = None,
    progress: Callable[[str, float], None] | None = None,
    suboptimality: float = 1.0,
):
    """Plan in a corridor, doubling its width until the corridor no longer shapes the path.

    Parameters
    ----------
    layers : qpsfly.terrain.tiled.TiledLayers
    start_m, goal_m : array_like, shape (3,)
        True start and goal, metres ENU.
    search : callable(SearchGrid, check_search) -> SpatialPlan
        The spatial planner (:func:`~qpsfly.planning.planner.plan_spatial`), which must call
        ``check_search(AStarResult)`` after its A* (before any further work) and raise
        :class:`~qpsfly.planning.planner.SearchFailed` when A* exhausts the grid. Its other
        errors (the node budget spent among them) are not the corridor's doing and pass
        through unchanged.
    half_width_m : float
        Half width of the first corridor, metres.
    max_altitude_agl_m : float, optional
    restrict : callable(SearchGrid) -> SearchGrid, optional
        Applied to each corridor grid before the search (the geofence).
    progress : callable(stage, fraction), optional
    suboptimality : float
        The search's own bound w on its path cost over the optimum (weighted A*: w; plain
        A*: 1). A path along the corridor's edge is still kept when its length is at most
        w times the straight start-goal distance: no path over the whole map is shorter
        than that distance, so the search of the whole map could not promise more.

    Returns
    -------
    (SpatialPlan, SearchGrid, CorridorGrid)
        The plan, the grid it was made on and the corridor that grid came from.
    """
    from qpsfly.planning.planner import SearchFailed

    hw = float(half_width_m)
    while True:
        corridor = corridor_grid(layers, start_m, goal_m, hw,
                                 max_altitude_agl_m=max_altitude_agl_m)
        grid = corridor.grid if restrict is None else restrict(corridor.grid)
        if progress is not None:
            ny, nx = grid.shape
            progress(f"corridor {2 * hw:g} m wide: {corridor.tiles_read} tiles, "
                     f"{nx} x {ny} cells", 0.0)

        def check(result, grid=grid, corridor=corridor) -> None:
            if corridor.covers_map or not path_meets_edge(
                    grid, result.path, start_m, goal_m, corridor.half_width_m,
                    layers.contains_index):
                return
            ends = np.asarray(result.path, dtype=float)[[0, -1]]
            straight_m = float(np.linalg.norm(ends[1] - ends[0])) * grid.resolution_m
            if result.length_m > suboptimality * straight_m * (1.0 + 1e-12):
                raise _AlongEdge

        try:
            spatial = search(grid, check)
        except _AlongEdge:
            hw = _wider(layers, start_m, goal_m, hw, "the path A* found runs along the "
                        "corridor's edge")
            continue
        except SearchFailed as exc:
            if corridor.covers_map or not _endpoints_free(grid, start_m, goal_m):
                raise
            hw = _wider(layers, start_m, goal_m, hw, str(exc))
            continue
        return spatial, grid, corridor


def _wider(layers, start_m, goal_m, hw: float, why: str) -> float:
    """The doubled half width, unless its corridor's box would exceed MAX_CORRIDOR_CELLS."""
    t, d = layers.tiled, layers.resolution
    a = np.asarray(start_m, dtype=float)[:2]
    b = np.asarray(goal_m, dtype=float)[:2]
    wide = 2.0 * hw
    nx = min(t.nx, (abs(b[0] - a[0]) + 2 * wide) / d + 1)
    ny = min(t.ny, (abs(b[1] - a[1]) + 2 * wide) / d + 1)
    if nx * ny > MAX_CORRIDOR_CELLS:
        raise PlanningError(
            f"{why} in a {2 * hw:g} m corridor, and a {2 * wide:g} m one would need "
            f"{nx * ny / 1e6:.0f} M cells (> {MAX_CORRIDOR_CELLS / 1e6:.0f} M)")
    return wide


def _endpoints_free(grid: SearchGrid, start_m, goal_m) -> bool:
    """Both endpoints are free nodes (else no corridor width can help)."""
    si = grid.index_of(start_m)
    gi = grid.index_of(goal_m)
    if not grid.has_ceiling:
        grid = grid.with_top(max(si[2], gi[2]))
    return grid.is_free(*si) and grid.is_free(*gi)
