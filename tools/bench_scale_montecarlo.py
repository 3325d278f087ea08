"""Monte Carlo throughput on a local Dask cluster of 1 and of 2 workers.

Plans ``missions/hairpin.toml`` (a short non-stop mission on the generated bench scene,
drag, the four limits, the disturbance observer) once, then flies the same N seeded runs
(the ``qpsfly montecarlo`` defaults for the mission) on a LocalCluster of 1 worker and of 2
workers (processes, one thread each) and prints:

* throughput, runs per second of wall time (from the first submit to the last result;
  the cluster's start-up and each worker's first load of the numba kernels are left out:
  every worker flies one run before the clock starts);
* the speed-up of 2 workers over 1 (target >= 1.8 on 2 cores);
* the per-task overhead, ``(workers x wall - summed task wall time) / (workers x wall)``
  (target < 5 %): scheduling, serialisation, result transfer and idle workers at the end;
* the tasks' summed CPU time beside their wall time: on a machine whose cores other jobs
  use, two workers' tasks take longer in wall time than one worker's for the same CPU time,
  which is contention, not scheduling overhead;
* that the rows of both runs agree (the same seeds give the same results).

Benchmarks measure; nothing here gates CI. On a shared machine the load average is
printed: other jobs take cores from the workers and lower the speed-up.

    python tools/bench_scale_montecarlo.py [--runs N] [--mission M.toml]
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _warm(setup) -> float:
    from qpsfly.app import montecarlo as mc

    t0 = time.perf_counter()
    mc.fly_run(setup, 0)
    return time.perf_counter() - t0


def _timed_chunk(setup, indices):
    """fly_chunk, and the chunk's CPU time (s) in every row (``task_cpu_s``)."""
    from qpsfly.app import montecarlo as mc

    c0 = time.process_time()
    rows = mc.fly_chunk(setup, indices)
    cpu = time.process_time() - c0
    for r in rows:
        r["task_cpu_s"] = cpu
    return rows


def measure(setup, runs: int, workers: int) -> dict:
    from qpsfly.app.distributed import chunk_size_for, dask_client, run_chunks

    rows: list[dict] = []
    with dask_client(workers) as client:
        client.run(_warm, setup)  # every worker loads the kernels before the clock starts
        size = chunk_size_for(runs, workers)
        t0 = time.perf_counter()
        run_chunks(client, _timed_chunk, setup, list(range(runs)), size, rows.extend)
        wall = time.perf_counter() - t0
    # chunk k holds runs k*size .. (k+1)*size - 1; each of its rows carries its wall time
    tasks = {r["seed_index"] // size: r["task_wall_s"] for r in rows}
    cpu = {r["seed_index"] // size: r["task_cpu_s"] for r in rows}
    busy = sum(tasks.values())
    return {"workers": workers, "wall_s": wall, "runs_per_s": runs / wall, "tasks": len(tasks),
            "chunk": size, "busy_s": busy, "cpu_s": sum(cpu.values()),
            "overhead": (workers * wall - busy) / (workers * wall),
            "rows": sorted(rows, key=lambda r: r["seed_index"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=640)
    ap.add_argument("--mission", type=Path, default=REPO / "missions" / "hairpin.toml")
    args = ap.parse_args()

    from qpsfly.app import montecarlo as mc
    from qpsfly.app.pipeline import run_planning
    from qpsfly.mission import load_mission

    mission = load_mission(args.mission)
    t0 = time.perf_counter()
    result = run_planning(mission, workers=2)
    plan = result.plan
    print(f"{mission.name}: planned in {time.perf_counter() - t0:.1f} s, "
          f"{plan.trajectory.value}, {plan.total_time_s:.2f} s flight + "
          f"{mc.DEFAULT_SETTLE_S:g} s hold")
    setup = mc.build_setup(mission, plan, result.elevation_map,
                           mc.MonteCarloSpread.for_mission(mission), seed=0)
    one_run = min(_warm(setup) for _ in range(3))
    print(f"one run in this process: {one_run * 1000:.0f} ms "
          f"({(plan.total_time_s + mc.DEFAULT_SETTLE_S) / one_run:.0f}x real time)")
    print(f"load average before: {', '.join(f'{v:.2f}' for v in os.getloadavg())}; "
          f"{os.cpu_count()} CPUs")
    results = [measure(setup, args.runs, w) for w in (1, 2)]
    for r in results:
        print(f"{r['workers']} worker(s): {args.runs} runs in {r['wall_s']:.2f} s = "
              f"{r['runs_per_s']:.2f} runs/s; {r['tasks']} tasks of {r['chunk']} runs, "
              f"summed task time {r['busy_s']:.2f} s (CPU {r['cpu_s']:.2f} s), per-task overhead "
              f"{100 * r['overhead']:.1f} % (target < 5 %); the workers got "
              f"{100 * r['cpu_s'] / (r['workers'] * r['wall_s']):.0f} % of {r['workers']} "
              "core(s)")
    speedup = results[1]["runs_per_s"] / results[0]["runs_per_s"]
    print(f"speed-up 2 workers / 1 worker: {speedup:.2f}x (target >= 1.8x on 2 cores)")
    print(f"load average after: {', '.join(f'{v:.2f}' for v in os.getloadavg())}")

    def same(a, b) -> bool:
        return a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b))

    agree = all(same(a[k], b[k]) for a, b in zip(results[0]["rows"], results[1]["rows"])
                for k in a if k not in (*mc.WALL_COLUMNS, "task_cpu_s"))
    print(f"rows of 1 and 2 workers identical (wall times aside): {agree}")
    summary = mc.summarise(setup, results[1]["rows"])
    print(summary.format_table())


if __name__ == "__main__":
    main()
