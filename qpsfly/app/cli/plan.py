"""``qpsfly plan MISSION.toml -o plan.json [--wpl FILE] [--qgc-plan FILE] [--plot DIR]``."""

from __future__ import annotations

import argparse

__all__ = ["register"]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "plan",
        help="plan a mission: weighted A* + sigma_3 timing by bisection -> plan.json",
        description="Spatial (weighted A*, exact simplification) and temporal (Algorithm 2) "
        "planning of a mission; prints the plan as the paper's Table 3.",
    )
    p.add_argument("mission", help="mission TOML file")
    p.add_argument("-o", "--output", required=True, help="plan.json to write")
    p.add_argument("--wpl", metavar="FILE", help="also write a QGC WPL 110 .waypoints file")
    p.add_argument("--qgc-plan", metavar="FILE", help="also write a QGroundControl .plan file")
    p.add_argument("--plot", metavar="DIR", help="write path/position/rotor-speed PNGs here")
    p.add_argument("--map", metavar="MAP.npz",
                   help="use this saved elevation map instead of building the mission's")
    p.add_argument("--workers", type=int, default=2, help="processes for leg timing (2)")
    p.add_argument("--guess", choices=("thrust", "paper"), default="thrust",
                   help="Algorithm 2 start: thrust lower bound (default) or the paper's "
                   "initial_guess_s with t_min = 0")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress, no table")
    p.set_defaults(func=_plan)


def _plan(args: argparse.Namespace) -> int:
    from pathlib import Path

    from qpsfly.app.cli.startup import start_up

    with start_up():
        from qpsfly.app.pipeline import run_planning
        from qpsfly.app.progress import Progress
        from qpsfly.errors import PlanningError, QpsflyError
        from qpsfly.formats.plan_json import write_plan
        from qpsfly.mission import load_mission

        mission = load_mission(args.mission)
        if args.workers < 1:
            raise PlanningError(f"--workers must be >= 1, got {args.workers}")
        out = Path(args.output)
        if not out.parent.exists():
            raise PlanningError(f"{out}: folder {out.parent} does not exist")
        elevation_map = None
        if args.map:
            from qpsfly.terrain.tiled import load_map

            elevation_map = load_map(args.map)  # checked against the mission below
    progress = Progress(quiet=args.quiet)
    try:
        result = run_planning(
            mission,
            elevation_map=elevation_map,
            progress=progress,
            workers=args.workers,
            timing_overrides={"guess": args.guess},
        )
    finally:
        progress.close()
    plan = result.plan
    write_plan(plan, out)
    if args.wpl or args.qgc_plan:
        from qpsfly.formats.qgc_plan import write_qgc_plan
        from qpsfly.formats.wpl import write_wpl

        try:
            if args.wpl:
                write_wpl(plan, args.wpl, acceptance_radius_m=mission.safety.delta_m)
            if args.qgc_plan:
                write_qgc_plan(plan, args.qgc_plan, acceptance_radius_m=mission.safety.delta_m,
                               fence=mission.fence.fence(), rally=mission.rally.rally_points())
        except OSError as exc:
            raise PlanningError(f"cannot write mission export ({exc})") from None
    if args.plot:
        from qpsfly.planning.export import plot_plan

        try:
            terrain = result.elevation_map
            if hasattr(terrain, "layers"):  # a map.tif: the ground under the route only
                terrain = terrain.layers(mission.safety.clearance_m).crop_around(
                    plan.positions_enu, margin_m=100.0)
            plot_plan(plan, args.plot, params=mission.qps, elevation_map=terrain,
                      rate_hz=mission.timing.rate_hz,
                      tracking_error_max_m=mission.safety.delta_m)
        except QpsflyError:
            raise
        except OSError as exc:
            raise PlanningError(f"{args.plot}: cannot write plots ({exc})") from None
    if not args.quiet:
        from qpsfly.planning.export import format_table3

        print(format_table3(plan))
        t = plan.timings
        print(
            f"{plan.n_waypoints} waypoints, {plan.path_length_m:.1f} m, "
            f"{plan.total_time_s:.2f} s ({plan.trajectory.value}, {plan.control_law.value} law); "
            f"{plan.expansions} A* "
            f"expansions; terrain {t['terrain_s']:.2f} s, spatial {t['spatial_s']:.2f} s, "
            f"temporal {t['temporal_s']:.2f} s -> {out}"
        )
    return 0
