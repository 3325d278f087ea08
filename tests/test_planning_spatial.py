"""Spatial planning on real maps: LAS files written by laspy -> qpsfly.terrain.build_map,
and hypothesis random building fields through ElevationMap.from_elevation.

Independent checks: exact segment-box distance and dense-sample distance to the DSM cell
boxes, a vectorised all-cells band check for ``connectable``, scipy's Dijkstra on the
explicit 26-connected graph for optimality, and the pure-Python Algorithm 1 as an oracle of
the numba search.
"""

from __future__ import annotations

import itertools
import math
import pickle

import laspy
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from qpsfly.errors import PlanningError
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.planning.astar import BudgetExhausted, Weighting, astar, neighbour_offsets
from qpsfly.planning.astar_reference import astar_reference
from qpsfly.planning.grid import SearchGrid
from qpsfly.planning.planner import plan_spatial, search_grid_for
from qpsfly.planning.simplify import connectable, connectable_index, segment_cells
from qpsfly.terrain import ElevationMap, build_map

ORIGIN = GeoPoint(32.2333, -110.9504, 0.0)


# -- scenes written as real LAS files ----------------------------------------------------------


def scene_heights(rng: np.random.Generator, nx: int, ny: int, n_buildings: int,
                  keep_clear: list[tuple[int, int]]) -> np.ndarray:
    """Ground at ~700 m with a slope, plus rectangular buildings away from keep_clear cells."""
    jj, ii = np.mgrid[0:ny, 0:nx]
    h = 700.0 + 0.02 * ii + 0.01 * jj
    for _ in range(n_buildings):
        w, d = rng.integers(3, max(4, nx // 4), size=2)
        x0, y0 = rng.integers(0, nx - w), rng.integers(0, ny - d)
        if any(x0 - 3 <= ci <= x0 + w + 3 and y0 - 3 <= cj <= y0 + d + 3 for ci, cj in keep_clear):
            continue
        h[y0:y0 + d, x0:x0 + w] = np.maximum(h[y0:y0 + d, x0:x0 + w],
                                             700.0 + rng.uniform(4.0, 30.0))
    return h


def write_scene_las(path, frame: LocalFrame, heights: np.ndarray, i0: int, j0: int,
                    D: float) -> None:
    """Four returns per cell (inside the cell) at the cell's height, in UTM (EPSG of frame)."""
    ny, nx = heights.shape
    jj, ii = np.mgrid[0:ny, 0:nx]
    xs, ys, zs = [], [], []
    for du, dv in ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)):
        xs.append(((ii + i0) + du) * D)
        ys.append(((jj + j0) + dv) * D)
        zs.append(heights)
    e0, n0 = frame.origin_utm
    x = np.concatenate([a.ravel() for a in xs]) + e0
    y = np.concatenate([a.ravel() for a in ys]) + n0
    z = np.concatenate([a.ravel() for a in zs])
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.add_crs(frame.crs)
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array([np.floor(x.min()), np.floor(y.min()), 0.0])
    las = laspy.LasData(header)
    las.x, las.y, las.z = x, y, z
    las.classification = np.full(x.size, 6, dtype=np.uint8)
    las.write(str(path))


def las_scene(tmp_path, seed: int, nx: int = 70, ny: int = 60, D: float = 1.0,
              clearance: float = 1.0, n_buildings: int = 25):
    """(ElevationMap, frame, start, goal) of a seeded LAS scene, built by build_map."""
    rng = np.random.default_rng(seed)
    frame = LocalFrame(ORIGIN)
    i0, j0 = -20, -15
    s_cell, g_cell = (3, 3), (nx - 4, ny - 4)
    heights = scene_heights(rng, nx, ny, n_buildings, [s_cell, g_cell])
    path = tmp_path / f"scene{seed}.las"
    write_scene_las(path, frame, heights, i0, j0, D)
    area = ((i0 - 0.4) * D, (j0 - 0.4) * D, (i0 + nx - 0.6) * D, (j0 + ny - 0.6) * D)
    emap = build_map([path], frame, resolution=D, clearance=clearance, bounds_enu=area)
    start = np.array([(i0 + s_cell[0] + 0.2) * D, (j0 + s_cell[1] - 0.3) * D,
                      heights[s_cell[1], s_cell[0]] + 2.6])
    goal = np.array([(i0 + g_cell[0] - 0.1) * D, (j0 + g_cell[1] + 0.35) * D,
                     heights[g_cell[1], g_cell[0]] + 3.1])
    return emap, frame, start, goal, heights


