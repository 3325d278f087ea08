"""Benchmark: planning time against mission length, on a synthetic city built in memory.

The city is an :class:`~qpsfly.terrain.ElevationMap` made directly from a raster (no LAS
files): a band of EXTENT_X_M x EXTENT_Y_M at the campus resolution (D = 1 m, clearance
epsilon + delta = 1 m), ground around 740 m AMSL with a slow swell, a road grid with the
campus block pitch (120 m x 130 m, 12 m roads), and 1-4 flat-roofed buildings per block,
6-38 m tall or (one lot in five) a 45-100 m tower, drawn from a seeded
``numpy.random.Generator`` (deterministic). Missions of 1, 2, 4, 8 and 16 km run along the
band from one start, at a slight angle to the road grid, 13 m above the ground, planned
with the paper's configuration (``missions/ua_campus_nolimits.toml``: w = 1.1, full stops,
its vehicle and limits).

Prints, per mission length: the A* time, the planner's simplification stage and the
min-time pass alone (best of --repeat), the pass's connectable calls and checked cells, all
per km, the waypoints and summed leg bounds (and the greedy pass's waypoints), the
full-stop (sigma_3, Algorithm 2) timing of the legs; then the ratio (min-time pass time/km
at 16 km) / (time/km at 2 km), target <= 2, and the warm spatial planning plus full-stop
timing of a 10 km mission, target < 10 s on the 2-core machine. Figures only; nothing is
gated. ``--reference-max-km`` also runs the exact O(N^2) pass on the missions up to that
length and compares.

    python tools/bench_scale_plan.py [--lengths-km 1 2 4 8 16] [--timing-km 10]
                                     [--reference-max-km 4] [--weight W] [--node-budget N]
                                     [--workers 2] [--seed N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

#: The city band, metres (x along the missions).
EXTENT_X_M = 18_000.0
EXTENT_Y_M = 2_000.0
RESOLUTION_M = 1.0
CLEARANCE_M = 1.0  # the campus mission's epsilon + delta
BLOCK_PITCH_X_M = 120.0
BLOCK_PITCH_Y_M = 130.0
ROAD_WIDTH_M = 12.0
#: Missions start here (a road crossing) and head along +x, rising SLOPE in y per metre.
START_XY_M = (246.0, 1_000.0 - 0.5 * 0.06 * 16_000.0 + 6.0)
SLOPE = 0.06
FLIGHT_AGL_M = 13.0
KEEP_CLEAR_M = 35.0
#: Share of the lots that carry a 45-100 m tower (the rest: 6-38 m).
TOWER_FRACTION = 0.2
DEFAULT_SEED = 20231231


def ground_m(x, y) -> np.ndarray:
    """Bare earth, metres AMSL: 740 m with a slow swell of +-3 m."""
    return 740.0 + 3.0 * np.sin(2 * np.pi * x / 2300.0) * np.cos(2 * np.pi * y / 1700.0)


def mission_endpoints(length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(start, goal) ENU metres of the mission of the given straight-line-ish length."""
    sx, sy = START_XY_M
    dx = length_m / np.hypot(1.0, SLOPE)
    gx, gy = sx + dx, sy + SLOPE * dx
    start = np.array([sx, sy, float(ground_m(sx, sy)) + FLIGHT_AGL_M])
    goal = np.array([gx, gy, float(ground_m(gx, gy)) + FLIGHT_AGL_M])
    return start, goal


