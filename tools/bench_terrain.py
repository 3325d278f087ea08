"""Benchmark: the whole synthetic campus LAS -> ElevationMap (target: < 10 s).

Generates the campus once (not timed), then times ``build_map`` on the whole file (read,
CRS transform, cell maxima, hole filling, Minkowski expansion, discretisation) and the
mission's cropped map. Prints points, wall time, points/s and the ratio to the target.

    python tools/bench_terrain.py [--repeat N]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

TARGET_S = 10.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="timed runs (default 3)")
    args = parser.parse_args()

    import laspy

    from qpsfly.mission import load_mission
    from qpsfly.terrain import build_map, build_mission_map, synthesize_campus

    mission_path = Path(__file__).resolve().parents[1] / "missions" / "ua_campus.toml"
    mission = load_mission(mission_path)
    with tempfile.TemporaryDirectory(prefix="qpsfly-bench-") as tmp:
        t0 = time.perf_counter()
        las_path = synthesize_campus(Path(tmp) / "ua_campus.las")
        gen_s = time.perf_counter() - t0
        with laspy.open(las_path) as reader:
            n_points = reader.header.point_count
        print(
            f"campus LAS: {n_points} points, {las_path.stat().st_size / 1e6:.1f} MB, "
            f"generated in {gen_s:.2f} s (not timed below)"
        )

        runs = []
        for _ in range(max(1, args.repeat)):
            t0 = time.perf_counter()
            emap = build_map(
                [las_path],
                mission.frame,
                resolution=mission.terrain.resolution_m,
                clearance=mission.safety.clearance_m,
            )
            runs.append(time.perf_counter() - t0)
        ny, nx = emap.shape
        first, best = runs[0], min(runs)
        print(
            f"whole campus map: {nx} x {ny} cells at {emap.resolution:g} m, "
            f"{emap.meta['cells_filled']} cells filled"
        )
        print(f"  wall time first run {first:.2f} s, best of {len(runs)} {best:.2f} s")
        print(f"  points/s {n_points / best:,.0f} (best), {n_points / first:,.0f} (first)")
        print(
            f"  target {TARGET_S:.0f} s: ratio target/first = {TARGET_S / first:.1f}x "
            f"({'met' if first < TARGET_S else 'NOT met'})"
        )

        import os

        os.environ["QPSFLY_CACHE"] = tmp
        t0 = time.perf_counter()
        cropped = build_mission_map(mission, files=[las_path])
        crop_s = time.perf_counter() - t0
        cy, cx = cropped.shape
        print(
            f"mission crop (start/goal box + {mission.terrain.margin_m:g} m): {cx} x {cy} "
            f"cells in {crop_s:.2f} s"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