# -- independent geometry --------------------------------------------------------------------


def dsm_boxes(emap) -> tuple[np.ndarray, np.ndarray]:
    """Cell boxes of the DSM: lo (n, 3) with z = -inf, hi (n, 3) with z = M."""
    ny, nx = emap.elevation.shape
    D = emap.resolution
    jj, ii = np.mgrid[0:ny, 0:nx]
    cx, cy = (ii + emap.i0).ravel() * D, (jj + emap.j0).ravel() * D
    lo = np.stack([cx - D / 2, cy - D / 2, np.full(cx.shape, -np.inf)], axis=1)
    hi = np.stack([cx + D / 2, cy + D / 2, emap.elevation.ravel().astype(float)], axis=1)
    return lo, hi


def exact_segment_box_distance(a, b, lo, hi) -> np.ndarray:
    """Exact distance from segment a-b to each box [lo, hi] (n boxes), vectorised.

    The squared distance is convex and piecewise quadratic in the segment parameter t, with
    breaks where a coordinate crosses a face; on each piece it is minimised in closed form.
    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    n = lo.shape[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        brk = np.concatenate([(lo - a) / d, (hi - a) / d], axis=1)  # (n, 6)
    brk = np.where(np.isfinite(brk), brk, 0.0)
    cand = np.sort(np.concatenate([np.zeros((n, 1)), np.ones((n, 1)), np.clip(brk, 0, 1)], 1), 1)

    def f(t):  # squared distance at parameters t (n, m)
        p = a[None, None, :] + t[..., None] * d[None, None, :]
        e = np.maximum(np.maximum(lo[:, None, :] - p, 0.0), p - hi[:, None, :])
        return (e * e).sum(-1)

    best = f(cand).min(axis=1)
    left, right = cand[:, :-1], cand[:, 1:]
    mid = 0.5 * (left + right)
    p = a[None, None, :] + mid[..., None] * d[None, None, :]
    below = p < lo[:, None, :]
    above = p > hi[:, None, :]
    # e_c(t) = alpha + beta t on the piece
    lo_f = np.where(np.isfinite(lo), lo, 0.0)[:, None, :]
    hi_f = hi[:, None, :]
    alpha = np.where(below, lo_f - a, np.where(above, a - hi_f, 0.0))
    beta = np.where(below, -d, np.where(above, d, 0.0)) * np.ones_like(alpha)
    num = (alpha * beta).sum(-1)
    den = (beta * beta).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        tstar = np.where(den > 0, -num / den, mid)
    tstar = np.clip(tstar, left, right)
    best = np.minimum(best, f(tstar).min(axis=1))
    return np.sqrt(best)


def sampled_min_distance(a, b, lo, hi, spacing: float) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(2, math.ceil(np.linalg.norm(b - a) / spacing) + 1)
    pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    best = np.inf
    for chunk in np.array_split(pts, max(1, n // 200)):
        e = np.maximum(np.maximum(lo[None] - chunk[:, None], 0.0), chunk[:, None] - hi[None])
        best = min(best, float(np.sqrt((e * e).sum(-1)).min()))
    return best


def assert_collision_free(emap, waypoints, clearance, tol=1e-6):
    lo, hi = dsm_boxes(emap)
    for a, b in itertools.pairwise(waypoints):
        exact = exact_segment_box_distance(a, b, lo, hi).min()
        sampled = sampled_min_distance(a, b, lo, hi, emap.resolution / 10)
        assert exact >= clearance - tol, (a, b, exact)
        assert sampled >= exact - 1e-9  # samples can only be farther than the exact minimum
        assert sampled >= clearance - tol


def band_check_all_cells(grid: SearchGrid, a_u, b_u) -> bool:
    """connectable by brute force over ALL columns: clip the segment against each closed
    cell box (Liang-Barsky, vectorised) and test z at the clipped ends."""
    ny, nx = grid.shape
    jj, ii = np.mgrid[0:ny, 0:nx]
    ci, cj = (ii + grid.i0).ravel().astype(float), (jj + grid.j0).ravel().astype(float)
    a_u, b_u = np.asarray(a_u, float), np.asarray(b_u, float)
    d = b_u - a_u
    t0, t1 = np.zeros(ci.size), np.ones(ci.size)
    for c, lo_c in ((0, ci - 0.5), (1, cj - 0.5)):
        hi_c = lo_c + 1.0
        if d[c] == 0.0:
            inside = (lo_c <= a_u[c]) & (a_u[c] <= hi_c)
            t0 = np.where(inside, t0, 2.0)
        else:
            ta, tb = (lo_c - a_u[c]) / d[c], (hi_c - a_u[c]) / d[c]
            t0 = np.maximum(t0, np.minimum(ta, tb))
            t1 = np.minimum(t1, np.maximum(ta, tb))
    hit = t0 <= t1 + 1e-12
    za, zb = a_u[2] + d[2] * t0[hit], a_u[2] + d[2] * np.minimum(t1[hit], 1.0)
    zlo, zhi = np.minimum(za, zb), np.maximum(za, zb)
    disc = grid.discrete.ravel()[hit]
    ceil = grid.ceiling_k.ravel()[hit]
    # Cells of the segment's bbox that are outside the map would be reported by connectable;
    # the callers keep segments inside the map.
    return bool(np.all(zlo >= disc + 0.5) and np.all(zhi <= ceil + 0.5))


def dijkstra_length(grid: SearchGrid, start, goal) -> float:
    """Shortest 26-connected path (same free-node and corner rules), scipy Dijkstra."""
    ny, nx = grid.shape
    kmin = int(grid.discrete.min()) + 1
    kmax = int(grid.ceiling_k.max())
    nk = kmax - kmin + 1
    disc, ceil = grid.discrete.astype(np.int64), grid.ceiling_k.astype(np.int64)
    K = np.arange(kmin, kmax + 1)[:, None, None]
    free = (K > disc[None]) & (K <= ceil[None])  # [k, j, i]
    idx = np.arange(free.size).reshape(free.shape)
    rows, cols, w = [], [], []
    kk, jj, ii = np.nonzero(free)
    for di, dj, dk in neighbour_offsets():
        ni, nj, nk2 = ii + di, jj + dj, kk + dk
        ok = (ni >= 0) & (ni < nx) & (nj >= 0) & (nj < ny) & (nk2 >= 0) & (nk2 < nk)
        ok[ok] &= free[nk2[ok], nj[ok], ni[ok]]
        if di and dj:
            z2 = 2 * (kk + kmin) + dk
            for ci, cj in ((ni, jj), (ii, nj)):
                good = np.zeros_like(ok)
                good[ok] = (2 * disc[cj[ok], ci[ok]] + 1 <= z2[ok]) & (
                    z2[ok] <= 2 * ceil[cj[ok], ci[ok]] + 1)
                ok &= good
        rows.append(idx[kk[ok], jj[ok], ii[ok]])
        cols.append(idx[nk2[ok], nj[ok], ni[ok]])
        w.append(np.full(int(ok.sum()), math.sqrt(di * di + dj * dj + dk * dk)))
    graph = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(free.size, free.size)).tocsr()
    s = idx[start[2] - kmin, start[1] - grid.j0, start[0] - grid.i0]
    g = idx[goal[2] - kmin, goal[1] - grid.j0, goal[0] - grid.i0]
    dist = dijkstra(graph, indices=s)
    return float(dist[g]) * grid.resolution_m


# -- LAS-based maps ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("las")
    return [las_scene(tmp, seed) for seed in (1, 2, 3)]


def test_las_plans_are_collision_free_and_end_at_the_true_endpoints(scenes):
    for emap, _frame, start, goal, _h in scenes:
        grid = search_grid_for(emap)
        sp = plan_spatial(grid, start, goal, weight=1.1)
        wp = sp.waypoints_m
        np.testing.assert_array_equal(wp[0], start)
        np.testing.assert_array_equal(wp[-1], goal)
        assert len(wp) >= 2 and len(wp) <= len(sp.grid_path) + 2
        assert_collision_free(emap, wp, emap.clearance)
        # The simplification keeps the path no longer than the raw node chain.
        raw = np.vstack([start, sp.grid_path * emap.resolution, goal])
        assert sp.length_m <= np.linalg.norm(np.diff(raw, axis=0), axis=1).sum() + 1e-9
        # Every kept segment is connectable and the map is honoured at every node.
        for a, b in itertools.pairwise(wp):
            assert connectable(grid, a, b)
        for i, j, k in sp.grid_path:
            assert k > emap.discrete[j - emap.j0, i - emap.i0]


def test_las_numba_search_equals_straightforward_algorithm_1(scenes):
    for emap, _frame, start, goal, _h in scenes[:2]:
        grid = search_grid_for(emap)
        si, gi = grid.index_of(start), grid.index_of(goal)
        grid = grid.with_top(max(si[2], gi[2]))
        for w, how in ((1.0, "conventional"), (1.1, "conventional"), (1.5, "paper")):
            fast = astar(grid, si, gi, weight=w, weighting=how)
            slow = astar_reference(grid, si, gi, weight=w, weighting=how)
            np.testing.assert_array_equal(fast.path, slow.path)
            assert fast.expansions == slow.expansions
            assert fast.nodes == slow.nodes


def test_las_paper_weighting_reproduces_plain_astar_length(scenes):
    for emap, _frame, start, goal, _h in scenes:
        grid = search_grid_for(emap)
        si, gi = grid.index_of(start), grid.index_of(goal)
        grid = grid.with_top(max(si[2], gi[2]))
        plain = astar(grid, si, gi, weight=1.0)
        paper = astar(grid, si, gi, weight=1.1, weighting=Weighting.PAPER)
        weighted = astar(grid, si, gi, weight=1.1)
        assert paper.length_m == pytest.approx(plain.length_m, rel=1e-12)
        assert plain.length_m <= weighted.length_m <= 1.1 * plain.length_m + 1e-9
        assert weighted.expansions < plain.expansions  # the point of w > 1


def test_las_plain_astar_is_optimal_against_dijkstra(tmp_path):
    emap, _frame, start, goal, _h = las_scene(tmp_path, 7, nx=30, ny=26, n_buildings=10)
    grid = search_grid_for(emap)
    si, gi = grid.index_of(start), grid.index_of(goal)
    grid = grid.with_top(max(si[2], gi[2]) + 1)
    res = astar(grid, si, gi, weight=1.0)
    assert res.length_m == pytest.approx(dijkstra_length(grid, si, gi), rel=1e-12)


def test_ceiling_keeps_path_low_and_unreachable_goal_is_an_error(tmp_path):
    emap, _frame, start, goal, _heights = las_scene(tmp_path, 4, nx=50, ny=40, n_buildings=15)
    grid = SearchGrid.from_map(emap, max_altitude_agl_m=4.0)
    sp = plan_spatial(grid, start, goal, weight=1.1)
    D = emap.resolution
    for i, j, k in sp.grid_path:
        assert k * D <= emap.elevation[j - emap.j0, i - emap.i0] + 4.0
    for a, b in zip(sp.waypoints_m[:-1], sp.waypoints_m[1:]):
        for ci, cj, zlo, zhi in segment_cells(grid, a, b):
            top = grid.ceiling_k[int(cj) - grid.j0, int(ci) - grid.i0]
            assert zhi <= (top + 0.5) * D + 1e-9
    assert_collision_free(emap, sp.waypoints_m, emap.clearance)

    # A wall across the whole map, far higher than the ceiling lets anyone climb.
    walled = np.array(emap.elevation, dtype=float)
    mid = walled.shape[1] // 2
    walled[:, mid - 1:mid + 1] = 800.0
    wall_map = ElevationMap.from_elevation(walled, emap.i0, emap.j0, D, emap.clearance)
    wall_grid = SearchGrid.from_map(wall_map, max_altitude_agl_m=4.0)
    with pytest.raises(PlanningError, match="unreachable under the max_altitude_agl ceiling"):
        plan_spatial(wall_grid, start, goal, weight=1.1)


def test_endpoint_errors_and_budget(scenes):
    emap, _frame, start, goal, _h = scenes[0]
    grid = search_grid_for(emap)
    D = emap.resolution
    outside = np.array([(emap.i0 - 5) * D, start[1], start[2]])
    with pytest.raises(PlanningError, match="start .* outside the map"):
        plan_spatial(grid, outside, goal)
    with pytest.raises(PlanningError, match="goal .* outside the map"):
        plan_spatial(grid, start, goal + np.array([0.0, 500.0, 0.0]))
    j, i = np.unravel_index(np.argmax(emap.elevation), emap.elevation.shape)
    inside_building = np.array([(i + emap.i0) * D, (j + emap.j0) * D,
                                float(emap.elevation[j, i]) + 0.2])
    with pytest.raises(PlanningError, match="goal .* expanded obstacle space"):
        plan_spatial(grid, start, inside_building)
    with pytest.raises(PlanningError, match="node budget of 500 nodes exhausted"):
        plan_spatial(grid, start, goal, node_budget=500)
    with pytest.raises(PlanningError, match="same point"):
        plan_spatial(grid, start, start)


def budget_error(grid, si, gi, budget, weight):
    with pytest.raises(BudgetExhausted) as info:
        astar(grid, si, gi, weight=weight, node_budget=budget)
    return info.value


@pytest.mark.parametrize("weight", [1.0, 2.0])
def test_budget_exhausted_is_one_line_with_the_search_figures(scenes, weight):
    emap, _frame, start, goal, _h = scenes[0]
    grid = search_grid_for(emap)
    si, gi = grid.index_of(start), grid.index_of(goal)
    grid = grid.with_top(max(si[2], gi[2]))
    full = astar(grid, si, gi, weight=weight)
    straight = emap.resolution * math.dist(si, gi)
    closest = []
    for budget in (40, full.nodes // 4, full.nodes // 2, full.nodes - 1):
        err = budget_error(grid, si, gi, budget, weight)
        assert isinstance(err, PlanningError)
        msg = str(err)
        assert "\n" not in msg
        assert msg.startswith(f"A* node budget of {budget} nodes exhausted after "
                              f"{err.expansions} expansions: ")
        assert f"the closest node expanded is {err.closest_m:.1f} m from the goal" in msg
        assert f"{straight:.1f} m in a straight line from the start" in msg
        assert err.node_budget == budget and err.nodes == budget
        assert err.straight_m == pytest.approx(straight, rel=1e-12)
        assert 0 < err.expansions <= budget < full.nodes
        # In metres, not in weighted heuristic units: never farther than the start.
        assert 0.0 < err.closest_m <= straight + 1e-9
        closest.append(err.closest_m)
    again = pickle.loads(pickle.dumps(err))  # e.g. out of a process pool
    assert type(again) is BudgetExhausted and str(again) == str(err)
    assert again.closest_m == err.closest_m
    # More budget, a longer prefix of the same search: it gets at least as close.
    assert all(b <= a for a, b in itertools.pairwise(closest))
    assert closest[-1] < closest[0]


def test_budget_exhausted_through_the_cli_is_one_line(tmp_path, capsys):
    from test_planning_cli import las_mission

    from qpsfly.app.cli import main

    mission = las_mission(tmp_path, extra="[planner]\nnode_budget = 300", name="tiny")
    code = main(["plan", str(mission), "-o", str(tmp_path / "plan.json")])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("qpsfly: error:")]
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert "A* node budget of 300 nodes exhausted after" in lines[0]
    assert "% of the way" in lines[0]


def test_no_corner_cutting_through_a_diagonal_gap():
    # Two free columns touching only at a corner between two tall blocks: the diagonal edge
    # passes exactly through the shared corner, at the blocks' tops.
    elev = np.full((4, 4), 0.0)
    disc = np.full((4, 4), 0, dtype=np.int32)
    disc[1, 2] = disc[2, 1] = 10  # blocks at (i=2, j=1) and (i=1, j=2)
    grid = SearchGrid.build(disc, 0, 0, 1.0, elevation=elev, top_k=20)
    assert not connectable_index(grid, (1, 1, 3), (2, 2, 3))
    assert not connectable(grid, (1.0, 1.0, 3.0), (2.0, 2.0, 3.0))
    assert connectable_index(grid, (1, 1, 11), (2, 2, 11))  # above the blocks: fine
    res = astar(grid, (1, 1, 3), (2, 2, 3), weight=1.0)
    steps = np.diff(res.path, axis=0)
    for (i, j, k), (di, dj, dk) in zip(res.path[:-1], steps):
        if di and dj:  # any diagonal move must clear both corner columns
            z2 = 2 * k + dk
            assert z2 >= 2 * disc[j, i + di] + 1 and z2 >= 2 * disc[j + dj, i] + 1
    for a, b in zip(res.path[:-1], res.path[1:]):
        assert connectable_index(grid, a, b)
    # Around the blocks along the free border: 6 axis steps (no diagonal is allowed next
    # to a block corner); the independent Dijkstra agrees.
    assert res.length_m == pytest.approx(6.0)
    assert res.length_m == pytest.approx(dijkstra_length(grid, (1, 1, 3), (2, 2, 3)))


def test_supercover_lists_corner_cells_and_respects_half_heights():
    disc = np.zeros((5, 5), dtype=np.int32)
    grid = SearchGrid.build(disc, 0, 0, 1.0, top_k=10)
    cells = segment_cells(grid, (0.0, 0.0, 1.0), (2.0, 2.0, 1.0))
    got = {(int(c[0]), int(c[1])) for c in cells}
    # Through the corners at (0.5, 0.5) and (1.5, 1.5): all 4 cells around each.
    assert {(0, 1), (1, 0), (1, 2), (2, 1), (0, 0), (1, 1), (2, 2)} <= got
    disc2 = disc.copy()
    disc2[2, 3] = 2  # M_E' = 2: band starts at z = 2.5
    grid2 = SearchGrid.build(disc2, 0, 0, 1.0, top_k=10)
    # Climbing from (3, 0, 2) to (3, 4, 3): at the cell (3, 2) the segment spans z in
    # [2.375, 2.625]: the low end is under 2.5, so not connectable ...
    assert not connectable_index(grid2, (3, 0, 2), (3, 4, 3))
    # ... while k = 3 -> 3 stays at z = 3 >= 2.5.
    assert connectable_index(grid2, (3, 0, 3), (3, 4, 3))
    # A segment leaving the map is never connectable.
    assert not connectable(grid2, (1.0, 1.0, 5.0), (7.0, 1.0, 5.0))


# -- hypothesis: random building fields ------------------------------------------------------


@st.composite
def building_fields(draw):
    nx = draw(st.integers(8, 22))
    ny = draw(st.integers(8, 22))
    seed = draw(st.integers(0, 2**31 - 1))
    D = draw(st.sampled_from([0.5, 1.0, 2.0]))
    clearance = draw(st.floats(0.2, 2.0))
    rng = np.random.default_rng(seed)
    elev = 100.0 + rng.uniform(0.0, 1.0, size=(ny, nx))
    for _ in range(rng.integers(0, 8)):
        w, d = rng.integers(1, max(2, nx // 2)), rng.integers(1, max(2, ny // 2))
        x0, y0 = rng.integers(0, nx - w + 1), rng.integers(0, ny - d + 1)
        elev[y0:y0 + d, x0:x0 + w] += rng.uniform(1.0, 12.0)
    emap = ElevationMap.from_elevation(elev, -3, 5, D, clearance)

    agl = draw(st.one_of(st.none(), st.floats(-0.5, 10.0).map(lambda a: clearance + D + a)))
    top = np.full(emap.discrete.shape, 10**6) if agl is None else np.floor(
        (emap.elevation.astype(float) + agl) / D)

    def endpoint():
        # A free node's neighbourhood (within the ceiling when the column has room).
        ci, cj = rng.integers(0, nx), rng.integers(0, ny)
        lo = int(emap.discrete[cj, ci]) + 1
        hi = max(lo, min(lo + 2, int(top[cj, ci])))
        k = int(rng.integers(lo, hi + 1))
        x = (ci - 3 + rng.uniform(-0.49, 0.49)) * D
        y = (cj + 5 + rng.uniform(-0.49, 0.49)) * D
        z = (k + rng.uniform(-0.49, 0.49)) * D
        return np.array([x, y, z])

    start, goal = endpoint(), endpoint()
    w = draw(st.floats(1.0, 2.5))
    return emap, start, goal, w, agl


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(building_fields())
def test_random_fields_plan_properties(case):
    emap, start, goal, w, agl = case
    if np.array_equal(start, goal):
        return
    grid = SearchGrid.from_map(emap, max_altitude_agl_m=agl)
    si, gi = grid.index_of(start), grid.index_of(goal)
    try:
        sp = plan_spatial(grid, start, goal, weight=w)
    except PlanningError as exc:
        # Only with a ceiling, and then truly: an endpoint above it, or no path at all.
        assert agl is not None
        if "above the max_altitude_agl ceiling" in str(exc):
            event("endpoint above the ceiling")
            assert not (grid.is_free(*si) and grid.is_free(*gi))
        else:
            event("unreachable under the ceiling")
            assert "unreachable under the max_altitude_agl ceiling" in str(exc)
            assert dijkstra_length(grid, si, gi) == np.inf
        return
    event("planned" + (" under a ceiling" if agl is not None else ""))
    np.testing.assert_array_equal(sp.waypoints_m[0], start)
    np.testing.assert_array_equal(sp.waypoints_m[-1], goal)
    assert_collision_free(emap, sp.waypoints_m, emap.clearance)
    for a, b in zip(sp.waypoints_m[:-1], sp.waypoints_m[1:]):
        assert band_check_all_cells(grid.with_top(int(grid.ceiling_k.max()) + 3),
                                    a / emap.resolution, b / emap.resolution)
    g2 = grid.with_top(max(si[2], gi[2]))
    slow = astar_reference(g2, si, gi, weight=w)
    np.testing.assert_array_equal(sp.grid_path, slow.path)
    assert sp.search.expansions == slow.expansions
    plain = astar(g2, si, gi, weight=1.0)
    paper = astar(g2, si, gi, weight=w, weighting=Weighting.PAPER)
    assert paper.length_m == pytest.approx(plain.length_m, rel=1e-12, abs=1e-12)
    assert sp.search.length_m <= w * plain.length_m + 1e-9
    assert plain.length_m == pytest.approx(dijkstra_length(g2, si, gi), rel=1e-12, abs=1e-12)


@pytest.mark.parametrize(("a", "b"), [
    # found by the property test below: the segment ends on a cell corner, and v0 + dv t
    # at its end rounds just past the row it touches there
    ((11.593288323584641, -0.6952941331244753, 6.0), (12.5, 1.5, 5.0)),
    ((2.0227243748925394, -1.017247167435029, 4.5), (5.5, 1.5, 2.5)),
    ((4.734651319939612, -0.7742922696606178, 3.5), (3.5, 3.5, 6.5)),
])
def test_a_segment_ending_on_a_corner_sees_the_cell_it_touches_there(a, b):
    nx, ny = 12, 10
    disc = np.zeros((ny, nx), dtype=np.int32)
    grid = SearchGrid.build(disc, 2, -1, 1.0, top_k=8)
    assert connectable_index(grid, a, b)
    # each of the four cells around the corner b (columns u -+ 0.5, rows v -+ 0.5), raised
    # above the segment, blocks it
    for ci, cj in itertools.product((b[0] - 0.5, b[0] + 0.5), (b[1] - 0.5, b[1] + 0.5)):
        high = disc.copy()
        high[round(cj) - (-1), round(ci) - 2] = 8  # row cj - j0, column ci - i0
        high_grid = SearchGrid.build(high, 2, -1, 1.0, top_k=9)
        assert not band_check_all_cells(high_grid, a, b)
        assert not connectable_index(high_grid, a, b), (ci, cj)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_connectable_equals_brute_force_over_all_cells(seed):
    rng = np.random.default_rng(seed)
    nx, ny = 12, 10
    disc = rng.integers(0, 6, size=(ny, nx)).astype(np.int32)
    if rng.uniform() < 0.5:
        ceiling = disc + rng.integers(1, 6, size=disc.shape).astype(np.int32)
        grid = SearchGrid(disc, ceiling, 2, -1, 1.0, True)
    else:
        grid = SearchGrid.build(disc, 2, -1, 1.0, top_k=8)

    def point():
        # Half of the points on the node lattice or on cell corners: the exact corner cases.
        kind = rng.integers(0, 3)
        u = rng.uniform(2 - 0.5, 2 + nx - 0.5)
        v = rng.uniform(-1 - 0.5, -1 + ny - 0.5)
        if kind == 1:
            u, v = float(rng.integers(2, 2 + nx)), float(rng.integers(-1, -1 + ny))
        elif kind == 2:
            u = float(rng.integers(2, 2 + nx - 1)) + 0.5
            v = float(rng.integers(-1, -1 + ny - 1)) + 0.5
        z = float(rng.integers(0, 9)) + rng.choice([0.0, 0.5, rng.uniform()])
        return np.array([u, v, z])

    for _ in range(20):
        a, b = point(), point()
        assert connectable_index(grid, a, b) == band_check_all_cells(grid, a, b), (a, b)


def test_collision_checks_catch_a_straight_line_through_buildings(scenes):
    # The checker itself must be able to fail: the straight start-goal line of a scene with
    # buildings in the way comes closer than r, and both distance methods agree on it.
    emap, _frame, start, goal, heights = scenes[0]
    lo, hi = dsm_boxes(emap)
    low = np.array([start[0], start[1], 700.0])
    high = np.array([goal[0], goal[1], 702.0])
    exact = exact_segment_box_distance(low, high, lo, hi).min()
    sampled = sampled_min_distance(low, high, lo, hi, emap.resolution / 10)
    assert exact == 0.0 and sampled == 0.0
    grid = search_grid_for(emap)
    assert not connectable(grid, start, goal)
    # A point 0.5 m over a flat roof centre: exact distance 0.5 both ways.
    j, i = np.unravel_index(np.argmax(heights), heights.shape)
    top = float(emap.elevation[j, i])
    c = np.array([(i + emap.i0) * emap.resolution, (j + emap.j0) * emap.resolution, top + 0.5])
    d = exact_segment_box_distance(c, c + [0.01, 0.0, 0.0], lo, hi).min()
    assert d == pytest.approx(0.5, abs=1e-6)


def test_printed_greedy_pass_leaves_a_blocked_segment_and_the_fixed_one_does_not(scenes):
    # Algorithm 1 as printed appends the first NON-connectable point, so the segment from
    # the previous kept point to it is blocked; the fixed pass appends the last connectable.
    blocked_somewhere = False
    for emap, _frame, start, goal, _h in scenes:
        grid = search_grid_for(emap)
        sp = plan_spatial(grid, start, goal, weight=1.1)
        chain = np.vstack([start, sp.grid_path * emap.resolution, goal])
        printed = [chain[0]]
        for p in chain[1:]:
            if not connectable(grid, printed[-1], p):
                printed.append(p)
        if not np.array_equal(printed[-1], chain[-1]):
            printed.append(chain[-1])
        blocked_somewhere |= any(
            not connectable(grid, a, b) for a, b in itertools.pairwise(printed))
        assert all(connectable(grid, a, b) for a, b in zip(sp.waypoints_m[:-1],
                                                              sp.waypoints_m[1:]))
    assert blocked_somewhere
