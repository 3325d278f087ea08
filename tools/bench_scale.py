#!/usr/bin/env python3
"""City scale in one run: terrain, planning against mission length, Monte Carlo throughput.

Runs the three scale benchmarks one after the other, each in its own process (so that each
reports its own peak RSS and none inherits the other's memory), and prints their figures:

1. ``tools/bench_scale_terrain.py``: map.tif build time and peak RSS against points and area
   (LAZ tiles of growing size), and a 10 km mission planned over a 30 km x 30 km city in
   bounded memory (target < 2 GB peak RSS);
2. ``tools/bench_scale_plan.py``: plan time against mission length (1, 2, 4, 8, 16 km; the
   simplification's time per km at 16 km over that at 2 km, target <= 2) and the warm 10 km
   spatial planning plus full-stop timing (target < 10 s);
3. ``tools/bench_scale_montecarlo.py``: Monte Carlo throughput with 1 and 2 workers, the
   speed-up (target >= 1.8 on 2 cores) and the per-task overhead (target < 5 %).

The 30 km city takes minutes to write; ``--city FILE.tif`` keeps it for the next run (or
``--quick`` plans over a 12 km city and builds the quick LAZ set). Nothing here gates CI.

Usage: ``python tools/bench_scale.py [--quick] [--city FILE.tif] [--runs N]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

TOOLS = Path(__file__).resolve().parent


def _run(title: str, script: str, args: list[str]) -> int:
    print(f"\n=== {title} ({script} {' '.join(args)})", flush=True)
    t0 = time.perf_counter()
    rc = subprocess.call([sys.executable, str(TOOLS / script), *args])
    print(f"=== {script}: exit {rc}, {time.perf_counter() - t0:.0f} s", flush=True)
    return rc


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="a 12 km city, the quick LAZ set, 2-8 km missions, 80 runs")
    ap.add_argument("--city", help="the city map.tif for part 1 (written if missing)")
    ap.add_argument("--runs", type=int, default=None, help="Monte Carlo runs (default 640)")
    args = ap.parse_args()
    print(f"load average before: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    terrain = ["--laz", "quick", "--size-km", "12"] if args.quick else []
    if args.city:
        terrain += ["--city", args.city]
    plan = ["--lengths-km", "2", "4", "8"] if args.quick else []
    runs = args.runs if args.runs is not None else (80 if args.quick else None)
    montecarlo = [] if runs is None else ["--runs", str(runs)]
    codes = [
        _run("terrain: build and city-scale planning", "bench_scale_terrain.py", terrain),
        _run("planning against mission length", "bench_scale_plan.py", plan),
        _run("Monte Carlo throughput", "bench_scale_montecarlo.py", montecarlo),
    ]
    print(f"\nload average after: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return max(codes)


if __name__ == "__main__":
    raise SystemExit(main())
