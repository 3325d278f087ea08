"""LAS/LAZ tiles -> :class:`ElevationMap`, for a frame or for a mission."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from qpsfly.errors import TerrainError
from qpsfly.frames import LocalFrame
from qpsfly.terrain.elevation_map import ElevationMap
from qpsfly.terrain.las import LasTile, parse_crs_override
from qpsfly.terrain.raster import CellMaxGrid, GridGeometry, fill_holes
from qpsfly.terrain.synthetic import GENERATOR_VERSION, SYNTHETIC_SEED, synthesize

__all__ = [
    "MAX_CELLS",
    "Dsm",
    "build_cog",
    "build_dsm",
    "build_map",
    "build_mission_cog",
    "build_mission_dsm",
    "build_mission_map",
    "default_cache_dir",
]

#: Refuse maps beyond this many cells (about 2.4 GB of working memory).
MAX_CELLS = 100_000_000

Progress = Callable[[str, float], None]


def _no_progress(stage: str, fraction: float) -> None:
    pass


def _overlaps(a, b) -> bool:
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]


def _fmt_bounds(b) -> str:
    return f"x {b[0]:.1f}..{b[2]:.1f}, y {b[1]:.1f}..{b[3]:.1f} m ENU"


@dataclass(frozen=True)
class Dsm:
    """The DSM M of a set of tiles, before any expansion.

    Attributes
    ----------
    elevation : numpy.ndarray, float64, shape (ny, nx)
        M, metres AMSL, indexed ``[j - j0, i - i0]``, holes filled (every cell finite).
    geometry : GridGeometry
        Which Eq. F cells it covers (i0, j0, nx, ny, D).
    frame : LocalFrame
        The local ENU frame the cells are in.
    meta : dict
        JSON-able provenance (origin, UTM EPSG, sources, point counts, ...).
    """

    elevation: np.ndarray
    geometry: GridGeometry
    frame: LocalFrame
    meta: dict


def _same_crs(a, b) -> bool:
    if a.crs.equals(b.crs, ignore_axis_order=True):
        return True
    ea, eb = a.epsg, b.epsg
    return ea is not None and ea == eb


def _convex_overlap_m(p: np.ndarray, q: np.ndarray) -> float:
    """Smallest penetration depth (metres) of two convex polygons (k, 2) over the separating
    axes of their edges: <= 0 when they are disjoint or only touch."""
    depth = np.inf
    for poly in (p, q):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.column_stack([-edges[:, 1], edges[:, 0]])
        lengths = np.hypot(normals[:, 0], normals[:, 1])
        normals = normals[lengths > 0] / lengths[lengths > 0, None]
        for n in normals:
            pa, qa = p @ n, q @ n
            depth = min(depth, min(pa.max(), qa.max()) - max(pa.min(), qa.min()))
    return float(depth)


def check_tiles(tiles, resolution: float) -> None:
    """Refuse a tile with no points, and tiles in different CRSs whose footprints overlap.

    Two deliveries of the same ground in two CRSs are almost always a labelling mistake
    (one of them is off by a datum or a unit), and their mosaic would keep the higher of two
    disagreeing surfaces. Footprints are the header rectangles mapped to ENU; they overlap
    when they share more than one cell width ``resolution`` (metres) of ground, so tiles
    that only touch along a zone boundary are accepted.

    Raises
    ------
    TerrainError
    """
    for tile in tiles:
        if tile.point_count == 0:
            raise TerrainError(f"{tile.path}: tile has no points")
    for n, a in enumerate(tiles):
        for b in tiles[n + 1:]:
            if _same_crs(a, b):
                continue
            if not _overlaps(a.bounds_enu, b.bounds_enu):
                continue
            depth = _convex_overlap_m(a.footprint_enu, b.footprint_enu)
            if depth > resolution:
                raise TerrainError(
                    f"{a.path} ({a.crs.name}) and {b.path} ({b.crs.name}) overlap by "
                    f"{depth:.1f} m but are in different CRSs; reproject one of them or "
                    "pass --crs if one is mislabelled"
                )


def build_dsm(
    files: Sequence,
    frame: LocalFrame,
    *,
    resolution: float = 1.0,
    crs=None,
    bounds_enu=None,
    progress: Progress | None = None,
    chunk_size: int = 2_000_000,
) -> Dsm:
    """Mosaic LAS/LAZ tiles into the DSM M on the grid of Eq. F (no expansion).

    Points are streamed ``chunk_size`` at a time (laspy's chunk iterator), so memory does not
    grow with the number of points; it grows with the area: about 34 bytes per cell during
    the hole fill.

    Parameters
    ----------
    files : sequence of str or Path
        LAS/LAZ tiles (several are mosaicked: highest return per cell over all).
    frame : LocalFrame
        The local ENU frame of the map.
    resolution : float
        D, metres.
    crs : str or pyproj.CRS, optional
        Override the files' CRS (required for files without one).
    bounds_enu : (xmin, ymin, xmax, ymax), optional
        Area to keep, metres ENU; the map covers the cells meeting it. Default: the union of
        the tiles' header extents. Every tile must overlap it.
    progress : callable(stage: str, fraction: float), optional
    chunk_size : int
        Points per read batch.

    Returns
    -------
    Dsm

    Raises
    ------
    TerrainError
        Missing, truncated or non-LAS file; no CRS; a tile with no points; tiles in different
        CRSs that overlap; a tile not overlapping the area; no points left after dropping
        noise and withheld returns.
    """
    progress = progress or _no_progress
    if not files:
        raise TerrainError("no LAS/LAZ files given")
    if not (np.isfinite(resolution) and resolution > 0):
        raise TerrainError(f"resolution must be > 0 metres, got {resolution!r}")
    crs = parse_crs_override(crs)
    tiles = [LasTile(path, frame, crs) for path in files]
    check_tiles(tiles, resolution)
    tile_bounds = [tile.bounds_enu for tile in tiles]
    area = _area(tiles, tile_bounds, bounds_enu)
    geometry = GridGeometry.covering(area, resolution)
    if geometry.n_cells > MAX_CELLS:
        raise TerrainError(
            f"map of {geometry.nx} x {geometry.ny} cells at {resolution:g} m is too large "
            f"(> {MAX_CELLS} cells) for memory: crop the area, coarsen the resolution or "
            "write a map.tif"
        )
    return _read_dsm(tiles, frame, area, geometry, bounds_enu, progress, chunk_size)


def _area(tiles, tile_bounds, bounds_enu):
    """The area a build covers: ``bounds_enu``, else the union of the tiles' extents."""
    if bounds_enu is None:
        area = (
            min(b[0] for b in tile_bounds),
            min(b[1] for b in tile_bounds),
            max(b[2] for b in tile_bounds),
            max(b[3] for b in tile_bounds),
        )
    else:
        area = tuple(float(v) for v in bounds_enu)
        if not (area[0] <= area[2] and area[1] <= area[3]):
            raise TerrainError(f"empty area requested: {_fmt_bounds(area)}")
        for tile, b in zip(tiles, tile_bounds):
            if not _overlaps(b, area):
                raise TerrainError(
                    f"{tile.path}: tile ({_fmt_bounds(b)}) does not overlap the requested "
                    f"area ({_fmt_bounds(area)})"
                )
    return area


def _read_dsm(tiles, frame, area, geometry, bounds_enu, progress, chunk_size) -> Dsm:
    grid = CellMaxGrid(geometry)
    total_points = sum(tile.point_count for tile in tiles) or 1
    done = 0
    sources = []
    progress("read", 0.0)
    for tile in tiles:
        counts = dict.fromkeys(("in_area", "kept", "noise_dropped", "withheld_dropped"), 0)
        for chunk in tile.chunks(chunk_size):
            flat, inside = geometry.flat_index(chunk.x, chunk.y)
            keep_inside = chunk.keep[inside]
            grid.add(flat[keep_inside], chunk.z[inside][keep_inside])
            counts["in_area"] += int(inside.sum())
            counts["kept"] += int(keep_inside.sum())
            counts["noise_dropped"] += int((chunk.noise & inside).sum())
            counts["withheld_dropped"] += int((chunk.withheld & ~chunk.noise & inside).sum())
            done += chunk.x.size
            progress("read", min(1.0, done / total_points))
        if counts["in_area"] == 0 and tile.point_count > 0 and bounds_enu is not None:
            raise TerrainError(
                f"{tile.path}: no returns inside the requested area ({_fmt_bounds(area)}); "
                "the tile does not overlap it"
            )
        sources.append({**tile.describe(), **counts})

    kept = sum(s["kept"] for s in sources)
    if kept == 0:
        raise TerrainError(
            f"no points left in {_fmt_bounds(area)} after dropping noise (class 7, 18) "
            f"and withheld returns ({', '.join(str(t.path) for t in tiles)})"
        )
    progress("fill", 0.0)
    maxima = grid.maxima
    data_cells = int(np.isfinite(maxima).sum())
    elevation, n_filled = fill_holes(maxima)
    del grid, maxima
    progress("fill", 1.0)
    meta = {
        "origin": list(frame.origin.as_tuple()),
        "utm_epsg": frame.utm_epsg,
        "origin_utm": list(frame.origin_utm),
        "area_enu": list(area),
        "sources": sources,
        "points_total": sum(t.point_count for t in tiles),
        "points_kept": kept,
        "cells_with_returns": data_cells,
        "cells_filled": n_filled,
        "fill": "highest neighbour, ring by ring",
        "vertical_datum": "file heights taken as AMSL (no geoid shift)",
    }
    return Dsm(elevation, geometry, frame, meta)


def build_map(
    files: Sequence,
    frame: LocalFrame,
    *,
    resolution: float = 1.0,
    clearance: float = 1.0,
    crs=None,
    bounds_enu=None,
    progress: Progress | None = None,
    chunk_size: int = 2_000_000,
) -> ElevationMap:
    """Mosaic LAS/LAZ tiles into an in-memory elevation map (M, M_E, M_E').

    Parameters
    ----------
    files, frame, resolution, crs, bounds_enu, progress, chunk_size
        As :func:`build_dsm`.
    clearance : float
        r = epsilon + delta, metres, for the expansion M_E.

    Returns
    -------
    ElevationMap

    Raises
    ------
    TerrainError
        As :func:`build_dsm`.
    """
    if not (np.isfinite(clearance) and clearance >= 0):
        raise TerrainError(f"clearance must be >= 0 metres, got {clearance!r}")
    dsm = build_dsm(files, frame, resolution=resolution, crs=crs, bounds_enu=bounds_enu,
                    progress=progress, chunk_size=chunk_size)
    progress = progress or _no_progress
    progress("expand", 0.0)
    g = dsm.geometry
    emap = ElevationMap.from_elevation(
        dsm.elevation, g.i0, g.j0, resolution, clearance, meta=dsm.meta
    )
    progress("expand", 1.0)
    return emap


#: map.tif builds fill holes up to this many cells from a return; farther cells are nodata.
FILL_REACH_CELLS = 64
#: map.tif builds read the tiles band by band, at most this many cells a band (about 34
#: bytes each while the band is filled).
BAND_CELLS = 16_000_000


def build_cog(
    path,
    files: Sequence,
    frame: LocalFrame,
    *,
    resolution: float = 1.0,
    crs=None,
    bounds_enu=None,
    progress: Progress | None = None,
    chunk_size: int = 2_000_000,
    fill_reach_cells: int = FILL_REACH_CELLS,
    band_cells: int = BAND_CELLS,
    block: int | None = None,
    overviews: bool = True,
    extra_meta: dict | None = None,
) -> dict:
    """Mosaic LAS/LAZ tiles straight into map.tif, band of rows by band, in bounded memory.

    The map is made of bands of whole map.tif tile rows, each at most ``band_cells`` cells
    (at least one tile row). A band reads the points of every tile that meets it, plus
    ``fill_reach_cells`` rows of halo each side, keeps the highest return per cell and
    fills its holes ring by ring (:func:`~qpsfly.terrain.raster.fill_holes`) up to
    ``fill_reach_cells`` from a return: with that halo the fill is exactly the fill of the
    whole map bounded the same way. Cells farther than that from every return are written
    as nodata (map.npz, built whole, fills every cell instead). A tile spanning several
    bands is read once per band. Memory: about 34 bytes a cell of one band, plus one point
    chunk, whatever the number of points or the area.

    Parameters
    ----------
    path : str or Path
        The map.tif to write.
    files, frame, resolution, crs, bounds_enu, progress, chunk_size
        As :func:`build_dsm`.
    fill_reach_cells : int
        Hole-fill reach, cells.
    band_cells : int
        Cells a band holds at most.
    block : int, optional
        map.tif tile edge, cells (default :data:`qpsfly.terrain.tiled.BLOCK`).
    overviews : bool
        Write overviews.
    extra_meta : dict, optional
        Added to the map's meta.

    Returns
    -------
    dict
        The meta written into the file (point counts, cells with returns, filled, nodata).

    Raises
    ------
    TerrainError
        As :func:`build_dsm` (no map size limit).
    """
    from qpsfly.terrain.tiled import BLOCK, write_cog

    progress = progress or _no_progress
    block = BLOCK if block is None else int(block)
    if not files:
        raise TerrainError("no LAS/LAZ files given")
    if not (np.isfinite(resolution) and resolution > 0):
        raise TerrainError(f"resolution must be > 0 metres, got {resolution!r}")
    if fill_reach_cells < 0:
        raise TerrainError(f"fill reach must be >= 0 cells, got {fill_reach_cells}")
    crs = parse_crs_override(crs)
    tiles = [LasTile(p, frame, crs) for p in files]
    check_tiles(tiles, resolution)
    tile_bounds = [tile.bounds_enu for tile in tiles]
    area = _area(tiles, tile_bounds, bounds_enu)
    geometry = GridGeometry.covering(area, resolution)
    nx, ny = geometry.nx, geometry.ny
    band_rows = max(block, (int(band_cells) // nx) // block * block)
    n_bands = -(-ny // band_rows)
    counts = [dict.fromkeys(("in_area", "kept", "noise_dropped", "withheld_dropped"), 0)
              for _ in tiles]
    totals = {"data": 0, "filled": 0, "nodata": 0, "bands": 0}
    state: dict = {"lo": None, "hi": None, "rows": None}

    def read_band(b_lo: int, b_hi: int) -> np.ndarray:
        """M of rows b_lo <= j < b_hi, -inf where no return is within the fill reach."""
        h_lo = max(geometry.j0, b_lo - fill_reach_cells)
        h_hi = min(geometry.j0 + ny, b_hi + fill_reach_cells)
        sub = GridGeometry(geometry.i0, h_lo, nx, h_hi - h_lo, resolution)
        core_lo, core_hi = b_lo - h_lo, b_hi - h_lo
        grid = CellMaxGrid(sub)
        for n, (tile, bounds) in enumerate(zip(tiles, tile_bounds)):
            if not _overlaps(bounds, sub.bounds_enu):
                continue
            c = counts[n]
            for chunk in tile.chunks(chunk_size):
                flat, inside = sub.flat_index(chunk.x, chunk.y)
                keep_inside = chunk.keep[inside]
                grid.add(flat[keep_inside], chunk.z[inside][keep_inside])
                row = flat // nx
                core = (row >= core_lo) & (row < core_hi)
                noise = chunk.noise[inside]
                c["in_area"] += int(core.sum())
                c["kept"] += int((core & keep_inside).sum())
                c["noise_dropped"] += int((core & noise).sum())
                c["withheld_dropped"] += int((core & chunk.withheld[inside] & ~noise).sum())
        maxima = grid.maxima
        raw = maxima[core_lo:core_hi]
        data = np.isfinite(raw)
        if np.isfinite(maxima).any():
            filled, _ = fill_holes(maxima, max_rings=fill_reach_cells)
            rows = filled[core_lo:core_hi]
        else:
            rows = np.full(raw.shape, -np.inf)
        totals["data"] += int(data.sum())
        good = np.isfinite(rows)
        totals["filled"] += int((good & ~data).sum())
        totals["nodata"] += int((~good).sum())
        totals["bands"] += 1
        progress("read", min(1.0, totals["bands"] / n_bands))
        return rows

    def source(i_lo, i_hi, j_lo, j_hi):
        # write_cog asks for whole tile rows from the north edge down: serve them from a
        # band of rows ending at the first one asked for
        if state["lo"] is None or j_lo < state["lo"] or j_hi > state["hi"]:
            b_lo = max(geometry.j0, j_hi - band_rows)
            state.update(lo=b_lo, hi=j_hi, rows=None)
            state["rows"] = read_band(b_lo, j_hi)
        return state["rows"][j_lo - state["lo"]:j_hi - state["lo"]]

    written: dict = {}

    def meta() -> dict:
        kept = sum(c["kept"] for c in counts)
        if kept == 0:
            raise TerrainError(
                f"no points left in {_fmt_bounds(area)} after dropping noise (class 7, 18) "
                f"and withheld returns ({', '.join(str(t.path) for t in tiles)})"
            )
        for tile, c in zip(tiles, counts):
            if c["in_area"] == 0 and bounds_enu is not None:
                raise TerrainError(
                    f"{tile.path}: no returns inside the requested area "
                    f"({_fmt_bounds(area)}); the tile does not overlap it"
                )
        written.update({
            "origin": list(frame.origin.as_tuple()),
            "utm_epsg": frame.utm_epsg,
            "origin_utm": list(frame.origin_utm),
            "area_enu": list(area),
            "sources": [{**t.describe(), **c} for t, c in zip(tiles, counts)],
            "points_total": sum(t.point_count for t in tiles),
            "points_kept": kept,
            "cells_with_returns": totals["data"],
            "cells_filled": totals["filled"],
            "cells_nodata": totals["nodata"],
            "fill": f"highest neighbour, ring by ring, up to {fill_reach_cells} cells from a "
                    "return (farther: nodata)",
            "vertical_datum": "file heights taken as AMSL (no geoid shift)",
            "bands": {"rows": band_rows, "count": totals["bands"]},
            **(extra_meta or {}),
        })
        return written

    progress("read", 0.0)
    write_cog(path, source, i0=geometry.i0, j0=geometry.j0, nx=nx, ny=ny,
              resolution_m=resolution, frame=frame, meta=meta, overviews=overviews,
              block=block, progress=progress)
    return written


def build_mission_cog(
    path,
    mission,
    *,
    cache_dir=None,
    progress: Progress | None = None,
    files: Sequence | None = None,
    crs=None,
    resolution: float | None = None,
    block: int | None = None,
) -> dict:
    """:func:`build_cog` of a mission's crop (as :func:`build_mission_map` crops)."""
    crs = parse_crs_override(crs if crs is not None else mission.terrain.crs)
    resolution = float(resolution if resolution is not None else mission.terrain.resolution_m)
    files, crop, box = _mission_area(mission, files, crs, cache_dir, progress)
    return build_cog(path, files, mission.frame, resolution=resolution, crs=crs,
                     bounds_enu=crop, progress=progress, block=block,
                     extra_meta={"mission": mission.name,
                                 "mission_box_enu": [float(v) for v in box]})


def default_cache_dir() -> Path:
    """``$QPSFLY_CACHE`` or ``~/.cache/qpsfly``."""
    env = os.environ.get("QPSFLY_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "qpsfly"


def synthetic_tile(name: str, cache_dir=None, progress: Progress | None = None) -> Path:
    """Path of a synthetic site's LAS in the cache, generating it on first use."""
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = cache / f"{name}-v{GENERATOR_VERSION}-seed{SYNTHETIC_SEED}.las"
    if not path.exists():
        try:
            cache.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise TerrainError(f"{cache}: cannot create cache folder ({exc.strerror})") from None
        progress = progress or _no_progress
        progress("synthesize", 0.0)
        synthesize(name, path, seed=SYNTHETIC_SEED)
        progress("synthesize", 1.0)
    return path


def _mission_area(mission, files, crs, cache_dir, progress):
    """(files, crop box, mission box) of a mission: the start-goal box grown by the margin,
    intersected with the data."""
    frame = mission.frame
    spec = mission.terrain
    if files is None:
        files = (
            [synthetic_tile(spec.synthetic.value, cache_dir, progress)] if spec.synthetic
            else spec.files
        )
    ends = np.vstack([mission.start_enu, mission.goal_enu])
    margin = spec.margin_m
    box = (
        ends[:, 0].min() - margin,
        ends[:, 1].min() - margin,
        ends[:, 0].max() + margin,
        ends[:, 1].max() + margin,
    )
    tiles = [LasTile(path, frame, crs) for path in files]
    data = [t.bounds_enu for t in tiles]
    data_union = (
        min(b[0] for b in data),
        min(b[1] for b in data),
        max(b[2] for b in data),
        max(b[3] for b in data),
    )
    crop = (
        max(box[0], data_union[0]),
        max(box[1], data_union[1]),
        min(box[2], data_union[2]),
        min(box[3], data_union[3]),
    )
    if not (crop[0] <= crop[2] and crop[1] <= crop[3]):
        raise TerrainError(
            f"mission area ({_fmt_bounds(box)}) does not overlap the terrain data "
            f"({_fmt_bounds(data_union)})"
        )
    return files, crop, box


def build_mission_dsm(
    mission,
    *,
    cache_dir=None,
    progress: Progress | None = None,
    files: Sequence | None = None,
    crs=None,
    resolution: float | None = None,
) -> Dsm:
    """The DSM M a mission flies over (the crop of :func:`build_mission_map`, no expansion).

    Parameters
    ----------
    mission : qpsfly.mission.Mission
    cache_dir, progress, files, crs, resolution
        As :func:`build_mission_map`.

    Raises
    ------
    TerrainError
        As :func:`build_dsm`; also when the mission area misses the data.
    """
    crs = parse_crs_override(crs if crs is not None else mission.terrain.crs)
    resolution = float(resolution if resolution is not None else mission.terrain.resolution_m)
    files, crop, box = _mission_area(mission, files, crs, cache_dir, progress)
    dsm = build_dsm(files, mission.frame, resolution=resolution, crs=crs, bounds_enu=crop,
                    progress=progress)
    dsm.meta["mission"] = mission.name
    dsm.meta["mission_box_enu"] = [float(v) for v in box]
    return dsm


def build_mission_map(
    mission,
    *,
    cache_dir=None,
    progress: Progress | None = None,
    files: Sequence | None = None,
    crs=None,
    resolution: float | None = None,
    clearance: float | None = None,
) -> ElevationMap:
    """The elevation map a mission flies over.

    The crop is the bounding box of start and goal grown by ``mission.terrain.margin_m``,
    intersected with the data. A synthetic site is generated once into the cache and read
    back through :func:`build_map` like any file.

    Parameters
    ----------
    mission : qpsfly.mission.Mission
    cache_dir : str or Path, optional
        Where synthetic tiles live (default ``$QPSFLY_CACHE`` or ``~/.cache/qpsfly``).
    progress : callable(stage, fraction), optional
    files, crs, resolution, clearance : optional
        Override the mission's terrain files, CRS, resolution D and clearance r.

    Raises
    ------
    TerrainError
        As :func:`build_map`; also when the mission area misses the data, or start or goal
        lies outside the map or not above M_E.
    """
    clearance = float(clearance if clearance is not None else mission.safety.clearance_m)
    if not (np.isfinite(clearance) and clearance >= 0):
        raise TerrainError(f"clearance must be >= 0 metres, got {clearance!r}")
    dsm = build_mission_dsm(mission, cache_dir=cache_dir, progress=progress, files=files,
                            crs=crs, resolution=resolution)
    (progress or _no_progress)("expand", 0.0)
    g = dsm.geometry
    emap = ElevationMap.from_elevation(
        dsm.elevation, g.i0, g.j0, g.resolution_m, clearance, meta=dsm.meta
    )
    (progress or _no_progress)("expand", 1.0)
    check_mission_endpoints(emap, mission)
    return emap


def check_mission_endpoints(emap, mission) -> None:
    """:func:`check_endpoint` for the mission's start and goal."""
    ends = (mission.start_enu, mission.goal_enu)
    for label, point, enu in (("start", mission.start, ends[0]), ("goal", mission.goal, ends[1])):
        check_endpoint(emap, label, point, enu)


def check_endpoint(emap, label: str, point, enu) -> None:
    """TerrainError unless ``enu`` (3,) is inside the map and strictly above M_E there."""
    x, y, z = (float(v) for v in enu)
    where = f"{label} ({point.lat_deg:.7f}, {point.lon_deg:.7f}, {point.alt_m:g} m AMSL)"
    i, j = emap.index_of(x, y)
    if not emap.contains_index(i, j):
        raise TerrainError(
            f"{where} at ENU ({x:.1f}, {y:.1f}) is outside the map ({_fmt_bounds(emap.bounds_enu)})"
        )
    limit = float(emap.expanded_at(x, y))
    if not z > limit:
        raise TerrainError(
            f"{where} is inside the expanded obstacle space: needs > {limit:.2f} m AMSL "
            f"there (terrain {float(emap.elevation_at(x, y)):.2f} m + clearance "
            f"{emap.clearance:g} m)"
        )
