"""`qpsfly check` and `qpsfly report`: thin wrappers over check.py and report.py.

Exit codes of ``check``: 0 every safety condition measured and no row fails, 1 some row
fails, 3 inconclusive (no row fails but a safety condition was not measured: no terrain, no
limits...), 2 unreadable input or bad usage (one line).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = ["load_plan_file", "load_terrain", "register"]


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", type=Path, metavar="RUN.mcap", help="flight log written by qpsfly")
    p.add_argument("--plan", type=Path, help="plan.json to check against (default: the "
                   "log's /mission/plan)")
    p.add_argument("--map", type=Path, dest="map_path", metavar="MAP.npz",
                   help="elevation map for clearance (default: the log's /terrain/grid)")
    p.add_argument("--recover", action="store_true",
                   help="read a log whose writer was killed (no summary/footer)")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "check", help="assert the safety conditions on a flight log",
        description="Check a flight log: the paper's safety conditions (rotor speed <= "
        "s_max, tracking error <= delta, clearance > epsilon) and the mission's limits "
        "(max_altitude_agl; horizontal speed, climb and descent rate from the logged "
        "velocity, tilt from the logged Euler angles), "
        "waypoint arrivals, mission completion, NaN, gaps, log-time order, safety violations, "
        "and that the limits the log records agree. Limits: command line, else --plan, else "
        "the log. Exit 0 pass, 1 a row fails, 3 inconclusive (a safety condition not "
        "measured, e.g. no terrain: pass --map), 2 bad input.",
    )
    _add_common(p)
    p.add_argument("--json", action="store_true", help="machine-readable output on stdout")
    p.add_argument("--junit-xml", type=Path, metavar="FILE",
                   help="also write the rows as JUnit XML test cases (FAIL = failure, "
                   "SKIP / n/a / INCONCLUSIVE = skipped) for CI systems")
    p.add_argument("--s-max", type=float, help="rotor speed bound, rad/s (default: log)")
    p.add_argument("--delta", type=float, help="tracking-error bound, m (default: log)")
    p.add_argument("--epsilon", type=float, help="clearance bound, m (default: log)")
    p.add_argument("--max-altitude-agl", type=float, metavar="M",
                   help="ceiling above the DSM, m (default: plan, else the log's mission; "
                   "none: not applicable)")
    for flag, dest, what in (
            ("--speed-max", "speed_max", "horizontal ground speed limit, m/s"),
            ("--climb-max", "climb_max", "climb rate limit, m/s"),
            ("--descent-max", "descent_max", "descent rate limit, m/s"),
            ("--tilt-max", "tilt_max", "tilt limit (body z from world up), deg")):
        p.add_argument(flag, type=float, dest=dest, metavar="V",
                       help=f"{what} (default: plan, else the log; none: not applicable)")
    p.add_argument("--sample-period", type=float, help="sample period, s (default: log)")
    p.add_argument("--time-tolerance", type=float, default=0.05,
                   help="absolute arrival-time tolerance, s (default 0.05; the tolerance "
                   "is max(this, rel * t_n))")
    p.add_argument("--time-tolerance-rel", type=float, default=0.01,
                   help="relative arrival-time tolerance (default 0.01)")
    p.set_defaults(func=_cmd_check)

    r = subparsers.add_parser(
        "report", help="plots and an arrival-time summary of a flight log",
        description="Write PNG figures (3D path over terrain, rotor speeds, position, "
        "tracking error) and summary.md / summary.json to DIR.",
    )
    _add_common(r)
    r.add_argument("-o", "--output", type=Path, required=True, metavar="DIR")
    r.set_defaults(func=_cmd_report)


@contextmanager
def _malformed_as_log_error(path: Path) -> Iterator[None]:
    """A log whose messages lack the fields qpsfly writes is bad input, not a crash."""
    from qpsfly.errors import LogError

    try:
        yield
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        raise LogError(f"{path}: malformed log content ({type(exc).__name__}: {exc})") \
            from None


def load_terrain(path: Path | None) -> Any:
    """--map FILE -> TerrainBoxes (None without a path)."""
    if path is None:
        return None
    from qpsfly.errors import LogError
    from qpsfly.telemetry.check import TerrainBoxes

    try:
        from qpsfly.terrain import ElevationMap
        from qpsfly.terrain.tiled import TiledMap, is_tiled_path
    except ImportError as exc:  # pragma: no cover - terrain ships with qpsfly
        raise LogError(f"--map needs qpsfly.terrain ({exc})") from None
    if is_tiled_path(path):
        with TiledMap.open(path) as tiled:
            if tiled.nx * tiled.ny > MAX_CHECK_CELLS:
                raise LogError(
                    f"{path}: {tiled.nx} x {tiled.ny} cells is too large to check against "
                    "whole; leave out --map to check against the log's /terrain/grid (the "
                    "window a SITL flying from this map.tif logs)")
            from types import SimpleNamespace

            t = tiled
            m = SimpleNamespace(  # M only: the check reads no expansion
                elevation=t.layers(0.0).window("elevation", t.i0, t.i0 + t.nx, t.j0,
                                               t.j0 + t.ny),
                i0=t.i0, j0=t.j0, resolution=t.resolution, meta=t.meta)
            return TerrainBoxes.from_map(m, source=str(path))
    return TerrainBoxes.from_map(ElevationMap.load(path), source=str(path))


#: Largest map.tif ``--map`` reads whole (about 12 bytes a cell in memory).
MAX_CHECK_CELLS = 50_000_000


def load_plan_file(path: Path | None) -> Any:
    if path is None:
        return None
    from qpsfly.formats.plan_json import read_plan

    return read_plan(path)


def _cmd_check(args: argparse.Namespace) -> int:
    from qpsfly.app.cli.startup import start_up

    # the whole check counts as start-up for the collector: what it decodes from the log
    # (about 10^5 messages for a campus flight) lives until the verdict
    with start_up():
        from qpsfly.telemetry.check import CheckLimits, check_log
        from qpsfly.telemetry.reader import open_log

        plan = load_plan_file(args.plan)
        terrain = load_terrain(args.map_path)
        log = open_log(args.log, recover=args.recover)
        with _malformed_as_log_error(args.log):
            limits = CheckLimits.from_log(
                log, plan, rotor_speed_max_rad_s=args.s_max, tracking_error_max_m=args.delta,
                epsilon_m=args.epsilon, max_altitude_agl_m=args.max_altitude_agl,
                sample_period_s=args.sample_period, horizontal_speed_max_m_s=args.speed_max,
                climb_rate_max_m_s=args.climb_max, descent_rate_max_m_s=args.descent_max,
                tilt_max_deg=args.tilt_max, time_tolerance_s=args.time_tolerance,
                time_tolerance_rel=args.time_tolerance_rel,
            )
            report = check_log(log, plan=plan, terrain=terrain, limits=limits)
    if args.junit_xml is not None:
        from qpsfly.telemetry.junit import write_junit_xml

        write_junit_xml(report, args.junit_xml)
    if args.json:
        json.dump(report.to_dict(), sys.stdout, indent=2, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(report.format_table())
    return report.verdict.exit_code


def _cmd_report(args: argparse.Namespace) -> int:
    from qpsfly.telemetry.reader import open_log
    from qpsfly.telemetry.report import write_report

    plan = load_plan_file(args.plan)
    terrain = load_terrain(args.map_path)
    log = open_log(args.log, recover=args.recover)
    with _malformed_as_log_error(args.log):
        result = write_report(log, args.output, plan=plan, terrain=terrain)
    print(result.summary_markdown)
    for path in result.files:
        print(f"wrote {path}")
    return 0
