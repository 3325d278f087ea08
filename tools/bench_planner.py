"""Benchmark of the planner on the campus mission.

Prints: A* wall time and expansions/s (numba), the same search by the straightforward
pure-Python heapq + dict Algorithm 1 on the same map in the same process and the ratio, the
simplification time, the temporal planning time (Algorithm 2, serial and with 2 workers),
and the whole ``plan_mission`` time including terrain. Targets on the 2-core machine:
campus A* < 2 s, >= 20x the straightforward version, whole plan < 30 s.

    python tools/bench_planner.py [MISSION.toml] [--repeat 3] [--skip-reference]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mission", nargs="?", default=str(REPO / "missions" / "ua_campus.toml"))
    ap.add_argument("--repeat", type=int, default=3, help="timed A* runs (best is reported)")
    ap.add_argument("--skip-reference", action="store_true", help="skip the pure-Python run")
    args = ap.parse_args(argv)

    from qpsfly.app.pipeline import plan_mission
    from qpsfly.mission import load_mission
    from qpsfly.planning.astar import astar
    from qpsfly.planning.astar_reference import astar_reference
    from qpsfly.planning.planner import plan_spatial, search_grid_for
    from qpsfly.planning.temporal import (
        POOL_MIN_STEPS,
        TimingSettings,
        estimated_steps,
        time_legs,
    )
    from qpsfly.terrain import build_mission_map

    mission = load_mission(args.mission)
    t0 = time.perf_counter()
    emap = build_mission_map(mission)
    t_map = time.perf_counter() - t0
    ny, nx = emap.shape
    print(f"mission {mission.name}: map {nx} x {ny} cells at D = {emap.resolution:g} m, "
          f"r = {emap.clearance:g} m (built in {t_map:.2f} s)")

    grid = search_grid_for(emap, mission.planner.max_altitude_agl_m)
    si, gi = grid.index_of(mission.start_enu), grid.index_of(mission.goal_enu)
    if not grid.has_ceiling:
        grid = grid.with_top(max(si[2], gi[2]))
    kw = {"weight": mission.planner.weight, "weighting": mission.planner.weighting,
              "node_budget": mission.planner.node_budget}

    t0 = time.perf_counter()
    astar(grid, si, gi, **kw)  # JIT compile or cache load
    print(f"numba warm-up (compile or cache load + first search): "
          f"{time.perf_counter() - t0:.2f} s")
    runs = [astar(grid, si, gi, **kw) for _ in range(max(1, args.repeat))]
    fast = min(runs, key=lambda r: r.wall_s)
    print(f"A* (numba, w = {mission.planner.weight:g}, {mission.planner.weighting.value}): "
          f"{fast.wall_s:.3f} s best of {len(runs)} "
          f"({', '.join(f'{r.wall_s:.3f}' for r in runs)}), {fast.expansions} expansions, "
          f"{fast.nodes} nodes, {fast.expansions_per_s:,.0f} expansions/s, "
          f"path {len(fast.path)} nodes {fast.length_m:.1f} m")

    if not args.skip_reference:
        slow = astar_reference(grid, si, gi, **kw)
        same = bool((slow.path.shape == fast.path.shape) and (slow.path == fast.path).all())
        print(f"A* (pure Python heapq + dict Algorithm 1): {slow.wall_s:.2f} s, "
              f"{slow.expansions} expansions, {slow.expansions_per_s:,.0f} expansions/s, "
              f"same path: {same}, same expansions: {slow.expansions == fast.expansions}")
        print(f"ratio numba / pure Python: {slow.wall_s / fast.wall_s:.1f}x")

    sp = plan_spatial(grid, mission.start_enu, mission.goal_enu, **kw)
    print(f"simplification: {len(sp.grid_path) + 2} -> {len(sp.waypoints_m)} waypoints in "
          f"{sp.simplify_s * 1e3:.1f} ms, path {sp.length_m:.1f} m")

    settings = TimingSettings.from_mission(mission)
    est = estimated_steps(settings, sp.waypoints_m)
    auto = f"auto (pool if >= {POOL_MIN_STEPS} est. steps; est. {est})"
    for label, workers, min_steps in (("serial", 1, POOL_MIN_STEPS),
                                      ("2-process pool", 2, 0),
                                      (auto, 2, POOL_MIN_STEPS)):
        t0 = time.perf_counter()
        legs = time_legs(settings, sp.waypoints_m, workers=workers, min_pool_steps=min_steps)
        dt = time.perf_counter() - t0
        tests = sum(len(leg.tests) for leg in legs)
        print(f"temporal (Algorithm 2, {label}): "
              f"{dt:.2f} s for {len(legs)} legs, {tests} simulations, "
              f"total T = {sum(leg.duration_s for leg in legs):.2f} s")
    paper_settings = TimingSettings.from_mission(mission, guess="paper")
    t0 = time.perf_counter()
    legs_p = time_legs(paper_settings, sp.waypoints_m, workers=1)
    print(f"temporal with the paper's start (initial_guess_s, t_min = 0), 1 worker: "
          f"{time.perf_counter() - t0:.2f} s, {sum(len(leg.tests) for leg in legs_p)} "
          f"simulations, total T = {sum(leg.duration_s for leg in legs_p):.2f} s")

    t0 = time.perf_counter()
    plan = plan_mission(mission, workers=2)
    total = time.perf_counter() - t0
    t = plan.timings
    print(f"whole plan_mission: {total:.2f} s (terrain {t['terrain_s']:.2f} s, spatial "
          f"{t['spatial_s']:.2f} s, temporal {t['temporal_s']:.2f} s), {plan.n_waypoints} "
          f"waypoints, mission time {plan.total_time_s:.2f} s")
    print("targets: campus A* < 2 s: " + ("met" if fast.wall_s < 2.0 else "MISSED")
          + (f"; >= 20x: {'met' if slow.wall_s / fast.wall_s >= 20 else 'MISSED'}"
             if not args.skip_reference else "")
          + f"; whole plan < 30 s: {'met' if total < 30 else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
