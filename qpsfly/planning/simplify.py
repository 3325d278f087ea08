"""Exact straight-segment test against the grid, and the greedy path simplification.

``connectable(a, b)`` decides whether the straight segment a -> b stays in the allowed band
of every column it passes over, exactly: the cells its xy-projection meets are enumerated as
a supercover (closed cells, so a segment through a cell corner or along a cell edge meets
every cell that touches it), and inside each such cell the segment's z is linear in the
segment parameter, so its extremes over the cell are at the entry and exit points. The test
``(M_E'(i, j) + 1/2) D <= z <= (ceiling_k(i, j) + 1/2) D`` at those two points is then the
test for the whole piece. No sampling anywhere.

The paper's greedy pass appends the first *non*-connectable index, which leaves a segment
that is not connectable; this one appends the last connectable one instead.

Beyond the paper, :func:`min_time_indices` picks the subset of the chain that minimises the
estimated flight time instead of greedily extending each segment: every leg is a full stop,
so a route with fewer, longer legs is faster even when it is a little longer. It is a
shortest path over the chain's points with an edge i -> j wherever ``connectable`` holds,
weighted by the leg's thrust-limited duration bound (the same bound that seeds
Algorithm 2).

Over all O(N^2) pairs (:func:`min_time_simplify_exact`, kept as the reference) that costs
time quadratic in the path length, times the length of each checked segment. The default
pass (:func:`min_time_simplify`) bounds the predecessors of each point j:

* every chain point within ``window_m`` of arc length before j (so the pass is exact on
  chains shorter than that), and
* the last ``anchors`` waypoints of the best route to j - 1 that lie farther back: the legs
  that may keep growing. Each is tried at every j up to ``dense_m`` of arc length from it,
  and beyond that at ``checkpoints`` points per doubling of the index distance, so a long
  leg costs O(checkpoints log(length)) checks instead of one check per point.

For each j the candidates are tried best first (by their cost to j if the segment were
connectable), and the first one that ``connectable`` accepts is j's best predecessor: the
result is the exact shortest path over the candidate edges, every kept segment passes the
exact test, and the work per point is bounded by the window and, for long legs, by the
logarithm of their length: the pass is near-linear in the path length.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numba
import numpy as np

from qpsfly.planning.grid import SearchGrid
from qpsfly.planning.temporal import SIGMA3_MAX_ACCEL

__all__ = [
    "MIN_TIME_ANCHORS",
    "MIN_TIME_CHECKPOINTS",
    "MIN_TIME_DENSE_M",
    "MIN_TIME_WINDOW_M",
    "MinTimeSimplification",
    "Simplification",
    "connectable",
    "connectable_index",
    "min_time_indices",
    "min_time_simplify",
    "min_time_simplify_exact",
    "segment_cells",
    "simplify_indices",
    "simplify_path",
]

_EPS = 1e-12  # slack for entry/exit parameters of a cell only touched at one point
_ROW_SLACK = 1e-9  # index units: far above the rounding of v0 + dv t on any map

#: Arc length (m) before a chain point within which every point is a candidate predecessor.
MIN_TIME_WINDOW_M = 200.0
#: Waypoints of the best route so far that stay candidates beyond the window.
MIN_TIME_ANCHORS = 2
#: Arc length (m) from an anchor up to which it is tried at every point.
MIN_TIME_DENSE_M = 500.0
#: Beyond MIN_TIME_DENSE_M, points per doubling of the index distance at which an anchor is
#: tried.
MIN_TIME_CHECKPOINTS = 128


class Simplification(str, Enum):
    """How the A* node chain becomes straight legs."""

    MIN_TIME = "min_time"  # least total thrust-limited leg time (:func:`min_time_indices`)
    GREEDY = "greedy"  # the paper's pass, corrected (:func:`simplify_indices`)


@numba.njit(cache=True)
def _clip(p0, dp, lo, hi):
    """Parameter interval of p0 + t dp (t in [0, 1]) inside [lo, hi]; (1, 0) if empty."""
    if dp == 0.0:
        if lo <= p0 <= hi:
            return 0.0, 1.0
        return 1.0, 0.0
    t0 = (lo - p0) / dp
    t1 = (hi - p0) / dp
    if t0 > t1:
        t0, t1 = t1, t0
    return max(t0, 0.0), min(t1, 1.0)


# One explicit signature: Python callers pass a bool and nested jitted callers a literal
# False, which would otherwise compile (and cache) this function twice.
_SEGMENT_OK_SIG = numba.types.Tuple((numba.types.boolean, numba.types.int64))(
    numba.types.Array(numba.types.int32, 2, "C", readonly=True),
    numba.types.Array(numba.types.int32, 2, "C", readonly=True),
    numba.types.int64,
    numba.types.int64,
    numba.types.Array(numba.types.float64, 1, "A", readonly=True),
    numba.types.Array(numba.types.float64, 1, "A", readonly=True),
    numba.types.Array(numba.types.float64, 2, "A"),
    numba.types.boolean,
)


@numba.njit(_SEGMENT_OK_SIG, cache=True)
def _segment_ok(discrete, ceiling, i0, j0, a, b, out_cells, want_cells):
    """Core of :func:`connectable`; a, b in index units (x / D). Optionally lists cells.

    Returns (ok, n_cells). With ``want_cells``, the supercover's cells (i, j) and the
    segment's z range over each are written to out_cells (rows i, j, zmin, zmax) until it
    is full.
    """
    ny, nx = discrete.shape
    u0, v0, z0 = a[0], a[1], a[2]
    du, dv, dz = b[0] - u0, b[1] - v0, b[2] - z0
    umin, umax = min(u0, b[0]), max(u0, b[0])
    ci_lo = math.ceil(umin - 0.5)
    ci_hi = math.floor(umax + 0.5)
    n = 0
    ok = True
    for ci in range(ci_lo, ci_hi + 1):
        ta, tb = _clip(u0, du, ci - 0.5, ci + 0.5)
        if ta > tb:
            # Rounding at a column touched in a single point: take that point.
            if ta - tb > _EPS:
                continue
            ta = tb = 0.5 * (ta + tb)
        va, vb = v0 + dv * ta, v0 + dv * tb
        # the candidate rows widened by a rounding's worth: va and vb are computed, and a
        # row touched in one point (a corner) may round out of the range; the clip below
        # decides, as for a column
        vlo, vhi = min(va, vb) - _ROW_SLACK, max(va, vb) + _ROW_SLACK
        for cj in range(math.ceil(vlo - 0.5), math.floor(vhi + 0.5) + 1):
            sa, sb = _clip(v0, dv, cj - 0.5, cj + 0.5)
            ra, rb = max(ta, sa), min(tb, sb)
            if ra > rb:
                if ra - rb > _EPS:
                    continue
                ra = rb = 0.5 * (ra + rb)
            za, zb = z0 + dz * ra, z0 + dz * rb
            zlo, zhi = min(za, zb), max(za, zb)
            ii, jj = ci - i0, cj - j0
            if want_cells and n < out_cells.shape[0]:
                out_cells[n, 0] = ci
                out_cells[n, 1] = cj
                out_cells[n, 2] = zlo
                out_cells[n, 3] = zhi
            n += 1
            if ii < 0 or jj < 0 or ii >= nx or jj >= ny or zlo < discrete[jj, ii] + 0.5 or zhi > ceiling[jj, ii] + 0.5:
                ok = False
            if not ok and not want_cells:
                return False, n
    return ok, n


@numba.njit(cache=True)
def _simplify(discrete, ceiling, i0, j0, pts):
    """Greedy pass over points (index units): indices of the kept points."""
    n = pts.shape[0]
    keep = np.empty(n, dtype=np.int64)
    keep[0] = 0
    m = 1
    anchor = 0
    last_ok = 0
    dummy = np.empty((0, 4))
    idx = 1
    while idx < n:
        ok, _ = _segment_ok(discrete, ceiling, i0, j0, pts[anchor], pts[idx], dummy, False)
        if ok:
            last_ok = idx
            idx += 1
        elif last_ok == anchor:
            # Not even the next raw point connects: keep it and go on (reported by caller).
            keep[m] = idx
            m += 1
            anchor = idx
            last_ok = idx
            idx += 1
        else:
            keep[m] = last_ok
            m += 1
            anchor = last_ok
    if keep[m - 1] != n - 1:
        keep[m] = n - 1
        m += 1
    return keep[:m]


@numba.njit(cache=True)
def _leg_time_bound(a, b, D, accel_thrust, g, accel_factor):
    """Thrust-limited sigma_3 duration of the leg a -> b (index units); inf if impossible.

    Same model as ``qpsfly.planning.temporal.thrust_lower_bound_s``.
    """
    dx, dy, dz = (b[0] - a[0]) * D, (b[1] - a[1]) * D, (b[2] - a[2]) * D
    length = math.sqrt(dx * dx + dy * dy + dz * dz)
    if length == 0.0:
        return 0.0
    uz = abs(dz) / length
    allow = math.sqrt(max(accel_thrust * accel_thrust - g * g * (1.0 - uz * uz), 0.0)) - g * uz
    if allow <= 0.0:
        return math.inf
    if uz > 0.0:
        allow = min(allow, g / uz)
    return math.sqrt(accel_factor * length / allow)


@numba.njit(cache=True)
def _min_time(discrete, ceiling, i0, j0, pts, D, accel_thrust, g, accel_factor, stats):
    """Shortest path over the chain's points, edges = connectable pairs, cost = leg bound.

    All O(N^2) pairs (the reference). stats[0] += connectable calls, stats[1] += cells.
    """
    n = pts.shape[0]
    cost = np.full(n, np.inf)
    prev = np.full(n, -1, dtype=np.int64)
    cost[0] = 0.0
    dummy = np.empty((0, 4))
    for j in range(1, n):
        for i in range(j - 1, -1, -1):
            if not np.isfinite(cost[i]):
                continue
            t = _leg_time_bound(pts[i], pts[j], D, accel_thrust, g, accel_factor)
            c = cost[i] + t
            if c >= cost[j]:
                continue
            ok, cells = _segment_ok(discrete, ceiling, i0, j0, pts[i], pts[j], dummy, False)
            stats[0] += 1
            stats[1] += cells
            if ok:
                cost[j] = c
                prev[j] = i
    return _backtrack(prev, n), cost[n - 1]


@numba.njit(cache=True)
def _backtrack(prev, n):
    """Indices from 0 to n - 1 along prev (a leading index != 0 if n - 1 is unreached)."""
    m = 0
    k = n - 1
    out = np.empty(n, dtype=np.int64)
    while k >= 0:
        out[m] = k
        m += 1
        k = prev[k]
    return out[:m][::-1].copy()


@numba.njit(cache=True, inline="always")
def _first(keys, idx, a, b):
    """Heap entry a comes out before entry b: smaller key, then the later chain point."""
    return keys[a] < keys[b] or (keys[a] == keys[b] and idx[a] > idx[b])


@numba.njit(cache=True)
def _push(keys, idx, size, key, i):
    """Binary min-heap of (key, chain index) in two arrays; returns the new size."""
    keys[size] = key
    idx[size] = i
    pos = size
    while pos > 0:
        parent = (pos - 1) >> 1
        if not _first(keys, idx, pos, parent):
            break
        keys[pos], keys[parent] = keys[parent], keys[pos]
        idx[pos], idx[parent] = idx[parent], idx[pos]
        pos = parent
    return size + 1


@numba.njit(cache=True)
def _pop(keys, idx, size):
    """Remove the root (read it first); returns the new size."""
    size -= 1
    keys[0] = keys[size]
    idx[0] = idx[size]
    pos = 0
    while True:
        c = 2 * pos + 1
        if c >= size:
            break
        if c + 1 < size and _first(keys, idx, c + 1, c):
            c += 1
        if not _first(keys, idx, c, pos):
            break
        keys[pos], keys[c] = keys[c], keys[pos]
        idx[pos], idx[c] = idx[c], idx[pos]
        pos = c
    return size


@numba.njit(cache=True)
def _min_time_window(discrete, ceiling, i0, j0, pts, D, accel_thrust, g, accel_factor,
                     window_m, anchors, dense_m, checkpoints, stats):
    """:func:`_min_time` over the bounded candidate edges of :func:`min_time_simplify`."""
    n = pts.shape[0]
    arc = np.zeros(n)
    for k in range(1, n):
        d0 = pts[k, 0] - pts[k - 1, 0]
        d1 = pts[k, 1] - pts[k - 1, 1]
        d2 = pts[k, 2] - pts[k - 1, 2]
        arc[k] = arc[k - 1] + D * math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    cost = np.full(n, np.inf)
    prev = np.full(n, -1, dtype=np.int64)
    cost[0] = 0.0
    dummy = np.empty((0, 4))
    keys = np.empty(n + anchors + 1)
    idx = np.empty(n + anchors + 1, dtype=np.int64)
    lo = 0
    for j in range(1, n):
        while lo < j - 1 and arc[j] - arc[lo] > window_m:
            lo += 1
        size = 0
        for i in range(lo, j):
            if np.isfinite(cost[i]):
                t = _leg_time_bound(pts[i], pts[j], D, accel_thrust, g, accel_factor)
                if np.isfinite(t):
                    size = _push(keys, idx, size, cost[i] + t, i)
        a = prev[j - 1]
        found = 0
        while a >= 0 and found < anchors:
            if a < lo:
                found += 1
                d = j - a
                step = 1
                if arc[j] - arc[a] > dense_m:
                    p = 1
                    while 2 * p <= d:
                        p *= 2
                    step = max(1, p // checkpoints)
                if d % step == 0:
                    t = _leg_time_bound(pts[a], pts[j], D, accel_thrust, g, accel_factor)
                    if np.isfinite(t):
                        size = _push(keys, idx, size, cost[a] + t, a)
            a = prev[a]
        while size > 0:
            key = keys[0]
            i = idx[0]
            size = _pop(keys, idx, size)
            ok, cells = _segment_ok(discrete, ceiling, i0, j0, pts[i], pts[j], dummy, False)
            stats[0] += 1
            stats[1] += cells
            if ok:
                cost[j] = key
                prev[j] = i
                break
    return _backtrack(prev, n), cost[n - 1]


@numba.njit(cache=True)
def _bound_sum(pts, keep, D, accel_thrust, g, accel_factor):
    total = 0.0
    for m in range(keep.shape[0] - 1):
        total += _leg_time_bound(pts[keep[m]], pts[keep[m + 1]], D, accel_thrust, g,
                                 accel_factor)
    return total


@dataclass(frozen=True)
class MinTimeSimplification:
    """A min-time simplification and what it cost.

    Attributes
    ----------
    indices : ndarray of int64, shape (M,)
        Kept chain points, increasing, first 0 and last N - 1.
    bound_s : float
        Sum of the kept legs' thrust-limited sigma_3 duration bounds, seconds.
    connectable_calls : int
        Segments checked with the exact ``connectable`` test.
    cells_checked : int
        Grid cells those checks visited (the work of the pass).
    exact : bool
        Whether the pass considered every pair of chain points.
    """

    indices: np.ndarray
    bound_s: float
    connectable_calls: int
    cells_checked: int
    exact: bool


def _chain_units(points_units) -> np.ndarray:
    units = np.ascontiguousarray(points_units, dtype=np.float64)
    if units.ndim != 2 or units.shape[1] != 3 or units.shape[0] < 2:
        raise ValueError(f"need at least 2 points of 3 coordinates, got {units.shape}")
    return units


def _finish(grid, units, keep, total, stats, accel, exact) -> MinTimeSimplification:
    consts = (float(grid.resolution_m), float(accel[0]), float(accel[1]),
              float(SIGMA3_MAX_ACCEL))
    if keep[0] != 0 or not np.isfinite(total):
        # A raw edge of the chain is not connectable: fall back to the greedy pass, whose
        # caller reports the offending segment.
        keep = simplify_indices(grid, units)
        total = float(_bound_sum(units, keep, *consts))
    return MinTimeSimplification(keep, float(total), int(stats[0]), int(stats[1]), exact)


def min_time_simplify(grid: SearchGrid, points_units, *, accel_thrust_m_s2: float,
                      gravity_m_s2: float, window_m: float = MIN_TIME_WINDOW_M,
                      anchors: int = MIN_TIME_ANCHORS, dense_m: float = MIN_TIME_DENSE_M,
                      checkpoints: int = MIN_TIME_CHECKPOINTS) -> MinTimeSimplification:
    """Minimum-estimated-time simplification, linear in the length of the chain.

    The shortest path (sum of the legs' thrust-limited duration bounds) over the chain's
    points with the bounded candidate edges of the module docstring, each checked with the
    exact ``connectable`` test before it is used.

    Parameters
    ----------
    grid : SearchGrid
    points_units : array_like, shape (N, 3)
        The chain (true start, A* nodes, true goal) in index units (x / D); consecutive
        points must be connectable.
    accel_thrust_m_s2 : float
        4 b s_max^2 / m, the largest specific thrust.
    gravity_m_s2 : float
    window_m : float
        Arc length, metres, before each point within which every chain point is a candidate
        predecessor; ``inf`` makes the pass exact (and quadratic).
    anchors : int
        Waypoints of the best route so far kept as candidates beyond the window.
    dense_m : float
        Arc length, metres, from an anchor up to which it is tried at every point.
    checkpoints : int
        Beyond ``dense_m``, points per doubling of the index distance at which an anchor is
        tried.

    Returns
    -------
    MinTimeSimplification
    """
    units = _chain_units(points_units)
    if not (window_m > 0 and dense_m >= 0 and anchors >= 0 and checkpoints >= 1):
        raise ValueError("need window_m > 0, dense_m >= 0, anchors >= 0, checkpoints >= 1")
    stats = np.zeros(2, dtype=np.int64)
    accel = (float(accel_thrust_m_s2), float(gravity_m_s2))
    keep, total = _min_time_window(
        grid.discrete, grid.ceiling_k, grid.i0, grid.j0, units, float(grid.resolution_m),
        accel[0], accel[1], float(SIGMA3_MAX_ACCEL), float(min(window_m, 1e300)),
        int(anchors), float(min(dense_m, 1e300)), int(checkpoints), stats)
    return _finish(grid, units, keep, total, stats, accel, exact=math.isinf(window_m))


def min_time_simplify_exact(grid: SearchGrid, points_units, *, accel_thrust_m_s2: float,
                            gravity_m_s2: float) -> MinTimeSimplification:
    """The reference: the same shortest path over all O(N^2) pairs of the chain.

    Parameters as :func:`min_time_simplify`. Its time grows with the square of the chain's
    length (times the checked segments' lengths); for tests and benchmarks.
    """
    units = _chain_units(points_units)
    stats = np.zeros(2, dtype=np.int64)
    accel = (float(accel_thrust_m_s2), float(gravity_m_s2))
    keep, total = _min_time(grid.discrete, grid.ceiling_k, grid.i0, grid.j0, units,
                            float(grid.resolution_m), accel[0], accel[1],
                            float(SIGMA3_MAX_ACCEL), stats)
    return _finish(grid, units, keep, total, stats, accel, exact=True)


def min_time_indices(grid: SearchGrid, points_units, *, accel_thrust_m_s2: float,
                     gravity_m_s2: float) -> np.ndarray:
    """Indices of :func:`min_time_simplify` with its default bounds.

    Parameters
    ----------
    grid : SearchGrid
    points_units : array_like, shape (N, 3)
        The chain (true start, A* nodes, true goal) in index units (x / D); consecutive
        points must be connectable.
    accel_thrust_m_s2 : float
        4 b s_max^2 / m, the largest specific thrust.
    gravity_m_s2 : float

    Returns
    -------
    ndarray of int64, shape (M,)
        Indices of the kept points, increasing, first 0 and last N - 1. Every kept segment
        is connectable; on chains shorter than MIN_TIME_WINDOW_M the sum of the legs'
        thrust-limited duration bounds is minimal over all such subsets of the chain.
    """
    return min_time_simplify(grid, points_units, accel_thrust_m_s2=accel_thrust_m_s2,
                             gravity_m_s2=gravity_m_s2).indices


def _to_units(grid: SearchGrid, p) -> np.ndarray:
    return np.asarray(p, dtype=np.float64) / grid.resolution_m


def connectable(grid: SearchGrid, a_m, b_m) -> bool:
    """Whether the straight segment a -> b (metres, local ENU) stays in the allowed band.

    Parameters
    ----------
    grid : SearchGrid
    a_m, b_m : array_like, shape (3,)
        Segment ends, metres.
    """
    ok, _ = _segment_ok(
        grid.discrete,
        grid.ceiling_k,
        grid.i0,
        grid.j0,
        _to_units(grid, a_m),
        _to_units(grid, b_m),
        np.empty((0, 4)),
        False,
    )
    return bool(ok)


def connectable_index(grid: SearchGrid, a_index, b_index) -> bool:
    """:func:`connectable` between two grid nodes, in exact index units."""
    ok, _ = _segment_ok(
        grid.discrete,
        grid.ceiling_k,
        grid.i0,
        grid.j0,
        np.asarray(a_index, dtype=np.float64),
        np.asarray(b_index, dtype=np.float64),
        np.empty((0, 4)),
        False,
    )
    return bool(ok)


def segment_cells(grid: SearchGrid, a_m, b_m) -> np.ndarray:
    """The supercover of a -> b with the segment's height range over each cell.

    Returns
    -------
    ndarray, shape (n, 4)
        Rows (i, j, zmin_m, zmax_m).
    """
    a, b = _to_units(grid, a_m), _to_units(grid, b_m)
    cap = int(4 * (abs(b[0] - a[0]) + abs(b[1] - a[1])) + 16)
    out = np.empty((cap, 4))
    _, n = _segment_ok(grid.discrete, grid.ceiling_k, grid.i0, grid.j0, a, b, out, True)
    cells = out[: min(n, cap)].copy()
    cells[:, 2:] *= grid.resolution_m
    return cells


def simplify_path(grid: SearchGrid, points_m) -> np.ndarray:
    """Greedy simplification: keep a point only where the straight line from the last kept
    point to the next one is not connectable.

    Parameters
    ----------
    grid : SearchGrid
    points_m : array_like, shape (N, 3)
        A chain whose consecutive points are connectable (true start, A* nodes, true goal),
        metres.

    Returns
    -------
    ndarray, shape (M, 3)
        The kept points (first and last always kept), metres.
    """
    pts = np.ascontiguousarray(points_m, dtype=np.float64)
    return pts[simplify_indices(grid, pts / grid.resolution_m)]


def simplify_indices(grid: SearchGrid, points_units) -> np.ndarray:
    """:func:`simplify_path` on points in index units (x / D, exact for grid nodes).

    Returns
    -------
    ndarray of int64, shape (M,)
        Indices of the kept points, increasing, first 0 and last N - 1.
    """
    units = np.ascontiguousarray(points_units, dtype=np.float64)
    if units.ndim != 2 or units.shape[1] != 3 or units.shape[0] < 2:
        raise ValueError(f"need at least 2 points of 3 coordinates, got {units.shape}")
    return _simplify(grid.discrete, grid.ceiling_k, grid.i0, grid.j0, units)
