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
    Simplification,
    connectable,
    min_time_indices,
    simplify_indices,
)
from qpsfly.planning.temporal import thrust_lower_bound_s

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