def city_map(seed: int = DEFAULT_SEED, keep_clear=()):
    """The synthetic city as an ElevationMap (D = 1 m), deterministic for a seed.

    Parameters
    ----------
    seed : int
        Seeds the ``numpy.random.Generator`` of the building layout.
    keep_clear : sequence of (x, y) metres
        Points no building may come within KEEP_CLEAR_M of (the missions' endpoints).
    """
    from qpsfly.terrain import ElevationMap

    rng = np.random.default_rng(np.random.SeedSequence(seed))
    D = RESOLUTION_M
    nx, ny = int(EXTENT_X_M / D), int(EXTENT_Y_M / D)
    x = np.arange(nx) * D
    y = np.arange(ny) * D
    elev = ground_m(x[None, :], y[:, None]).astype(np.float64)
    pts = np.array(keep_clear, dtype=float).reshape(-1, 2)
    nbx = int(EXTENT_X_M // BLOCK_PITCH_X_M)
    nby = int(EXTENT_Y_M // BLOCK_PITCH_Y_M)
    w = ROAD_WIDTH_M
    for bi in range(nbx):
        for bj in range(nby):
            bx0 = bi * BLOCK_PITCH_X_M + w
            by0 = bj * BLOCK_PITCH_Y_M + w
            bx1 = bx0 + BLOCK_PITCH_X_M - w
            by1 = by0 + BLOCK_PITCH_Y_M - w
            kind = rng.choice(4, p=[0.25, 0.35, 0.3, 0.1])
            if kind == 0:
                lots = [(bx0, by0, bx1, by1)]
            elif kind == 1:
                xm = 0.5 * (bx0 + bx1)
                lots = [(bx0, by0, xm, by1), (xm, by0, bx1, by1)]
            elif kind == 2:
                xm, ym = 0.5 * (bx0 + bx1), 0.5 * (by0 + by1)
                lots = [(bx0, by0, xm, ym), (xm, by0, bx1, ym), (bx0, ym, xm, by1),
                        (xm, ym, bx1, by1)]
            else:
                lots = []  # a park
            for lx0, ly0, lx1, ly1 in lots:
                if rng.random() < 0.1:
                    continue  # an empty lot
                fw = rng.uniform(0.55, 0.85) * (lx1 - lx0 - 8)
                fh = rng.uniform(0.55, 0.85) * (ly1 - ly0 - 8)
                cx = rng.uniform(lx0 + 4 + fw / 2, lx1 - 4 - fw / 2)
                cy = rng.uniform(ly0 + 4 + fh / 2, ly1 - 4 - fh / 2)
                xa, xb, ya, yb = cx - fw / 2, cx + fw / 2, cy - fh / 2, cy + fh / 2
                if rng.random() < TOWER_FRACTION:
                    height = float(rng.uniform(45.0, 100.0))
                else:
                    height = float(np.clip(rng.gamma(2.2, 7.0) + 6.0, 6.0, 38.0))
                if pts.size:
                    ddx = np.maximum(np.maximum(xa - pts[:, 0], 0.0), pts[:, 0] - xb)
                    ddy = np.maximum(np.maximum(ya - pts[:, 1], 0.0), pts[:, 1] - yb)
                    if np.any(np.hypot(ddx, ddy) < KEEP_CLEAR_M):
                        continue
                i0, i1 = int(np.ceil(xa / D)), int(np.floor(xb / D)) + 1
                j0, j1 = int(np.ceil(ya / D)), int(np.floor(yb / D)) + 1
                roof = float(ground_m(cx, cy)) + height
                elev[j0:j1, i0:i1] = np.maximum(elev[j0:j1, i0:i1], roof)
    meta = {"source": "tools/bench_scale_plan.py synthetic city", "seed": seed}
    return ElevationMap.from_elevation(elev, 0, 0, D, CLEARANCE_M, meta)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lengths-km", type=float, nargs="+", default=[1, 2, 4, 8, 16])
    ap.add_argument("--timing-km", type=float, default=10.0,
                    help="mission of the warm spatial + full-stop timing figure (0: skip)")
    ap.add_argument("--no-timing", action="store_true",
                    help="skip the full-stop timing of every length")
    ap.add_argument("--workers", type=int, default=2, help="processes of the leg timing")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED)
    ap.add_argument("--repeat", type=int, default=3,
                    help="timed runs of the min-time pass per length (best is reported)")
    ap.add_argument("--weight", type=float, default=None,
                    help="A* weight w (default: the mission's 1.1; 1 is plain A*)")
    ap.add_argument("--node-budget", type=int, default=None,
                    help="A* node budget (default: the mission's)")
    ap.add_argument("--reference-max-km", type=float, default=0.0,
                    help="also run the exact O(N^2) pass on missions up to this length")
    args = ap.parse_args(argv)

    from qpsfly.errors import PlanningError
    from qpsfly.mission import load_mission
    from qpsfly.planning.grid import SearchGrid
    from qpsfly.planning.planner import plan_spatial
    from qpsfly.planning.simplify import (
        Simplification,
        min_time_simplify,
        min_time_simplify_exact,
        simplify_indices,
    )
    from qpsfly.planning.temporal import TimingSettings, time_legs

    # The paper's configuration (drag-free, no kinematic limits, full stops): its vehicle,
    # s_max, delta, w and weighting.
    mission = load_mission(REPO / "missions" / "ua_campus_nolimits.toml")
    qps = mission.qps
    settings = TimingSettings.from_mission(mission)
    kw = {"weight": mission.planner.weight if args.weight is None else args.weight,
          "weighting": mission.planner.weighting,
          "node_budget": mission.planner.node_budget if args.node_budget is None
          else args.node_budget}
    pass_kw = {"accel_thrust_m_s2": qps.max_thrust_n / qps.mass_kg,
               "gravity_m_s2": qps.gravity_m_s2}

    lengths = sorted(set(args.lengths_km) | ({args.timing_km} if args.timing_km > 0 else set()))
    ends = {km: mission_endpoints(km * 1000.0) for km in lengths}
    t0 = time.perf_counter()
    emap = city_map(args.seed, keep_clear=[p[:2] for e in ends.values() for p in e])
    ny, nx = emap.shape
    print(f"city: {nx} x {ny} cells at D = {emap.resolution:g} m, r = {emap.clearance:g} m, "
          f"seed {args.seed} (built in {time.perf_counter() - t0:.1f} s); w = {kw['weight']:g} "
          f"{kw['weighting'].value}, node budget {kw['node_budget']}, {args.workers} workers")
    grid = SearchGrid.from_map(emap)
    D = emap.resolution

    def spatial(km):
        start, goal = ends[km]
        return plan_spatial(grid, start, goal, simplification=Simplification.MIN_TIME,
                            vehicle=qps, **kw)

    t0 = time.perf_counter()
    warm = spatial(lengths[0])  # JIT compile or cache load
    if not args.no_timing or args.timing_km > 0:
        time_legs(settings, warm.waypoints_m[:2], workers=1)
    print(f"warm-up (numba compile or cache load, {lengths[0]:g} km): "
          f"{time.perf_counter() - t0:.2f} s")

    rows = {}
    print(f"{'km':>5} {'chain':>6} {'A* s':>7} {'A* s/km':>8} {'simpl s':>8} {'pass s':>7} "
          f"{'pass s/km':>9} {'calls/km':>9} {'cells/km':>10} {'wp':>4} {'bound s':>8} "
          f"{'greedy':>6} {'timing s':>8} {'timing s/km':>11}")
    for km in args.lengths_km:
        try:
            sp = spatial(km)
        except PlanningError as exc:
            print(f"{km:5g} qpsfly: error: {exc}")
            continue
        start, goal = ends[km]
        chain = np.vstack([start / D, sp.grid_path.astype(float), goal / D])
        g = grid.with_top(max(sp.start_index[2], sp.goal_index[2]))
        best = float("inf")
        for _ in range(max(1, args.repeat)):
            t0 = time.perf_counter()
            res = min_time_simplify(g, chain, **pass_kw)
            best = min(best, time.perf_counter() - t0)
        greedy = simplify_indices(g, chain)
        t_timing = float("nan")
        if not args.no_timing:
            t0 = time.perf_counter()
            time_legs(settings, sp.waypoints_m, workers=args.workers)
            t_timing = time.perf_counter() - t0
        rows[km] = best / km
        print(f"{km:5g} {len(chain):6d} {sp.search.wall_s:7.3f} {sp.search.wall_s / km:8.3f} "
              f"{sp.simplify_s:8.3f} {best:7.3f} {best / km:9.4f} "
              f"{res.connectable_calls / km:9.0f} {res.cells_checked / km:10.0f} "
              f"{len(sp.waypoints_m):4d} {res.bound_s:8.2f} {len(greedy):6d} {t_timing:8.2f} "
              f"{t_timing / km:11.2f}", flush=True)
        if km <= args.reference_max_km:
            t0 = time.perf_counter()
            ref = min_time_simplify_exact(g, chain, **pass_kw)
            t_ref = time.perf_counter() - t0
            print(f"      exact O(N^2) pass: {t_ref:.2f} s ({t_ref / km:.3f} s/km), "
                  f"{len(ref.indices)} wp, bound {ref.bound_s:.2f} s "
                  f"(bounded pass: {len(res.indices)} wp, {res.bound_s:.2f} s, "
                  f"{100 * (res.bound_s / ref.bound_s - 1):+.2f}%), "
                  f"{ref.connectable_calls / km:.0f} calls/km", flush=True)
    if 2 in rows and 16 in rows:
        print(f"simplification (min-time pass) time/km ratio 16 km / 2 km: "
              f"{rows[16] / rows[2]:.2f} (target <= 2)")

    if args.timing_km > 0:
        km = args.timing_km
        t0 = time.perf_counter()
        try:
            sp = spatial(km)
        except PlanningError as exc:
            print(f"{km:g} km spatial + full-stop timing: qpsfly: error: {exc}")
            return 0
        t1 = time.perf_counter()
        legs = time_legs(settings, sp.waypoints_m, workers=args.workers)
        t2 = time.perf_counter()
        total = sum(leg.duration_s for leg in legs)
        print(f"{km:g} km warm spatial planning + full-stop timing: {t2 - t0:.2f} s "
              f"(spatial {t1 - t0:.2f} s: A* {sp.search.wall_s:.2f} s, simplification "
              f"{sp.simplify_s:.2f} s; timing {t2 - t1:.2f} s for {len(legs)} legs, "
              f"{sum(len(leg.tests) for leg in legs)} simulations), mission time "
              f"{total:.1f} s; target < 10 s: {'met' if t2 - t0 < 10 else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
