"""``qpsfly terrain build | info | synth``."""

from __future__ import annotations

import argparse
import json
import math
import sys

from qpsfly.errors import TerrainError

SYNTHETIC_SITES = ("ua_campus",)


def register(subparsers) -> None:
    """Add ``terrain`` and its subcommands to the top-level ``qpsfly`` parser."""
    terrain = subparsers.add_parser(
        "terrain",
        help="LIDAR -> elevation map (build, info, synth)",
        description="Build, inspect and synthesise LIDAR elevation maps.",
    )
    sub = terrain.add_subparsers(dest="terrain_command", metavar="SUBCOMMAND")

    build = sub.add_parser(
        "build",
        help="LAS/LAZ tiles -> map.npz or map.tif",
        description="Mosaic LAS/LAZ tiles into map.npz (M, M_E, M_E', in memory) or, when the "
        "output ends in .tif, into map.tif: M alone as a tiled Cloud-Optimized GeoTIFF, "
        "M_E and M_E' computed per tile when first used (any clearance). With --mission and "
        "no FILE, the mission's own terrain (files or the synthetic site) is used.",
    )
    build.add_argument("files", nargs="*", metavar="FILE", help="LAS/LAZ tiles")
    where = build.add_mutually_exclusive_group(required=True)
    where.add_argument("--mission", metavar="M.toml", help="mission file (frame, crop, defaults)")
    where.add_argument("--origin", metavar="LAT,LON[,ALT]", help="origin of the local frame")
    build.add_argument("--crs", help="CRS of the files (overrides theirs), e.g. EPSG:2868")
    build.add_argument("--resolution", type=float, metavar="D", help="cell size, metres")
    build.add_argument("--clearance", type=float, metavar="R", help="r = eps + delta, metres")
    build.add_argument("-o", "--output", required=True, metavar="map.npz|map.tif",
                       help="output map; .tif/.tiff writes a Cloud-Optimized GeoTIFF")
    build.add_argument("--tile-cells", type=int, default=None, metavar="N",
                       help="map.tif internal tile edge, cells (a multiple of 16, >= 128; "
                       "default 512)")
    build.add_argument(
        "--progress",
        action="store_true",
        help="show progress on stderr (default: only on a terminal)",
    )
    build.set_defaults(func=_cmd_build)

    info = sub.add_parser("info", help="describe a map.npz or map.tif")
    info.add_argument("map", metavar="map.npz|map.tif")
    info.add_argument("--json", action="store_true", help="print as JSON")
    info.set_defaults(func=_cmd_info)

    synth = sub.add_parser("synth", help="write a synthetic LIDAR site as LAS 1.4")
    synth.add_argument("site", choices=SYNTHETIC_SITES)
    synth.add_argument("-o", "--output", required=True, metavar="FILE.las")
    synth.add_argument("--seed", type=int, default=None, help="generator seed")
    synth.set_defaults(func=_cmd_synth)

    terrain.set_defaults(func=lambda args: (terrain.print_help(), 2)[1])


def _parse_origin(text: str):
    from qpsfly.errors import QpsflyError
    from qpsfly.frames import GeoPoint

    parts = text.split(",")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) not in (2, 3):
        raise TerrainError(f"--origin {text!r}: expected LAT,LON or LAT,LON,ALT in degrees/metres")
    try:
        return GeoPoint(*values)
    except QpsflyError as exc:
        raise TerrainError(f"--origin {text!r}: {exc}") from None


def _positive(name: str, value, allow_zero=False):
    if value is None:
        return None
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise TerrainError(
            f"--{name} must be {'>= 0' if allow_zero else '> 0'} metres, got {value:g}"
        )
    return value


def _check_output_dir(output: str) -> None:
    from pathlib import Path

    parent = Path(output).parent
    if not parent.is_dir():
        raise TerrainError(f"{output}: directory {parent} does not exist")


