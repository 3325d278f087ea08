"""Benchmark of the non-stop trajectory core: min-snap solve time and time allocation vs T_lb.

Prints
  * the solve time of ``min_snap_trajectory`` for 10 / 100 / 1000 / 2000 segments (best of
    ``--repeats`` on a seeded random 3D polyline);
  * for a synthetic campus-like polyline (900 m horizontal, 10 waypoints, corners 20..120
    deg, 30 m of climbs, 25 m of descents) and for the same 900 m as a straight line with
    10 collinear waypoints: the allocated time T, the lower bound T_lb, the ratio T / T_lb
    with the limits beside it, the globally scaled start without the per-segment shape
    refinement, which limit binds, and the allocation's run time.

Benchmarks measure; nothing here gates CI.

    python tools/bench_min_snap.py [--repeats N] [--seed N]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from qpsfly.dynamics.limits import KinematicLimits, max_horizontal_accel
from qpsfly.dynamics.min_snap import min_snap_trajectory
from qpsfly.dynamics.time_allocation import allocate_durations


def campus_like() -> np.ndarray:
    """900 m horizontal, 10 waypoints, corners 20..120 deg, 30 m of climbs, 25 m of descents."""
    lengths = [60.0, 140.0, 90.0, 45.0, 150.0, 80.0, 120.0, 70.0, 145.0]
    turns = np.radians([20.0, -45.0, 90.0, -120.0, 35.0, 60.0, -30.0, 100.0])
    dz = [10.0, 12.0, 8.0, 0.0, -10.0, 0.0, -15.0, 0.0, 0.0]
    heading = np.concatenate([[0.3], 0.3 + np.cumsum(turns)])
    p = [np.array([0.0, 0.0, 753.0])]
    for length, h, z in zip(lengths, heading, dz):
        p.append(p[-1] + [length * math.cos(h), length * math.sin(h), z])
    return np.array(p)


def straight_line() -> np.ndarray:
    return np.column_stack([np.linspace(0.0, 900.0, 10), np.zeros(10), np.full(10, 753.0)])


def bench_solve(repeats: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    print(f"min_snap_trajectory solve time (best of {repeats}):")
    min_snap_trajectory([[0, 0, 0], [1, 0, 0], [2, 1, 0]], [1.0, 1.0])  # warm up
    for k in (10, 100, 1000, 2000):
        wp = np.cumsum(rng.normal(scale=40.0, size=(k + 1, 3)), axis=0)
        durations = np.ceil(rng.uniform(1.0, 12.0, size=k) * 1000.0) / 1000.0
        best = math.inf
        for _ in range(repeats):
            start = time.perf_counter()
            min_snap_trajectory(wp, durations)
            best = min(best, time.perf_counter() - start)
        print(f"  {k:5d} segments: {best * 1e3:8.3f} ms")


def _binding(usage) -> str:
    named = {"speed": usage.horizontal_speed, "climb": usage.climb_rate,
             "descent": usage.descent_rate, "tilt": usage.tilt}
    return ", ".join(f"{k} {v:.3f}" for k, v in named.items() if v is not None)


def bench_allocation() -> None:
    limits = KinematicLimits.defaults()
    a_max = max_horizontal_accel(limits, None)
    print(f"\ntime allocation, limits: {limits.horizontal_speed_max_m_s:g} m/s horizontal, "
          f"{limits.climb_rate_max_m_s:g} / {limits.descent_rate_max_m_s:g} m/s up / down, "
          f"{limits.tilt_max_deg:g} deg tilt (a_max = {a_max:.2f} m/s^2)")
    for name, wp in (("campus-like", campus_like()), ("straight line", straight_line())):
        start = time.perf_counter()
        alloc = allocate_durations(wp, limits, a_max)
        elapsed = time.perf_counter() - start
        plain = allocate_durations(wp, limits, a_max, refine=False)
        lb = alloc.lower_bound
        print(f"  {name}: {lb.horizontal_length_m:.0f} m, {wp.shape[0]} waypoints")
        print(f"    T_lb = max(T_h {lb.T_h:.1f}, T_up {lb.T_up:.1f}, T_down {lb.T_down:.1f})"
              f" = {lb.T_lb:.1f} s")
        print(f"    allocated T = {alloc.total_s:.3f} s, T / T_lb = {alloc.ratio:.3f} "
              f"({elapsed * 1e3:.0f} ms, {alloc.evaluations} evaluations)")
        print(f"    without shape refinement: T = {plain.total_s:.3f} s, "
              f"T / T_lb = {plain.ratio:.3f}")
        print(f"    limit use: {_binding(alloc.usage)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    bench_solve(args.repeats, args.seed)
    bench_allocation()


if __name__ == "__main__":
    main()
