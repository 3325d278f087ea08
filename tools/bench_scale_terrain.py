"""City-scale terrain: planning a 10 km mission over a 30 km x 30 km map.tif in bounded memory,
and the map build's time and memory against points and area.

Part 1 writes a synthetic city (deterministic from ``--seed``: rolling ground, 120 m street
blocks of 8-30 m buildings, parks, a few 60-150 m towers) straight to map.tif at 1 m cells
(a LAZ city at 3DEP density would be tens of GB), then plans a ~10 km diagonal mission from
it with ``qpsfly.app.pipeline.run_planning`` (the mission's ``[terrain] files`` is the
map.tif, read in a corridor), once with an empty tile cache and once with the cache the first
run left. Part 2 writes LAZ tiles (1 m cells of the same city, 3DEP-like densities) of growing
area and point density, one tile or a 2 x 2 mosaic, and builds each set into a map.tif
(``build_cog``, as ``qpsfly terrain build -o map.tif``).

Each measured step runs in its own process and reports that process's peak RSS
(``resource.getrusage(RUSAGE_SELF).ru_maxrss``) and wall times. Nothing here gates CI.

    python tools/bench_scale_terrain.py [--size-km 30] [--mission-km 10] [--seed 7] [--agl 50]
                                        [--city FILE.tif]
                                        [--skip-city] [--skip-laz] [--laz quick|full]
                                        [--simplification min_time|greedy] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ORIGIN = (32.2333, -110.9504, 0.0)
BLOCK_M = 120.0  # street block pitch
STREET_M = 20.0


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _mix(a: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser: uint64 -> well-mixed uint64 (a seeded, stateless hash)."""
    a = (a ^ (a >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    a = (a ^ (a >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return a ^ (a >> np.uint64(31))


def _uniform(seed: int, bx: np.ndarray, by: np.ndarray, salt: int) -> np.ndarray:
    """A deterministic uniform [0, 1) per (block x, block y, salt)."""
    with np.errstate(over="ignore"):  # wrapping uint64 arithmetic is the hash
        key = (bx.astype(np.int64).astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
               + by.astype(np.int64).astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
               + np.uint64(seed * 1_000_003 + salt))
        return (_mix(key) >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def city_height(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """The synthetic city's surface at ENU points (metres), metres AMSL."""
    ground = (700.0 + 30.0 * np.sin(x / 3000.0) * np.cos(y / 4000.0)
              + 8.0 * np.sin(x / 900.0 + y / 1300.0))
    bx, by = np.floor(x / BLOCK_M), np.floor(y / BLOCK_M)
    fx, fy = x - bx * BLOCK_M, y - by * BLOCK_M
    on_lot = (fx >= STREET_M) & (fy >= STREET_M)
    kind = _uniform(seed, bx, by, 1)
    h = 8.0 + 22.0 * _uniform(seed, bx, by, 2)
    h = np.where(kind < 0.03, 60.0 + 90.0 * _uniform(seed, bx, by, 3), h)  # towers
    h = np.where(kind > 0.85, 0.0, h)  # parks
    return ground + np.where(on_lot, h, 0.0)


def _block_heights(seed: int, bx: np.ndarray, by: np.ndarray) -> np.ndarray:
    """Building height (metres, 0 for a park) of blocks bx (n,) x by (m,) -> (m, n)."""
    gx, gy = np.meshgrid(bx, by)
    kind = _uniform(seed, gx, gy, 1)
    h = 8.0 + 22.0 * _uniform(seed, gx, gy, 2)
    h = np.where(kind < 0.03, 60.0 + 90.0 * _uniform(seed, gx, gy, 3), h)
    return np.where(kind > 0.85, 0.0, h)


def city_grid(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """:func:`city_height` on the grid y (m,) x x (n,) -> (m, n), by separable parts (the
    ground's sines split by the angle-sum identity, the blocks looked up once each)."""
    ground = (700.0 + 30.0 * np.outer(np.cos(y / 4000.0), np.sin(x / 3000.0))
              + 8.0 * (np.outer(np.cos(y / 1300.0), np.sin(x / 900.0))
                       + np.outer(np.sin(y / 1300.0), np.cos(x / 900.0))))
    bx, by = np.floor(x / BLOCK_M), np.floor(y / BLOCK_M)
    ux, ix = np.unique(bx, return_inverse=True)
    uy, iy = np.unique(by, return_inverse=True)
    h = _block_heights(seed, ux, uy)[np.ix_(iy, ix)]
    on_lot = np.outer(y - by * BLOCK_M >= STREET_M, x - bx * BLOCK_M >= STREET_M)
    ground += np.where(on_lot, h, 0.0)
    return ground


def _city_block(seed: int, d: float):
    def source(i_lo, i_hi, j_lo, j_hi):
        x = np.arange(i_lo, i_hi, dtype=np.float64) * d
        y = np.arange(j_lo, j_hi, dtype=np.float64) * d
        return city_grid(x, y, seed)
    return source


# -- child phases -------------------------------------------------------------------------

def phase_write_city(out: str, size_km: float, seed: int) -> dict:
    from qpsfly.frames import GeoPoint, LocalFrame
    from qpsfly.terrain.tiled import write_cog

    d = 1.0
    n = round(size_km * 1000.0 / d)
    i0 = j0 = -n // 2
    frame = LocalFrame(GeoPoint(*ORIGIN))
    t0 = time.perf_counter()
    write_cog(out, _city_block(seed, d), i0=i0, j0=j0, nx=n, ny=n, resolution_m=d,
              frame=frame, meta={"synthetic": "bench_scale_terrain city", "seed": seed})
    return {"write_s": time.perf_counter() - t0, "cells": n * n,
            "file_mb": Path(out).stat().st_size / 2**20, "peak_rss_mb": _peak_rss_mb()}


def phase_plan(mission_path: str) -> dict:
    from qpsfly.app.pipeline import run_planning
    from qpsfly.mission import load_mission

    t0 = time.perf_counter()
    mission = load_mission(mission_path)
    result = run_planning(mission, workers=2)
    plan = result.plan
    spatial = plan.parameters["spatial"]
    return {"wall_s": time.perf_counter() - t0, "spatial_s": plan.timings["spatial_s"],
            "temporal_s": plan.timings["temporal_s"], "astar_s": spatial["astar_wall_s"],
            "expansions": plan.expansions, "waypoints": plan.n_waypoints,
            "path_m": plan.path_length_m, "mission_s": plan.total_time_s,
            "grid_cells": spatial["map_shape"][0] * spatial["map_shape"][1],
            "corridor": spatial.get("corridor"), "peak_rss_mb": _peak_rss_mb()}


def phase_write_laz(out: str, side_m: float, density: float, seed: int,
                    centre_m: tuple = (0.0, 0.0)) -> dict:
    import laspy
    from pyproj import CRS

    from qpsfly.frames import GeoPoint, LocalFrame

    frame = LocalFrame(GeoPoint(*ORIGIN))
    e0, n0 = frame.origin_utm
    n_points = int(side_m * side_m * density)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.01, 0.01, 0.01])
    header.offsets = np.array([math.floor(e0), math.floor(n0), 0.0])
    header.add_crs(CRS.from_epsg(frame.utm_epsg))
    chunk = 2_000_000
    with laspy.open(out, mode="w", header=header) as writer:
        for c, start in enumerate(range(0, n_points, chunk)):
            m = min(chunk, n_points - start)
            rng = np.random.default_rng(np.random.SeedSequence(
                [seed, int(side_m), int(centre_m[0]) % 2**31, int(centre_m[1]) % 2**31, c]))
            x = centre_m[0] + rng.uniform(-side_m / 2, side_m / 2, m)
            y = centre_m[1] + rng.uniform(-side_m / 2, side_m / 2, m)
            z = city_height(np.floor(x + 0.5), np.floor(y + 0.5), seed) + rng.uniform(0, 0.2, m)
            rec = laspy.ScaleAwarePointRecord.zeros(m, header=header)
            rec.x, rec.y, rec.z = x + e0, y + n0, z
            rec.classification = np.full(m, 2, np.uint8)
            writer.write_points(rec)
    return {"points": n_points, "file_mb": Path(out).stat().st_size / 2**20}


def phase_build(laz: list, out: str) -> dict:
    from qpsfly.frames import GeoPoint, LocalFrame
    from qpsfly.terrain.build import build_cog

    frame = LocalFrame(GeoPoint(*ORIGIN))
    t0 = time.perf_counter()
    meta = build_cog(out, laz, frame, resolution=1.0)
    cells = meta["cells_with_returns"] + meta["cells_filled"] + meta["cells_nodata"]
    return {"build_s": time.perf_counter() - t0, "cells": cells,
            "bands": meta["bands"]["count"], "peak_rss_mb": _peak_rss_mb()}


PHASES = {"write_city": phase_write_city, "plan": phase_plan, "write_laz": phase_write_laz,
          "build": phase_build}


def _child(name: str, *args) -> dict:
    cmd = [sys.executable, __file__, "--phase", name, json.dumps(list(args))]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr)
        raise SystemExit(f"phase {name} failed (exit {proc.returncode})")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# -- parent ---------------------------------------------------------------------------------

def _write_mission(path: Path, tif: Path, mission_km: float, seed: int,
                   simplification: str, agl_m: float) -> Path:
    from qpsfly.frames import GeoPoint, LocalFrame

    frame = LocalFrame(GeoPoint(*ORIGIN))
    half = mission_km * 1000.0 / 2.0
    # both ends in a street (x, y = 10 m into a block pitch), agl_m above the ground there,
    # on a line at 34 degrees to the east (not along the blocks' diagonals: an exact 45
    # degree line runs through the corners of every block)
    ends = []
    for sx in (-1.0, 1.0):
        x = sx * round(half * math.cos(math.radians(34.0)) / BLOCK_M) * BLOCK_M + 10.0
        y = sx * round(half * math.sin(math.radians(34.0)) / BLOCK_M) * BLOCK_M + 10.0
        z = float(city_grid(np.array([x]), np.array([y]), seed)[0, 0]) + agl_m
        lat, lon, alt = frame.enu_to_geodetic(x, y, z)
        ends.append(f"[{float(lat):.9f}, {float(lon):.9f}, {float(alt):.3f}]")
    path.write_text(f"""[mission]
name = "bench_scale_city"
origin = [{ORIGIN[0]}, {ORIGIN[1]}, 0.0]
start = {ends[0]}
goal = {ends[1]}

[terrain]
files = ["{tif}"]
resolution = 1.0

[planner]
trajectory = "full_stop"
simplification = "{simplification}"

[safety]
epsilon = 0.65
delta = 0.35
""")
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phase", help=argparse.SUPPRESS)
    ap.add_argument("phase_args", nargs="?", help=argparse.SUPPRESS)
    ap.add_argument("--size-km", type=float, default=30.0, help="city edge, km")
    ap.add_argument("--mission-km", type=float, default=10.0, help="mission length, km")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--skip-city", action="store_true")
    ap.add_argument("--skip-laz", action="store_true")
    ap.add_argument("--laz", choices=("quick", "full"), default="full",
                    help="LAZ sizes: quick (<= 8 M points) or full (up to 9 tiles, 81 M)")
    ap.add_argument("--simplification", choices=("greedy", "min_time"), default="min_time",
                    help="the mission's simplification (default: the planner's default)")
    ap.add_argument("--agl", type=float, default=50.0,
                    help="start and goal height above the ground, metres")
    ap.add_argument("--city", help="the city map.tif: written there if missing, else reused "
                                   "(its size and seed must be those given)")
    ap.add_argument("--work", help="folder for the files (default: a temporary one)")
    args = ap.parse_args(argv)
    if args.phase:
        print(json.dumps(PHASES[args.phase](*json.loads(args.phase_args))))
        return 0

    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        work = Path(tmp)
        if not args.skip_city:
            tif = Path(args.city) if args.city else work / "city.tif"
            print(f"city: {args.size_km:g} km x {args.size_km:g} km at 1 m, seed {args.seed}")
            if tif.exists():
                n = round(args.size_km * 1000.0)
                w = {"cells": n * n}
                print(f"  reusing {tif}")
            else:
                w = _child("write_city", str(tif), args.size_km, args.seed)
                print(f"  write map.tif  {w['cells'] / 1e6:8.1f} M cells  {w['write_s']:7.1f} s"
                      f"  {w['file_mb']:7.1f} MB on disk  peak RSS {w['peak_rss_mb']:7.1f} MB")
            mission = _write_mission(work / "city.toml", tif, args.mission_km, args.seed,
                                     args.simplification, args.agl)
            for label in ("cold tile cache", "warm tile cache"):
                p = _child("plan", str(mission))
                c = p["corridor"] or {}
                print(f"  plan {args.mission_km:g} km ({label}): wall {p['wall_s']:.1f} s "
                      f"(spatial {p['spatial_s']:.1f} s of which A* {p['astar_s']:.1f} s, "
                      f"temporal {p['temporal_s']:.1f} s)  peak RSS {p['peak_rss_mb']:.1f} MB")
                print(f"      corridor {c.get('width_m', float('nan')):g} m wide, "
                      f"{c.get('tiles_read', 0)} tiles read, grid "
                      f"{p['grid_cells'] / 1e6:.1f} M cells; {p['expansions']} expansions, "
                      f"{p['waypoints']} waypoints, path {p['path_m']:.0f} m, "
                      f"mission {p['mission_s']:.1f} s")
            full = 12 * w["cells"] / 2**20
            print(f"  an in-memory map (map.npz layers, 12 B a cell) would hold "
                  f"{full:.0f} MB before the planner's own arrays")
        if not args.skip_laz:
            # (tiles per side, tile side m, points per m^2)
            sizes = [(1, 250, 8.0), (1, 500, 8.0), (1, 500, 32.0)]
            if args.laz == "full":
                sizes += [(1, 1000, 8.0), (1, 1500, 8.0), (2, 1500, 8.0), (3, 1500, 4.0)]
            print("LAZ tiles -> map.tif (1 m cells, bands of <= 16 M cells):")
            print(f"  {'tiles':>5} {'side':>6} {'pts/m2':>6} {'points':>9} {'LAZ MB':>7} "
                  f"{'cells':>9} {'bands':>5} {'build s':>8} {'peak RSS MB':>11}")
            for n_side, side, density in sizes:
                lazs, points, mb = [], 0, 0.0
                for tx in range(n_side):
                    for ty in range(n_side):
                        centre = ((tx - (n_side - 1) / 2) * side, (ty - (n_side - 1) / 2) * side)
                        laz = work / f"tile_{side}_{int(density)}_{tx}_{ty}.laz"
                        g = _child("write_laz", str(laz), float(side), density, args.seed,
                                   centre)
                        lazs.append(str(laz))
                        points += g["points"]
                        mb += g["file_mb"]
                b = _child("build", lazs, str(work / f"tiles_{n_side}_{side}.tif"))
                print(f"  {n_side * n_side:>5} {side:>5}m {density:>6g} {points:>9} {mb:>7.1f} "
                      f"{b['cells']:>9} {b['bands']:>5} {b['build_s']:>8.2f} "
                      f"{b['peak_rss_mb']:>11.1f}")
                for laz in lazs:
                    Path(laz).unlink()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