def _cmd_build(args: argparse.Namespace) -> int:
    from qpsfly.app.progress import Progress
    from qpsfly.terrain.tiled import is_tiled_path

    _check_output_dir(args.output)
    resolution = _positive("resolution", args.resolution)
    clearance = _positive("clearance", args.clearance, allow_zero=True)
    if is_tiled_path(args.output):
        return _build_tiled(args, resolution, clearance)
    from qpsfly.terrain.build import build_map, build_mission_map

    progress = Progress("terrain: ", quiet=not (args.progress or sys.stderr.isatty()))
    try:
        if args.mission:
            from qpsfly.mission import load_mission

            mission = load_mission(args.mission)
            emap = build_mission_map(
                mission,
                progress=progress,
                files=args.files or None,
                crs=args.crs,
                resolution=resolution,
                clearance=clearance,
            )
        else:
            from qpsfly.frames import LocalFrame

            if not args.files:
                raise TerrainError("terrain build: give FILE... (or --mission M.toml)")
            frame = LocalFrame(_parse_origin(args.origin))
            emap = build_map(
                args.files,
                frame,
                resolution=resolution or 1.0,
                clearance=1.0 if clearance is None else clearance,
                crs=args.crs,
                progress=progress,
            )
    finally:
        progress.close()
    emap.save(args.output)
    ny, nx = emap.shape
    print(
        f"wrote {args.output}: {nx} x {ny} cells at {emap.resolution:g} m, clearance "
        f"{emap.clearance:g} m, {emap.meta.get('points_kept', 0)} returns kept of "
        f"{emap.meta.get('points_total', 0)}"
    )
    return 0


def _build_tiled(args: argparse.Namespace, resolution, clearance) -> int:
    """``terrain build -o map.tif``: the DSM M as a COG, band by band in bounded memory;
    with --mission, the endpoints are checked against M_E of the mission's clearance (or
    --clearance), computed for their tiles only."""
    from qpsfly.app.progress import Progress
    from qpsfly.terrain.build import build_cog, build_mission_cog, check_mission_endpoints
    from qpsfly.terrain.tiled import BLOCK, TiledMap

    block = BLOCK if args.tile_cells is None else args.tile_cells
    if block < 128 or block % 16:
        raise TerrainError(f"--tile-cells must be a multiple of 16 and >= 128, got {block}")
    progress = Progress("terrain: ", quiet=not (args.progress or sys.stderr.isatty()))
    mission = None
    try:
        if args.mission:
            from qpsfly.mission import load_mission

            mission = load_mission(args.mission)
            meta = build_mission_cog(args.output, mission, progress=progress,
                                     files=args.files or None, crs=args.crs,
                                     resolution=resolution, block=block)
        else:
            from qpsfly.frames import LocalFrame

            if not args.files:
                raise TerrainError("terrain build: give FILE... (or --mission M.toml)")
            frame = LocalFrame(_parse_origin(args.origin))
            meta = build_cog(args.output, args.files, frame, resolution=resolution or 1.0,
                             crs=args.crs, progress=progress, block=block)
    finally:
        progress.close()
    with TiledMap.open(args.output) as tiled:
        if mission is not None:
            r = mission.safety.clearance_m if clearance is None else clearance
            check_mission_endpoints(tiled.layers(r), mission)
        nx, ny, d = tiled.nx, tiled.ny, tiled.resolution
    nodata = meta.get("cells_nodata", 0)
    print(
        f"wrote {args.output}: {nx} x {ny} cells at {d:g} m (Cloud-Optimized GeoTIFF, M "
        f"only), {meta.get('points_kept', 0)} returns kept of {meta.get('points_total', 0)}"
        + (f", {nodata} cells beyond the hole fill's reach left nodata" if nodata else "")
    )
    return 0


