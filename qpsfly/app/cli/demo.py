"""``qpsfly demo``: the paper's campus mission end to end (:mod:`qpsfly.app.demo`)."""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from qpsfly.app import demo as _demo
from qpsfly.app.demo import DEFAULT_MISSION, _say, run_demo


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="the paper's campus mission end to end (terrain, plan, SITL, MAVLink, log, check)",
        description=_demo.__doc__.split("\n\n")[1],
    )
    p.add_argument("--out", type=Path, default=Path("qpsfly-demo"),
                   help="output directory (default ./qpsfly-demo)")
    p.add_argument("--mission", type=Path, default=DEFAULT_MISSION,
                   help="mission TOML (default: the paper's campus mission)")
    p.add_argument("--offboard", action="store_true",
                   help="stream the plan as GUIDED setpoints instead of uploading a mission")
    p.add_argument("--speedup", default="max", help="SITL speed-up: a number or 'max' (default)")
    p.add_argument("--no-report", action="store_true", help="skip the report figures")
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    t0 = time.perf_counter()
    result = run_demo(
        mission_path=args.mission,
        out_dir=args.out,
        offboard=args.offboard,
        speedup=args.speedup,
        report=not args.no_report,
    )
    _say(f"demo wall time {time.perf_counter() - t0:.1f} s")
    return 0 if result.ok else 1
