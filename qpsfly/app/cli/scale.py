"""``qpsfly montecarlo`` and ``qpsfly batch``: many seeded flights, many missions, on Dask.

Both run on :mod:`qpsfly.app.distributed` (a LocalCluster by default, ``--scheduler
tcp://HOST:PORT`` for a running one) and write Parquet; they need the ``scale`` extra
(dask[distributed], pyarrow), imported inside the handlers.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

__all__ = ["register"]


def _add_cluster(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, metavar="W",
                   help="worker processes of a local Dask cluster, 1 thread each (default 2)")
    g.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="the scheduler of a running Dask cluster instead (its workers need "
                   "the same qpsfly version installed)")
    p.add_argument("--connect-timeout-s", type=float, default=5.0, metavar="S",
                   help="how long --scheduler may take to answer, s (default 5)")
    p.add_argument("--chunk", type=int, metavar="N",
                   help="items per Dask task (default: about 4 tasks per worker, at most 50)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "montecarlo",
        help="fly N seeded simulations of a planned mission: failure rate per safety "
        "condition",
        description="Plan MISSION (or take --plan), then fly N runs in process (the "
        "simulator test(T) uses, in 20 ms blocks like the SITL), each with its own steady "
        "wind, gusts, payload mass and drag drawn from SeedSequence(seed).spawn(N)[i]. "
        "Prints each safety condition's failure fraction with its Wilson 95 % interval, "
        "writes DIR/montecarlo.parquet (one row per run), DIR/montecarlo.png, "
        "DIR/summary.json and the worst runs as MCAP logs (DIR/worst/) that qpsfly check "
        "reads. A rerun with the same DIR skips the runs it finished.",
    )
    p.add_argument("mission", type=Path, help="mission TOML file")
    p.add_argument("--runs", type=int, required=True, metavar="N", help="runs to fly")
    p.add_argument("--seed", type=int, default=0, help="seed S of the runs (default 0)")
    p.add_argument("--out", type=Path, default=Path("montecarlo"), metavar="DIR",
                   help="output folder (default ./montecarlo)")
    p.add_argument("--plan", type=Path, metavar="plan.json",
                   help="fly this plan of MISSION instead of planning it")
    p.add_argument("--map", type=Path, metavar="MAP",
                   help="the mission's saved map.npz or map.tif instead of building its map "
                   "(of a map.tif, the ground within 100 m of the plan is measured)")
    p.add_argument("--save-worst", type=int, default=3, metavar="K",
                   help="save the K runs with the largest normalised violation as MCAP logs "
                   "(default 3)")
    p.add_argument("--wind-mean-m-s", metavar="E,N,U",
                   help="mean steady wind, ENU m/s (default: the mission's [environment] "
                   "wind_m_s)")
    p.add_argument("--wind-std-m-s", type=float, metavar="S", 
                   help="spread (standard deviation) of the east and north steady-wind "
                   "components, m/s (default 1.0: the width of Beaufort 1, light air)")
    p.add_argument("--gust-std-m-s", type=float, metavar="S",
                   help="gust standard deviation per axis, m/s; each run draws its own gusts "
                   "(default: the mission's gust_std_m_s)")
    p.add_argument("--gust-time-constant-s", type=float, metavar="T",
                   help="gust correlation time, s (default: the mission's, 2 s unless set)")
    p.add_argument("--payload-mass-std-kg", type=float, metavar="S",
                   help="spread of the payload mass, kg (default: 10 %% of the mission's "
                   "payload mass); the controller is told each run's mass")
    p.add_argument("--drag-n-s-m", type=float, metavar="C1",
                   help="nominal linear body drag, N s/m (default: the mission's; a drag-free "
                   "mission: the project's estimate for the paper's vehicle, 0.08)")
    p.add_argument("--drag-quadratic-n-s2-m2", type=float, metavar="C2",
                   help="nominal quadratic body drag, N s^2/m^2 (default: the mission's; a "
                   "drag-free mission: the estimate 0.018)")
    p.add_argument("--drag-rel-std", type=float, metavar="F", 
                   help="relative spread of the factor scaling both drag coefficients "
                   "(default 0.25: rotor drag of such vehicles spans 0.05-0.2 N s/m per kg "
                   "around the 0.1 assumed)")
    p.add_argument("--settle-s", type=float, metavar="S",
                   help="hold flown at the goal after the last arrival, s (default 3, "
                   "test(T)'s)")
    _add_cluster(p)
    p.set_defaults(func=_montecarlo)

    b = subparsers.add_parser(
        "batch",
        help="plan many origin/destination pairs over one map",
        description="Plan every start/goal pair of PAIRS (CSV with columns start_lat, "
        "start_lon, start_alt, goal_lat, goal_lon, goal_alt and an optional name; or TOML "
        "with [[pair]] tables holding start = [lat, lon, alt] and goal = [lat, lon, alt], "
        "altitudes in m AMSL as in the mission file) with MISSION's settings over one map, "
        "on Dask. Writes DIR/batch.parquet: one row per pair (ok or its one-line error, "
        "plan time, path length, flight duration). A pair that cannot be planned is a row, "
        "not a crash; finished pairs are kept when the batch stops part-way and skipped by "
        "a rerun.",
    )
    b.add_argument("mission", type=Path, metavar="MAP_OR_MISSION",
                   help="mission TOML (its map is built once, around its own start and goal "
                   "with its [terrain] margin), or a map.npz or map.tif (then --mission "
                   "gives the settings; a map.tif is read tile by tile around each pair)")
    b.add_argument("pairs", type=Path, metavar="PAIRS", help="PAIRS.csv or PAIRS.toml")
    b.add_argument("--mission", dest="settings", type=Path, metavar="M.toml",
                   help="with a map.npz or map.tif: the mission whose settings (vehicle, "
                   "safety, timing, limits) every pair uses")
    b.add_argument("--map", type=Path, metavar="MAP",
                   help="with a mission: plan over this saved map.npz or map.tif instead of "
                   "building one")
    b.add_argument("--out", type=Path, default=Path("batch"), metavar="DIR",
                   help="output folder (default ./batch)")
    b.add_argument("--fly", action="store_true",
                   help="also fly each planned pair in a SITL process at --speedup max (AUTO) "
                   "and check its log against the plan and the map (logs in DIR/flights; "
                   "workers must see the mission file and DIR)")
    _add_cluster(b)
    b.set_defaults(func=_batch)


def _vector3(text: str | None, flag: str) -> tuple[float, float, float] | None:
    from qpsfly.app.montecarlo import MonteCarloError

    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise MonteCarloError(f"{flag} {text!r}: expected three numbers E,N,U")
    return values


def _montecarlo(args: argparse.Namespace) -> int:
    from qpsfly.app import montecarlo as mc
    from qpsfly.app.distributed import run_montecarlo
    from qpsfly.app.progress import Progress
    from qpsfly.fileio import write_text_atomic
    from qpsfly.mission import load_mission

    if args.runs < 1:
        raise mc.MonteCarloError(f"--runs must be >= 1, got {args.runs}")
    if args.workers is not None and args.workers < 1:
        raise mc.MonteCarloError(f"--workers must be >= 1, got {args.workers}")
    mission = load_mission(args.mission)
    if args.save_worst < 0:
        raise mc.MonteCarloError(f"--save-worst must be >= 0, got {args.save_worst}")
    spread = mc.MonteCarloSpread.for_mission(
        mission, wind_mean_m_s=_vector3(args.wind_mean_m_s, "--wind-mean-m-s"),
        wind_std_m_s=args.wind_std_m_s, gust_std_m_s=args.gust_std_m_s,
        gust_time_constant_s=args.gust_time_constant_s,
        payload_mass_std_kg=args.payload_mass_std_kg, drag_n_s_m=args.drag_n_s_m,
        drag_quadratic_n_s2_m2=args.drag_quadratic_n_s2_m2, drag_rel_std=args.drag_rel_std,
        settle_s=args.settle_s)
    progress = Progress(quiet=args.quiet)
    try:
        plan, elevation_map = _plan_and_map(mission, args.plan, args.map, progress)
        setup = mc.build_setup(mission, plan, elevation_map, spread, args.seed)
        progress.say(f"montecarlo: {args.runs} runs of {mission.name} ({plan.n_waypoints} "
                     f"waypoints, {plan.total_time_s:.2f} s + {spread.settle_s:g} s hold), "
                     f"seed {args.seed}, key {setup.key}")
        result = run_montecarlo(setup, args.runs, args.out, workers=args.workers,
                                scheduler=args.scheduler, chunk=args.chunk,
                                connect_timeout_s=args.connect_timeout_s, progress=progress)
    finally:
        progress.close()
    summary = mc.summarise(setup, result.rows)
    progress.say(summary.format_table())
    progress.say(f"{result.flown} runs flown ({result.tasks} tasks, {result.wall_s:.1f} s), "
                 f"{result.skipped} finished before -> {result.table}")
    doc = {"key": setup.key, "seed": setup.seed, "spread": spread.to_dict(),
           **summary.to_dict()}
    write_text_atomic(args.out / "summary.json", json.dumps(doc, indent=2, allow_nan=False)
                      + "\n", mc.MonteCarloError, "summary")
    measured = [s for s in summary.conditions if s.status is mc.ConditionStatus.MEASURED]
    from qpsfly.figures import failure_rates

    png = failure_rates([s.condition.name for s in measured], [s.fraction for s in measured],
                        [s.low for s in measured], [s.high for s in measured],
                        [r["worst_violation"] for r in result.rows], args.out / "montecarlo.png",
                        title=f"{mission.name}: {summary.runs} runs, failure rates")
    progress.say(f"wrote {args.out / 'summary.json'}, {png}")
    worst = mc.worst_indices(result.rows, args.save_worst)
    if worst:
        folder = args.out / "worst"
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise mc.MonteCarloError(f"{folder}: cannot create ({exc.strerror or exc})") \
                from None
        by_index = {r["seed_index"]: r for r in result.rows}
        for i in worst:
            flight = mc.fly_run(setup, i)
            again = mc.record_of(setup, flight).values
            stored = by_index[i]
            differs = [k for k, _ in mc.COLUMNS if k not in mc.WALL_COLUMNS
                       and not _same(again[k], stored[k])]
            path = mc.write_run_log(setup, flight, folder / f"run-{i:06d}.mcap",
                                    mission=mission, elevation_map=elevation_map)
            note = "" if not differs else (f" (warning: re-flown here it differs from the "
                                           f"stored row in {', '.join(differs[:4])})")
            progress.say(f"worst run {i}: worst normalised violation "
                         f"{stored['worst_violation']:+.3f}, "
                         f"{'passed' if stored['passed'] else 'failed'} -> {path}{note}")
    return 0


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def _plan_and_map(mission, plan_path: Path | None, map_path: Path | None, progress):
    """The plan (planned now unless given) and the mission's map (built unless given; of a
    map.tif, its window around the plan, in memory)."""
    elevation_map = None
    if map_path is not None:
        from qpsfly.terrain.tiled import load_map

        elevation_map = load_map(map_path)
    if plan_path is not None:
        from qpsfly.formats.plan_json import read_plan

        plan = read_plan(plan_path)
        if elevation_map is None:
            from qpsfly.terrain import build_mission_map

            elevation_map = build_mission_map(mission, progress=progress)
    else:
        from qpsfly.app.pipeline import run_planning

        result = run_planning(mission, elevation_map=elevation_map, progress=progress,
                              workers=1)
        plan, elevation_map = result.plan, result.elevation_map
    from qpsfly.app.batch import map_around

    return plan, map_around(elevation_map, mission, plan)


def _batch(args: argparse.Namespace) -> int:
    from qpsfly.app import batch as bt
    from qpsfly.app.progress import Progress

    progress = Progress(quiet=args.quiet)
    try:
        mission, elevation_map, mission_path = bt.load_inputs(args.mission, args.settings,
                                                              args.map, progress)
        pairs = bt.read_pairs(args.pairs)
        setup = bt.build_setup(mission, elevation_map, pairs, fly=args.fly,
                               mission_path=mission_path, out_dir=args.out)
        progress.say(f"batch: {len(pairs)} pairs over the map of {mission.name}, key "
                     f"{setup.key}")
        result = bt.run_batch(setup, args.out, workers=args.workers, scheduler=args.scheduler,
                              chunk=args.chunk, connect_timeout_s=args.connect_timeout_s,
                              progress=progress)
    finally:
        progress.close()
    ok = sum(1 for r in result.rows if r["ok"])
    for r in result.rows:
        if r["ok"]:
            flown = ""
            if r["fly_status"] is not None:
                flown = (f"; flown: {r['fly_status']}, check {r['check_verdict'] or '-'}"
                         + (f" ({r['check_failed']})" if r["check_failed"] else ""))
            progress.say(f"  {r['pair_index']:4d} {r['name']}: {r['path_length_m']:.1f} m, "
                         f"{r['duration_s']:.2f} s flight, planned in {r['plan_wall_s']:.2f} s"
                         + flown)
        else:
            progress.say(f"  {r['pair_index']:4d} {r['name']}: error: {r['error']}")
    progress.say(f"{ok}/{len(result.rows)} pairs planned ({result.planned} now, "
                 f"{result.skipped} before) -> {result.table}")
    return 0
