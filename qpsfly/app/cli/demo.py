"""``qpsfly demo``: the paper's campus mission end to end (:mod:`qpsfly.app.demo`).

Building the parser imports nothing heavy: :mod:`qpsfly.app.demo` (numpy, the planner, the
link) loads in the handler.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

DESCRIPTION = (
    "Terrain (synthetic campus LAS, cached) -> elevation map -> plan (A* + bisection) -> SITL "
    "in a separate process -> MAVLink 2 over UDP loopback: upload, arm, AUTO (or an offboard "
    "setpoint stream) -> MCAP log -> qpsfly check -> report figures -> a table beside the "
    "paper's Table 3. Exit 0 only if the flight completed and every check passed."
)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="the paper's campus mission end to end (terrain, plan, SITL, MAVLink, log, check)",
        description=DESCRIPTION,
    )
    p.add_argument("--out", type=Path, default=Path("qpsfly-demo"),
                   help="output directory (default ./qpsfly-demo)")
    p.add_argument("--mission", type=Path, default=None,
                   help="mission TOML (default: the shipped campus mission, ua_campus)")
    p.add_argument("--offboard", action="store_true",
                   help="stream the plan as GUIDED setpoints instead of uploading a mission")
    p.add_argument("--speedup", default="max", help="SITL speed-up: a number or 'max' (default)")
    p.add_argument("--no-report", action="store_true", help="skip the report figures")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="no stage progress (the report on stdout stays)")
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    from qpsfly.app.demo import run_demo

    os.environ.setdefault("MPLBACKEND", "Agg")
    t0 = time.perf_counter()
    result = run_demo(
        mission_path=args.mission,
        out_dir=args.out,
        offboard=args.offboard,
        speedup=args.speedup,
        report=not args.no_report,
        quiet_progress=args.quiet,
    )
    print(f"demo wall time {time.perf_counter() - t0:.1f} s", flush=True)
    return 0 if result.ok else 1
