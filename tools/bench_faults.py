#!/usr/bin/env python3
"""Fault injection: fly a mission through a lossy, duplicating, reordering link, many times.

Each run starts a SITL vehicle (``--speedup 5`` by default, with the mission so it has its
terrain and limits, logging to MCAP), puts a seeded :class:`qpsfly.testing.relay.LossyRelay`
between it and ``qpsfly fly``, flies the planned mission, stops the vehicle and runs
``qpsfly check`` on the vehicle's log against the plan and the map. It prints one line per
run and then how many runs completed and how many logs passed the check.

Defaults: the campus mission, 10 runs, 30 % of datagrams dropped, 10 % duplicated, 20 %
reordered (each way). Usage::

    python tools/bench_faults.py [--mission M.toml] [--runs 10] [--speedup 5]
                                 [--drop 0.3] [--duplicate 0.1] [--reorder 0.2] [--seed 0]

The figures depend on the host's load; nothing here gates a test (the suite runs a short,
seeded version of the same loop in tests/test_faults.py).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import qpsfly.protocol  # noqa: F401  (MAVLink 2 before pymavlink.mavutil)
from qpsfly.testing.faults import fly_through_faults, run_qpsfly

REPO = Path(__file__).resolve().parents[1]
CAMPUS = REPO / "missions" / "ua_campus.toml"


def prepare(mission: Path, out: Path) -> tuple[Path, Path]:
    """Build the mission's map and plan once: (plan.json, map.npz)."""
    map_path, plan_path = out / "map.npz", out / "plan.json"
    for args in (("terrain", "build", "--mission", str(mission), "-o", str(map_path)),
                 ("plan", str(mission), "--map", str(map_path), "-o", str(plan_path), "-q")):
        r = run_qpsfly(*args, timeout_s=600)
        if r.returncode != 0:
            why = r.stderr.strip()[-300:]
            raise SystemExit(f"bench_faults: {' '.join(args[:2])} failed: {why}")
    return plan_path, map_path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mission", type=Path, default=CAMPUS)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--speedup", default="5")
    ap.add_argument("--drop", type=float, default=0.3)
    ap.add_argument("--duplicate", type=float, default=0.1)
    ap.add_argument("--reorder", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=0, help="seed of the first run (then +1 each)")
    ap.add_argument("--keep", type=Path, help="keep plans and logs in this folder")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="qpsfly-faults-") as scratch:
        out = args.keep or Path(scratch)
        out.mkdir(parents=True, exist_ok=True)
        plan_path, map_path = prepare(args.mission, out)
        print(f"{args.mission.name}: {args.runs} runs at --speedup {args.speedup}; link drops "
              f"{args.drop:.0%}, duplicates {args.duplicate:.0%}, reorders {args.reorder:.0%}")
        runs = []
        for k in range(args.runs):
            run = fly_through_faults(args.mission, plan_path, map_path, out,
                                     seed=args.seed + k, speedup=args.speedup, drop=args.drop,
                                     duplicate=args.duplicate, reorder=args.reorder)
            runs.append(run)
            s = run.relay_stats
            print(f"  seed {run.seed:3d}: fly exit {run.fly_code}, check exit "
                  f"{run.check_code}, {run.wall_s:5.1f} s wall; relay {s['in']} in, "
                  f"{s['dropped']} dropped, {s['duplicated']} duplicated, "
                  f"{s['reordered']} reordered | {run.fly_tail} | {run.check_tail}")
        done = sum(r.completed for r in runs)
        good = sum(r.completed and r.passed for r in runs)
        print(f"completed {done}/{len(runs)}; flown logs passing qpsfly check "
              f"{good}/{done} (target: >= 9 of 10 completed, every flown log passing)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