def map_summary(emap) -> dict:
    """JSON-able description of a map (what ``terrain info`` prints)."""
    import numpy as np

    ny, nx = emap.shape

    def span(a):
        return [float(np.min(a)), float(np.max(a))]

    return {
        "shape": [ny, nx],
        "i0": emap.i0,
        "j0": emap.j0,
        "resolution_m": emap.resolution,
        "clearance_m": emap.clearance,
        "bounds_enu_m": list(emap.bounds_enu),
        "elevation_range_m": span(emap.elevation),
        "expanded_range_m": span(emap.expanded),
        "discrete_range_k": [int(np.min(emap.discrete)), int(np.max(emap.discrete))],
        "meta": emap.meta,
    }


def tiled_summary(tiled) -> dict:
    """JSON-able description of a map.tif (what ``terrain info`` prints)."""
    return {
        "format": "map.tif: Cloud-Optimized GeoTIFF of M (no M_E, M_E' stored)",
        "shape": [tiled.ny, tiled.nx],
        "i0": tiled.i0,
        "j0": tiled.j0,
        "resolution_m": tiled.resolution,
        "bounds_enu_m": list(tiled.bounds_enu),
        "tile_cells": tiled.block,
        "tiles": list(tiled.n_tiles),
        "meta": tiled.meta,
    }


def _cmd_info(args: argparse.Namespace) -> int:
    from qpsfly.terrain.tiled import TiledMap, is_tiled_path

    if is_tiled_path(args.map):
        with TiledMap.open(args.map) as tiled:
            summary = tiled_summary(tiled)
        if args.json:
            print(json.dumps(summary, indent=2, sort_keys=True))
            return 0
        b = summary["bounds_enu_m"]
        print("\n".join([
            f"map:        {args.map}",
            f"format:     {summary['format']}",
            (f"shape:      {tiled.ny} rows x {tiled.nx} columns (i0 = {tiled.i0}, "
             f"j0 = {tiled.j0})"),
            f"resolution: {tiled.resolution:g} m",
            (f"tiles:      {summary['tiles'][0]} x {summary['tiles'][1]} of {tiled.block} x "
             f"{tiled.block} cells; M_E, M_E' computed per tile on first use"),
            (f"bounds:     x {b[0]:.1f} .. {b[2]:.1f} m, y {b[1]:.1f} .. {b[3]:.1f} m "
             "(local ENU)"),
            "meta:       " + json.dumps(tiled.meta, indent=2, sort_keys=True).replace(
                "\n", "\n  "),
        ]))
        return 0
    from qpsfly.terrain.elevation_map import ElevationMap

    emap = ElevationMap.load(args.map)
    summary = map_summary(emap)
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))
        return 0
    b = summary["bounds_enu_m"]
    lines = [
        f"map:        {args.map}",
        (
            f"shape:      {summary['shape'][0]} rows x {summary['shape'][1]} columns "
            f"(i0 = {emap.i0}, j0 = {emap.j0})"
        ),
        f"resolution: {emap.resolution:g} m",
        f"clearance:  {emap.clearance:g} m",
        f"bounds:     x {b[0]:.1f} .. {b[2]:.1f} m, y {b[1]:.1f} .. {b[3]:.1f} m (local ENU)",
        "elevation:  {:.2f} .. {:.2f} m AMSL".format(*summary["elevation_range_m"]),
        "expanded:   {:.2f} .. {:.2f} m AMSL".format(*summary["expanded_range_m"]),
        "discrete:   {} .. {} (k units)".format(*summary["discrete_range_k"]),
        "meta:       " + json.dumps(emap.meta, indent=2, sort_keys=True).replace("\n", "\n  "),
    ]
    print("\n".join(lines))
    return 0


def _cmd_synth(args: argparse.Namespace) -> int:
    from qpsfly.terrain.synthetic import SYNTHETIC_SEED, synthesize

    _check_output_dir(args.output)
    seed = SYNTHETIC_SEED if args.seed is None else args.seed
    path = synthesize(args.site, args.output, seed=seed)
    import laspy

    with laspy.open(path) as reader:
        count = reader.header.point_count
    print(f"wrote {path}: {args.site}, {count} points (seed {seed})")
    return 0
