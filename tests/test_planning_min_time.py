"""Minimum-time simplification (beyond the paper): exact, optimal over the chain, collision-free."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from test_planning_spatial import assert_collision_free, building_fields

from qpsfly.dynamics.params import QPSParams
from qpsfly.errors import PlanningError
from qpsfly.planning.astar import Weighting
from qpsfly.planning.grid import SearchGrid
from qpsfly.planning.planner import plan_spatial, search_grid_for
from qpsfly.planning.simplify import (
    MIN_TIME_WINDOW_M,
    Simplification,
    connectable,
    min_time_indices,
    min_time_simplify,
    min_time_simplify_exact,
    simplify_indices,
)
from qpsfly.planning.temporal import thrust_lower_bound_s
from qpsfly.terrain import ElevationMap

QPS = QPSParams.compose()
ACCEL = QPS.max_thrust_n / QPS.mass_kg


def chain_cost(grid, chain_m, keep) -> float:
    pts = chain_m[keep]
    return sum(thrust_lower_bound_s(QPS, QPS.rotor_speed_max_rad_s, a, b)
               for a, b in itertools.pairwise(pts))


def brute_force_best_cost(grid, chain_m) -> float:
    """Dijkstra by hand over all connectable pairs of the chain."""
    n = len(chain_m)
    best = np.full(n, np.inf)
    best[0] = 0.0
    for j in range(1, n):
        for i in range(j):
            if np.isfinite(best[i]) and connectable(grid, chain_m[i], chain_m[j]):
                t = thrust_lower_bound_s(QPS, QPS.rotor_speed_max_rad_s, chain_m[i], chain_m[j])
                best[j] = min(best[j], best[i] + t)
    return float(best[-1])


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(building_fields())
def test_min_time_is_optimal_connectable_and_no_slower_than_greedy(case):
    emap, start, goal, w, agl = case
    if np.array_equal(start, goal):
        return
    grid = SearchGrid.from_map(emap, max_altitude_agl_m=agl)
    try:
        sp = plan_spatial(grid, start, goal, weight=w, simplification=Simplification.MIN_TIME,
                          vehicle=QPS)
    except PlanningError:
        return  # endpoint above a ceiling / unreachable: covered by the A* property test
    wp = sp.waypoints_m
    np.testing.assert_array_equal(wp[0], start)
    np.testing.assert_array_equal(wp[-1], goal)
    assert_collision_free(emap, wp, emap.clearance)
    g2 = grid if grid.has_ceiling else grid.with_top(max(grid.index_of(start)[2],
                                                         grid.index_of(goal)[2]))
    for a, b in itertools.pairwise(wp):
        assert connectable(g2, a, b)
    D = emap.resolution
    chain = np.vstack([start, sp.grid_path * D, goal])
    fast = min_time_indices(g2, chain / D, accel_thrust_m_s2=ACCEL,
                            gravity_m_s2=QPS.gravity_m_s2)
    greedy = simplify_indices(g2, chain / D)
    assert fast[0] == 0 and fast[-1] == len(chain) - 1 and np.all(np.diff(fast) > 0)
    assert chain_cost(g2, chain, fast) <= chain_cost(g2, chain, greedy) + 1e-9
    if len(chain) <= 40:
        assert chain_cost(g2, chain, fast) == pytest.approx(brute_force_best_cost(g2, chain),
                                                            rel=1e-12, abs=1e-12)


def test_min_time_no_slower_than_greedy_on_las_scenes(tmp_path):
    from test_planning_spatial import las_scene

    for seed in (1, 2, 3):
        emap, _frame, start, goal, _h = las_scene(tmp_path, seed)
        grid = search_grid_for(emap)
        g = plan_spatial(grid, start, goal, weight=1.1, simplification=Simplification.GREEDY)
        f = plan_spatial(grid, start, goal, weight=1.1, simplification=Simplification.MIN_TIME,
                         vehicle=QPS)
        assert_collision_free(emap, f.waypoints_m, emap.clearance)
        cost_g = sum(thrust_lower_bound_s(QPS, 400.0, a, b)
                     for a, b in itertools.pairwise(g.waypoints_m))
        cost_f = sum(thrust_lower_bound_s(QPS, 400.0, a, b)
                     for a, b in itertools.pairwise(f.waypoints_m))
        assert cost_f <= cost_g + 1e-9


def test_unknown_simplification_is_an_error(tmp_path):
    from test_planning_spatial import las_scene

    emap, _frame, start, goal, _h = las_scene(tmp_path, 1)
    with pytest.raises(PlanningError,
                       match=r"unknown simplification 'spline' \(min_time, greedy\)"):
        plan_spatial(search_grid_for(emap), start, goal, simplification="spline")
    with pytest.raises(PlanningError, match="unknown weighting 'fast'"):
        plan_spatial(search_grid_for(emap), start, goal, weighting="fast")
    # The file's values are accepted at the API and mean their enums.
    by_value = plan_spatial(search_grid_for(emap), start, goal, simplification="greedy",
                            weighting="paper")
    by_enum = plan_spatial(search_grid_for(emap), start, goal,
                           simplification=Simplification.GREEDY, weighting=Weighting.PAPER)
    np.testing.assert_array_equal(by_value.waypoints_m, by_enum.waypoints_m)


# -- the bounded (linear-time) pass against the exact O(N^2) reference ----------------------


KW = {"accel_thrust_m_s2": ACCEL, "gravity_m_s2": QPS.gravity_m_s2}


def assert_valid_simplification(grid, chain_m, result) -> None:
    """Endpoints kept, indices increasing, every kept segment connectable, bound = its legs."""
    keep = result.indices
    assert keep[0] == 0 and keep[-1] == len(chain_m) - 1 and np.all(np.diff(keep) > 0)
    for a, b in itertools.pairwise(chain_m[keep]):
        assert connectable(grid, a, b)
    assert result.bound_s == pytest.approx(chain_cost(grid, chain_m, keep), rel=1e-9)


def spatial_chain(grid, start, goal, weight=1.1):
    """(grid with the planner's top layer, the chain in metres) of a weighted A* plan."""
    g2 = grid if grid.has_ceiling else grid.with_top(max(grid.index_of(start)[2],
                                                         grid.index_of(goal)[2]))
    sp = plan_spatial(g2, start, goal, weight=weight, simplification=Simplification.GREEDY)
    return g2, np.vstack([start, sp.grid_path * g2.resolution_m, goal])


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(building_fields())
def test_bounded_pass_is_connectable_and_exact_within_its_window(case):
    emap, start, goal, w, agl = case
    if np.array_equal(start, goal):
        return
    grid = SearchGrid.from_map(emap, max_altitude_agl_m=agl)
    try:
        g2, chain = spatial_chain(grid, start, goal, w)
    except PlanningError:
        return
    D = emap.resolution
    ref = min_time_simplify_exact(g2, chain / D, **KW)
    new = min_time_simplify(g2, chain / D, **KW)
    assert_valid_simplification(g2, chain, new)
    assert_valid_simplification(g2, chain, ref)
    arc = float(np.linalg.norm(np.diff(chain, axis=0), axis=1).sum())
    assert arc < MIN_TIME_WINDOW_M  # these fields are small: the default pass is exact
    assert new.bound_s <= ref.bound_s + 1e-9
    assert len(new.indices) <= len(ref.indices) or new.bound_s < ref.bound_s - 1e-9
    # A window of a few cells exercises the anchors and their checkpoints: still valid,
    # and never better than the optimum.
    tight = min_time_simplify(g2, chain / D, window_m=2.5 * D, dense_m=3.0 * D, checkpoints=1,
                              **KW)
    assert_valid_simplification(g2, chain, tight)
    assert tight.bound_s >= ref.bound_s - 1e-9
    assert not tight.exact and ref.exact


def strip_city(seed: int, length_m: float, width_m: float = 90.0):
    """A seeded street of buildings, metres AMSL; (elevation, endpoints(length) -> (start,
    goal)), which clears the goal's area in the elevation."""
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    nx, ny = int(length_m) + 40, int(width_m)
    elev = 700.0 + 0.002 * np.arange(nx)[None, :] + np.zeros((ny, 1))
    x = 12
    while x < nx - 12:
        w, d = int(rng.integers(5, 16)), int(rng.integers(5, 35))
        y0 = int(rng.integers(0, ny - d))
        elev[y0:y0 + d, x:x + w] = 700.0 + rng.uniform(5.0, 40.0)
        x += w + int(rng.integers(2, 12))
    elev[:, :10] = 700.0  # the missions' start area stays open
    y_mid = ny / 2

    def endpoints(length):
        start = np.array([4.0, y_mid, 703.5])
        goal = np.array([4.0 + length, y_mid, 703.5 + 0.002 * (4.0 + length)])
        gi, gj = int(goal[0]), int(goal[1])
        clear = elev[max(gj - 8, 0):gj + 8, gi - 8:gi + 8]
        clear[...] = np.minimum(clear, 700.0 + 0.002 * (gi + 8))
        return start, goal

    return elev, endpoints


def strip_map(seed: int, lengths):
    """The street long enough for every length (D = 1 m, r = 1 m), and each (start, goal)."""
    elev, endpoints = strip_city(seed, max(lengths))
    ends = [endpoints(L) for L in lengths]  # clears the goal areas in elev
    emap = ElevationMap.from_elevation(elev, 0, 0, 1.0, 1.0)
    return emap, ends


def test_bounded_pass_matches_the_exact_pass_on_the_campus_and_synthetic_maps(tmp_path):
    from test_planning_spatial import las_scene

    from qpsfly.mission import load_mission
    from qpsfly.terrain import build_mission_map

    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    mission = load_mission(root / "missions" / "ua_campus.toml")
    campus = build_mission_map(mission, cache_dir=tmp_path / "cache")
    cases = [(search_grid_for(campus), mission.start_enu, mission.goal_enu)]
    for seed in (1, 2):
        emap, _frame, start, goal, _h = las_scene(tmp_path, seed)
        cases.append((search_grid_for(emap), start, goal))
    emap, ends = strip_map(5, [450.0])
    cases.append((search_grid_for(emap), *ends[0]))
    for grid, start, goal in cases:
        g2, chain = spatial_chain(grid, start, goal)
        D = g2.resolution_m
        ref = min_time_simplify_exact(g2, chain / D, **KW)
        new = min_time_simplify(g2, chain / D, **KW)
        assert_valid_simplification(g2, chain, new)
        assert len(new.indices) <= len(ref.indices)
        assert new.bound_s <= ref.bound_s + 1e-9
        assert new.connectable_calls < ref.connectable_calls
    # The campus mission itself: the planner's pass gives the exact pass's waypoints.
    grid, start, goal = cases[0]
    sp = plan_spatial(grid, start, goal, weight=mission.planner.weight,
                      simplification=Simplification.MIN_TIME, vehicle=QPS)
    g2, chain = spatial_chain(grid, start, goal)
    ref = min_time_simplify_exact(g2, chain, **KW)
    assert len(sp.waypoints_m) <= len(ref.indices)
    np.testing.assert_allclose(sp.waypoints_m[1:-1], chain[ref.indices[1:-1]])
    for a, b in itertools.pairwise(sp.waypoints_m):
        assert connectable(g2, a, b)


def test_bounded_pass_work_grows_linearly_with_the_path():
    # The same street, missions of 400 m and 4 x 400 m: the bounded pass's connectable
    # calls and checked cells grow about fourfold, the exact pass's much faster.
    emap, ends = strip_map(7, [400.0, 1600.0])
    grid = search_grid_for(emap)
    work = []
    for start, goal in ends:
        g2, chain = spatial_chain(grid, start, goal)
        new = min_time_simplify(g2, chain, **KW)
        assert_valid_simplification(g2, chain, new)
        work.append((len(chain), new.connectable_calls, new.cells_checked))
    (n1, calls1, cells1), (n4, calls4, cells4) = work
    assert 3.5 * n1 <= n4 <= 4.5 * n1
    assert calls4 <= 6 * calls1
    assert cells4 <= 6 * cells1
    # ...while the exact pass's work grows superlinearly already from 400 to 800 m.
    emap2, ends2 = strip_map(7, [400.0, 800.0])
    grid2 = search_grid_for(emap2)
    exact_cells = []
    for start, goal in ends2:
        g2, chain = spatial_chain(grid2, start, goal)
        exact_cells.append(min_time_simplify_exact(g2, chain, **KW).cells_checked)
    assert exact_cells[1] > 3 * exact_cells[0]
