"""The geofence as obstacle space: columns the planner may not enter, and the ceiling.

A column (i, j) of the search grid holds every point whose Eq. F index is (i, j): the cell
box ``[iD - D/2, iD + D/2) x [jD - D/2, jD + D/2)`` in local ENU. With the clearance
r = epsilon + delta, the column is *blocked* (no free k: ``ceiling_k = M_E' - 1``) unless
every point of its box is

* at least r from every exclusion zone (circle: ``|box - c| >= R + r``; polygon: the box
  centre outside and the box at least r from the polygon's boundary), and
* at least r inside every inclusion zone (circle: the box's farthest point within R - r of
  the centre; polygon: the box centre inside and the box at least r from the boundary),

computed exactly on the boxes (box-point and box-segment distances, no sampling). A fence
ceiling C (m AMSL) caps every column at ``ceiling_k = floor((C - r)/D - 1/2)``, so the top of
the free band ``(ceiling_k + 1/2) D`` is at most C - r. Every point of a connectable
segment lies in a free column and band (:mod:`qpsfly.planning.simplify`), hence at least
r from every exclusion zone, r inside the inclusion boundary and r below the ceiling.

Zone vertices and centres go to the mission's local ENU (UTM) frame; polygon edges are
straight there and circle radii are UTM metres (the UTM scale error, below 0.04 %, is far
below the grid's resolution at city scale).
"""

from __future__ import annotations

import math

import numpy as np

from qpsfly.errors import PlanningError
from qpsfly.frames import LocalFrame
from qpsfly.planning.grid import SearchGrid
from qpsfly.protocol.fence import Fence, FenceZone

__all__ = ["apply_fence", "fence_blocked_columns", "fence_ceiling_k"]


def _box_point_distance(cx, cy, h, px, py):
    """Nearest and farthest distance from axis-aligned boxes (centres cx, cy, half side h)
    to the point (px, py)."""
    ax, ay = np.abs(cx - px), np.abs(cy - py)
    near = np.hypot(np.maximum(ax - h, 0.0), np.maximum(ay - h, 0.0))
    far = np.hypot(ax + h, ay + h)
    return near, far


def _point_segment_distance(px, py, a, b):
    d = b - a
    denom = float(d @ d)
    if denom == 0.0:
        return np.hypot(px - a[0], py - a[1])
    u = np.clip(((px - a[0]) * d[0] + (py - a[1]) * d[1]) / denom, 0.0, 1.0)
    return np.hypot(px - (a[0] + u * d[0]), py - (a[1] + u * d[1]))


def _box_segment_distance(cx, cy, h, a, b):
    """Distance from each box to the segment a-b (0 where they meet), exact: for disjoint
    convex sets the minimum is between a vertex of one and the other."""
    # Liang-Barsky: does the segment meet the closed box?
    d = b - a
    t0 = np.zeros_like(cx)
    t1 = np.ones_like(cx)
    hit = np.ones(cx.shape, dtype=bool)
    for k, c in ((0, cx), (1, cy)):
        lo, hi = c - h, c + h
        if d[k] == 0.0:
            hit &= (lo <= a[k]) & (a[k] <= hi)
        else:
            ta, tb = (lo - a[k]) / d[k], (hi - a[k]) / d[k]
            t0 = np.maximum(t0, np.minimum(ta, tb))
            t1 = np.minimum(t1, np.maximum(ta, tb))
    hit &= t0 <= t1
    dist = np.minimum(_box_point_distance(cx, cy, h, a[0], a[1])[0],
                      _box_point_distance(cx, cy, h, b[0], b[1])[0])
    for sx in (-h, h):
        for sy in (-h, h):
            dist = np.minimum(dist, _point_segment_distance(cx + sx, cy + sy, a, b))
    return np.where(hit, 0.0, dist)


def _inside_polygon(px, py, verts):
    """Even-odd rule for the points (px, py) in the polygon ``verts`` (n, 2)."""
    inside = np.zeros(px.shape, dtype=bool)
    n = len(verts)
    for k in range(n):
        (xa, ya), (xb, yb) = verts[k], verts[(k + 1) % n]
        crosses = (ya > py) != (yb > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = xa + (py - ya) * (xb - xa) / (yb - ya)
        inside ^= crosses & (px < x_at)
    return inside


def fence_blocked_columns(grid: SearchGrid, fence: Fence, frame: LocalFrame,
                          clearance_m: float) -> np.ndarray:
    """Boolean (ny, nx): True where a column is closer than ``clearance_m`` to an
    exclusion zone or to the outside of an inclusion zone (see the module docstring)."""
    if not (math.isfinite(clearance_m) and clearance_m > 0):
        raise PlanningError(f"fence clearance must be > 0 m, got {clearance_m!r}")
    r = float(clearance_m)
    ny, nx = grid.shape
    D = grid.resolution_m
    h = D / 2.0
    cx, cy = np.meshgrid((np.arange(nx) + grid.i0) * D, (np.arange(ny) + grid.j0) * D)
    blocked = np.zeros((ny, nx), dtype=bool)
    for circle in fence.circles:
        px, py, _ = frame.geodetic_to_enu(circle.center_deg[0], circle.center_deg[1], 0.0)
        near, far = _box_point_distance(cx, cy, h, float(px), float(py))
        if circle.zone is FenceZone.EXCLUSION:
            blocked |= near < circle.radius_m + r
        else:
            blocked |= far > circle.radius_m - r
    for poly in fence.polygons:
        lat, lon = np.array(poly.vertices_deg).T
        x, y, _ = frame.geodetic_to_enu(lat, lon, np.zeros_like(lat))
        verts = np.column_stack([x, y])
        edge = np.full((ny, nx), np.inf)
        for k in range(len(verts)):
            edge = np.minimum(edge, _box_segment_distance(cx, cy, h, verts[k],
                                                          verts[(k + 1) % len(verts)]))
        inside = _inside_polygon(cx, cy, verts)
        near_edge = edge < r
        if poly.zone is FenceZone.EXCLUSION:
            blocked |= inside | near_edge
        else:
            blocked |= ~inside | near_edge
    return blocked


def fence_ceiling_k(fence: Fence, resolution_m: float, clearance_m: float) -> int | None:
    """The highest k whose band top ``(k + 1/2) D`` is at most ceiling - clearance."""
    if fence.ceiling_m is None:
        return None
    return math.floor((fence.ceiling_m - clearance_m) / resolution_m - 0.5)


def apply_fence(grid: SearchGrid, fence: Fence, frame: LocalFrame,
                clearance_m: float) -> SearchGrid:
    """``grid`` with the fence's blocked columns and ceiling (unchanged without a fence)."""
    if not fence.has_zones and fence.ceiling_m is None:
        return grid
    blocked = fence_blocked_columns(grid, fence, frame, clearance_m) if fence.has_zones \
        else None
    return grid.restricted(blocked, fence_ceiling_k(fence, grid.resolution_m, clearance_m))
