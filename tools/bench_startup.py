"""Start-up benchmark of the ``qpsfly`` command line: fresh processes, median of a few runs.

Prints four figures, each against its target:

* ``qpsfly --help`` wall time (< 0.3 s);
* a warm ``qpsfly plan missions/ua_campus.toml --map map.npz -o plan.json`` wall time
  (< 0.8 s; numba cache and map already there);
* that plan's overhead: process wall minus the plan's own ``timings`` sum (< 0.4 s);
* the first ``qpsfly plan`` after a fresh install (< 5 s): every run gets an empty numba
  cache (``NUMBA_CACHE_DIR``), so it pays the JIT compilation a new install pays.

And, without a target, the whole life of a ``qpsfly sitl --speedup max --duration 1 --log``
process (start-up, one second of sim time on the ground, the log's close, exit): what a
test or a batch pays per SITL run on top of its flight.

The map is built once (not timed) unless ``--map`` names one. Nothing here gates CI.

Usage: python tools/bench_startup.py [--runs N] [--cold-runs N] [--map map.npz]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "missions" / "ua_campus.toml"

TARGET_HELP_S = 0.3
TARGET_WARM_PLAN_S = 0.8
TARGET_OVERHEAD_S = 0.4
TARGET_COLD_PLAN_S = 5.0


def qpsfly_command() -> list[str]:
    """The installed console script next to this interpreter, else ``python -m qpsfly``."""
    script = Path(sys.executable).with_name("qpsfly")
    return [str(script)] if script.exists() else [sys.executable, "-m", "qpsfly"]


def timed_run(args: list[str], env: dict[str, str] | None = None) -> float:
    """Wall seconds of one fresh process; raises on a non-zero exit."""
    t0 = time.perf_counter()
    proc = subprocess.run([*qpsfly_command(), *args], capture_output=True, text=True,
                          env=env, check=False)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"qpsfly {' '.join(args)} exited {proc.returncode}: "
                         f"{proc.stderr.strip()[-500:]}")
    return wall


def plan_args(map_path: Path, out: Path) -> list[str]:
    return ["plan", str(MISSION), "--map", str(map_path), "-o", str(out), "-q"]


def report(name: str, values: list[float], target_s: float | None) -> bool:
    """Print the median against ``target_s``; True when met (None: no target, False)."""
    median = statistics.median(values)
    ok = target_s is not None and median < target_s
    runs = ", ".join(f"{v:.3f}" for v in values)
    verdict = (f"target < {target_s:g} s   {'OK' if ok else 'MISSED'}" if target_s is not None
               else "(no target)")
    print(f"{name:<44} {median:7.3f} s   {verdict}   (runs: {runs})", flush=True)
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5, help="runs per warm figure (median)")
    ap.add_argument("--cold-runs", type=int, default=3, help="runs with an empty numba cache")
    ap.add_argument("--map", type=Path, help="campus map.npz (default: build one first)")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="qpsfly-bench-startup-") as tmp:
        tmp_dir = Path(tmp)
        map_path = args.map
        if map_path is None:
            map_path = tmp_dir / "map.npz"
            print(f"building the campus map -> {map_path} (not timed)", flush=True)
            timed_run(["terrain", "build", "--mission", str(MISSION), "-o", str(map_path)])
        out = tmp_dir / "plan.json"
        results = []

        help_s = [timed_run(["--help"]) for _ in range(args.runs)]
        results.append(report("qpsfly --help", help_s, TARGET_HELP_S))

        timed_run(plan_args(map_path, out))  # warms the numba cache
        warm_s, overhead_s = [], []
        for _ in range(args.runs):
            wall = timed_run(plan_args(map_path, out))
            timings = json.loads(out.read_text())["timings"]
            warm_s.append(wall)
            overhead_s.append(wall - sum(float(v) for v in timings.values()))
        results.append(report("warm qpsfly plan (campus, --map)", warm_s, TARGET_WARM_PLAN_S))
        results.append(report("  overhead (wall - plan timings)", overhead_s, TARGET_OVERHEAD_S))

        cold_s = []
        for n in range(args.cold_runs):
            cache = tmp_dir / f"numba-cache-{n}"
            env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
            cold_s.append(timed_run(plan_args(map_path, out), env=env))
            shutil.rmtree(cache, ignore_errors=True)
        results.append(report("first qpsfly plan after install (no JIT cache)", cold_s,
                              TARGET_COLD_PLAN_S))

        sitl_args = ["sitl", "--speedup", "max", "--duration", "1", "--log",
                     str(tmp_dir / "sitl.mcap")]
        timed_run(sitl_args)  # warms the numba cache of the SITL's kernels
        sitl_s = [timed_run(sitl_args) for _ in range(args.runs)]
        report("qpsfly sitl, 1 s at --speedup max, --log", sitl_s, None)
    print(f"{sum(results)}/{len(results)} targets met ({os.cpu_count()} CPUs, load "
          f"{os.getloadavg()[0]:.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
