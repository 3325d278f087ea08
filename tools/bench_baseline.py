"""The paper as a baseline, and what qpsfly's choices buy on the same campus map.

Plans the campus mission under four configurations and prints, for each: mission time (the
sum of the bisected leg times), legs, path length, A* expansions, simulations run by
Algorithm 2, and planning wall time.

1. ``paper``: Algorithm 1's weighting (cost and heuristic both x w = plain A*), its greedy
   simplification (corrected), the paper's control law v = K(z_d - z), Algorithm 2 started
   from a 1 s guess.
2. ``paper law, conventional A*``: f = g + w h, otherwise as 1.
3. ``snap feed-forward``: as 2 with v = p'''' + K(z_d - z).
4. ``+ thrust-bound guess``: as 3 with Algorithm 2 seeded by the thrust-limited duration.
5. ``+ min-time simplification``: as 4 with the minimum-time simplification (the default).
6. ``plain A* + min-time``: as 5 with Algorithm 1's ordering (optimal path, slower search).

It runs the paper's configuration of the campus mission, ``missions/ua_campus_nolimits.toml``
(drag-free plant, no kinematic limits, sigma_3 full stops; the shipped ``ua_campus.toml``
flies a non-stop curve under drag and limits: ``tools/bench_trajectory.py``). Every plan is
then re-simulated whole (all legs back to back) with the law it was timed for,
and the rotor and tracking maxima are printed: a faster plan that broke a bound would not
count. Benchmarks measure; nothing here gates CI.

    python tools/bench_baseline.py [MISSION.toml] [--skip-paper-weighting]

A mission given here is planned with full stops whatever its ``[planner] trajectory``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mission", nargs="?",
                    default=str(REPO / "missions" / "ua_campus_nolimits.toml"))
    ap.add_argument("--skip-paper-weighting", action="store_true",
                    help="skip configuration 1 (plain-A* ordering expands millions of nodes)")
    args = ap.parse_args(argv)

    from qpsfly.dynamics import ControlLaw, PiecewisePolynomial, SafetyLimits, simulate
    from qpsfly.mission import load_mission
    from qpsfly.plan import TrajectoryKind
    from qpsfly.planning.planner import plan_mission_detailed
    from qpsfly.terrain import build_mission_map

    base = load_mission(args.mission)
    t0 = time.perf_counter()
    emap = build_mission_map(base)
    print(f"map: {emap.shape[1]} x {emap.shape[0]} cells ({time.perf_counter() - t0:.2f} s)")

    configs = [
        ("paper", "paper", "greedy", "paper", "paper"),
        ("paper law, conventional A*", "conventional", "greedy", "paper", "paper"),
        ("snap feed-forward", "conventional", "greedy", "snap_feedforward", "paper"),
        ("+ thrust-bound guess", "conventional", "greedy", "snap_feedforward", "thrust"),
        ("+ min-time simplification", "conventional", "min_time", "snap_feedforward", "thrust"),
        ("plain A* + min-time", "paper", "min_time", "snap_feedforward", "thrust"),
    ]
    if args.skip_paper_weighting:
        configs = [c for c in configs if c[1] != "paper"]
    rows = []
    for name, weighting, simplification, law, guess in configs:
        mission = dataclasses.replace(
            base,
            planner=dataclasses.replace(base.planner, weighting=weighting,
                                        simplification=simplification,
                                        trajectory=TrajectoryKind.FULL_STOP),
            timing=dataclasses.replace(base.timing, control_law=law),
        )
        t0 = time.perf_counter()
        result = plan_mission_detailed(mission, elevation_map=emap, workers=1,
                                       timing_overrides={"guess": guess})
        wall = time.perf_counter() - t0
        plan = result.plan
        sims = sum(len(leg.tests) for leg in result.legs)
        traj = PiecewisePolynomial.from_waypoints(plan.positions_enu, plan.arrival_times_s)
        check = simulate(
            mission.qps, traj, t_end_s=plan.total_time_s + 3.0, law=ControlLaw(law),
            limits=SafetyLimits(mission.safety.rotor_speed_max_rad_s, mission.safety.delta_m),
            record_stride=1000,
        )
        rows.append((name, plan.total_time_s, plan.n_waypoints - 1, plan.path_length_m,
                     plan.expansions, sims, wall, check.max_rotor_speed_rad_s,
                     check.min_rotor_speed_rad_s, check.max_tracking_error_m, check.ok))
        print(f"  planned {name!r} in {wall:.2f} s", flush=True)

    head = (f"{'configuration':<28}{'mission s':>10}{'legs':>6}{'path m':>9}{'A* exp':>10}"
            f"{'sims':>6}{'plan s':>8}{'s_max':>8}{'s_min':>8}{'err m':>8}  flown ok")
    print()
    print(head)
    for r in rows:
        print(f"{r[0]:<28}{r[1]:10.1f}{r[2]:6d}{r[3]:9.1f}{r[4]:10d}{r[5]:6d}{r[6]:8.2f}"
              f"{r[7]:8.1f}{r[8]:8.1f}{r[9]:8.4f}  {r[10]}")
    first = rows[0]
    default = next(r for r in rows if r[0] == "+ min-time simplification")
    fastest = min(rows, key=lambda r: r[1] if r[10] else float("inf"))
    print()
    for label, r in (("default", default), ("fastest", fastest)):
        print(f"{first[0]} -> {label} ({r[0]}): mission {first[1]:.1f} s -> {r[1]:.1f} s "
              f"({first[1] / r[1]:.2f}x), planning {first[6]:.2f} s -> {r[6]:.2f} s, "
              f"simulations {first[5]} -> {r[5]}")
    print("(the paper's own Table 3 reports 150.4 s over 9 legs on the USGS campus tiles)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
