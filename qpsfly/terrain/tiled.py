"""Tiled maps: the DSM M as a Cloud-Optimized GeoTIFF, M_E and M_E' per tile on first use.

map.tif (a contract, like map.npz; :meth:`TiledMap.open` checks it)::

    band 1      float32, M in metres AMSL, north-up (row 0 is the northern edge), internally
                tiled in blocks of 512 x 512 cells, DEFLATE, with overviews; nodata -9999
                marks cells without data (a built map has none: its holes are filled)
    CRS         the WGS84 UTM zone of the local frame's origin (EPSG:326xx / 327xx)
    transform   cell (i, j) of Eq. F is centred at UTM (e0 + i D, n0 + j D), (e0, n0) the
                origin's UTM coordinates, so column c is i = i0 + c and row r is
                j = j0 + ny - 1 - r
    QPSFLY_MAP  tag, JSON: format, version, i0, j0, resolution_m, origin [lat, lon, alt],
                utm_epsg, origin_utm [e0, n0], nodata
    QPSFLY_META tag, JSON: the provenance map.npz keeps in ``meta`` (sources, point counts)

The file holds M only: M_E (the Minkowski expansion by r = epsilon + delta) and M_E'
(Eq. M_E', which also depends on the grid step D) are computed tile by tile, on first access,
from the tile and a halo of ``1 + floor(r / D)`` cells of its neighbours (the reach of the
expansion's ball), so a tile's M_E equals, cell for cell, the expansion of the whole map
(the map edge is continued as in :func:`~qpsfly.terrain.expand.minkowski_expand`). Computed
tiles are kept beside the map::

    map.tif.cache/source.json                          size and mtime of the map they are of
    map.tif.cache/clear_<r>_<D>/expanded_<tx>_<ty>.npy  M_E,  float32, north-up block
    map.tif.cache/clear_<r>_<D>/discrete_<tx>_<ty>.npy  M_E', int32, north-up block

where (tx, ty) numbers the 512 x 512 blocks from the north-west corner (GDAL's block
order) and ``<r>``, ``<D>`` are Python's shortest round-trip spelling of the metres. A cache
whose map changed is emptied; a cache that cannot be written is skipped (tiles are then
recomputed in each process).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from collections import OrderedDict
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
from scipy import ndimage

from qpsfly.errors import TerrainError
from qpsfly.fileio import atomic_output
from qpsfly.terrain.elevation_map import cell_index
from qpsfly.terrain.expand import cap_structure, discretise, float32_ceil

__all__ = [
    "BLOCK",
    "NODATA",
    "TiledLayers",
    "TiledMap",
    "is_tiled_path",
    "load_map",
    "write_cog",
    "write_dsm",
]

#: Internal tile edge of map.tif, cells; also the reader's tile.
BLOCK = 512
#: Nodata value of band 1.
NODATA = -9999.0
#: Most M_E / M_E' tiles kept in memory per layer (about 1 MB each): enough for a 3 x 3
#: neighbourhood of lookups; windows copy what they read.
MEMORY_TILES = 16
#: GDAL's block cache while reading, MB (GDAL's default is 5 % of the machine's memory).
GDAL_CACHE_MB = 64

_FORMAT = "qpsfly-dsm"
_VERSION = 1
_OUTSIDE_DISCRETE = int(np.iinfo(np.int32).max)

Progress = Callable[[str, float], None]


def is_tiled_path(path) -> bool:
    """Whether a map path names a map.tif (by its ``.tif`` / ``.tiff`` suffix)."""
    return Path(path).suffix.lower() in (".tif", ".tiff")


def _rasterio():
    try:
        import rasterio
    except ImportError as exc:  # pragma: no cover - a core dependency
        raise TerrainError(f"map.tif needs rasterio ({exc})") from None
    return rasterio


def write_cog(
    path,
    source,
    *,
    i0: int,
    j0: int,
    nx: int,
    ny: int,
    resolution_m: float,
    frame,
    meta: dict | None = None,
    overviews: bool = True,
    block: int = BLOCK,
    progress: Progress | None = None,
) -> Path:
    """Write the DSM M as map.tif (a Cloud-Optimized GeoTIFF), atomically.

    Parameters
    ----------
    path : str or Path
    source : numpy.ndarray (ny, nx) or callable(i_lo, i_hi, j_lo, j_hi) -> ndarray
        M in metres AMSL indexed ``[j - j0, i - i0]`` (south-up, as map.npz), or a function
        returning the block of cells ``i_lo <= i < i_hi``, ``j_lo <= j < j_hi`` indexed
        ``[j - j_lo, i - i_lo]`` (so a map larger than memory is written block row by
        block row). Non-finite cells are written as nodata.
    i0, j0 : int
        Grid index of the south-west cell.
    nx, ny : int
        Columns and rows.
    resolution_m : float
        D, metres.
    frame : qpsfly.frames.LocalFrame
        The local frame (its origin's UTM zone is the file's CRS).
    meta : dict or callable() -> dict, optional
        JSON-able provenance, stored in the QPSFLY_META tag (a callable is asked once the
        blocks are written, so a streaming ``source`` can count what it read).
    overviews : bool
        Write overviews (for viewers; the reader uses full resolution only).
    block : int
        Internal tile edge, cells (a multiple of 16; GDAL's COG driver recommends >= 128
        and logs a warning below).
    progress : callable(stage, fraction), optional

    Returns
    -------
    Path
    """
    rasterio = _rasterio()
    from rasterio.shutil import copy as rio_copy
    from rasterio.transform import Affine
    from rasterio.windows import Window

    path = Path(path)
    progress = progress or (lambda stage, fraction: None)
    d = float(resolution_m)
    if block <= 0 or block % 16:
        raise TerrainError(f"block must be a positive multiple of 16 cells, got {block}")
    if isinstance(source, np.ndarray):
        array = source
        if array.shape != (ny, nx):
            raise TerrainError(f"elevation has shape {array.shape}, expected {(ny, nx)}")

        def source(i_lo, i_hi, j_lo, j_hi):
            return array[j_lo - j0:j_hi - j0, i_lo - i0:i_hi - i0]

    e0, n0 = (float(v) for v in frame.origin_utm)
    header = {
        "format": _FORMAT,
        "version": _VERSION,
        "i0": int(i0),
        "j0": int(j0),
        "resolution_m": d,
        "origin": [float(v) for v in frame.origin.as_tuple()],
        "utm_epsg": int(frame.utm_epsg),
        "origin_utm": [e0, n0],
        "nodata": NODATA,
    }

    def meta_json() -> str:
        try:
            return json.dumps((meta() if callable(meta) else meta) or {}, allow_nan=False,
                              sort_keys=True)
        except (TypeError, ValueError) as exc:
            raise TerrainError(f"{path}: map meta is not JSON-able ({exc})") from None

    if not callable(meta):
        meta_json()
    transform = Affine(d, 0.0, e0 + (i0 - 0.5) * d, 0.0, -d, n0 + (j0 + ny - 0.5) * d)
    profile = {
        "driver": "GTiff",
        "width": int(nx),
        "height": int(ny),
        "count": 1,
        "dtype": "float32",
        "crs": f"EPSG:{frame.utm_epsg}",
        "transform": transform,
        "nodata": NODATA,
        "tiled": True,
        "blockxsize": int(block),
        "blockysize": int(block),
        "compress": "deflate",
        "predictor": 3,
        "BIGTIFF": "IF_SAFER",
    }
    with atomic_output(path, TerrainError, "map") as tmp:
        fd, staging = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".staging.tif",
                                       dir=path.parent)
        os.close(fd)
        try:
            with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_MB), \
                    rasterio.open(staging, "w", **profile) as dst:
                dst.set_band_description(1, "M: DSM, metres AMSL")
                progress("write", 0.0)
                for r0 in range(0, ny, block):
                    r1 = min(ny, r0 + block)
                    # raster rows r0..r1-1 are j = j0 + ny - 1 - r
                    j_lo, j_hi = j0 + ny - r1, j0 + ny - r0
                    rows = np.asarray(source(i0, i0 + nx, j_lo, j_hi), dtype=np.float64)
                    if rows.shape != (r1 - r0, nx):
                        raise TerrainError(f"elevation block has shape {rows.shape}, "
                                           f"expected {(r1 - r0, nx)}")
                    finite = np.isfinite(rows)
                    out = float32_ceil(np.where(finite, rows, 0.0))
                    out[~finite] = NODATA
                    dst.write(out[::-1], 1, window=Window(0, r0, nx, r1 - r0))
                    progress("write", r1 / ny * (0.5 if overviews else 0.9))
                dst.update_tags(QPSFLY_MAP=json.dumps(header, sort_keys=True),
                                QPSFLY_META=meta_json())
            progress("write", 0.5 if overviews else 0.9)
            with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_MB):
                rio_copy(staging, tmp, driver="COG", BLOCKSIZE=int(block), COMPRESS="DEFLATE",
                         PREDICTOR="FLOATING_POINT", OVERVIEWS="AUTO" if overviews else "NONE",
                         RESAMPLING="NEAREST", BIGTIFF="IF_SAFER")
        except rasterio.errors.RasterioError as exc:
            raise TerrainError(f"{path}: cannot write the GeoTIFF ({exc})") from None
        finally:
            Path(staging).unlink(missing_ok=True)
    progress("write", 1.0)
    return path


def write_dsm(path, dsm, *, overviews: bool = True, block: int = BLOCK,
              progress: Progress | None = None) -> Path:
    """:func:`write_cog` of a :class:`~qpsfly.terrain.build.Dsm`."""
    g = dsm.geometry
    return write_cog(path, dsm.elevation, i0=g.i0, j0=g.j0, nx=g.nx, ny=g.ny,
                     resolution_m=g.resolution_m, frame=dsm.frame, meta=dsm.meta,
                     overviews=overviews, block=block, progress=progress)


def load_map(path):
    """A map file by its suffix: map.tif -> :class:`TiledMap`, else map.npz ->
    :class:`~qpsfly.terrain.elevation_map.ElevationMap`."""
    if is_tiled_path(path):
        return TiledMap.open(path)
    from qpsfly.terrain.elevation_map import ElevationMap

    return ElevationMap.load(path)


def _fmt(value: float) -> str:
    return repr(float(value))


class TiledMap:
    """A map.tif opened for lazy, tile-by-tile reading.

    Parameters
    ----------
    path : str or Path
    cache_dir : str or Path, optional
        Where computed M_E / M_E' tiles live (default ``<path>.cache`` beside the map).

    Attributes
    ----------
    path : Path
    i0, j0 : int
        Grid index of the south-west cell.
    nx, ny : int
        Columns (east) and rows (north).
    resolution : float
        D, metres.
    meta : dict
        Provenance, plus ``origin``, ``utm_epsg`` and ``origin_utm`` as in map.npz.
    block : int
        Tile edge, cells.
    """

    def __init__(self, path, cache_dir=None):
        rasterio = _rasterio()
        self.path = Path(path)
        if not self.path.exists():
            raise TerrainError(f"{self.path}: map file not found")
        if self.path.is_dir():
            raise TerrainError(f"{self.path}: is a directory, not a map file")
        try:
            with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_MB):
                self._ds = rasterio.open(self.path)
        except rasterio.errors.RasterioError as exc:
            raise TerrainError(f"{self.path}: not a readable GeoTIFF ({exc})") from None
        try:
            self._read_header()
        except TerrainError as exc:
            self._ds.close()
            raise TerrainError(f"{self.path}: {exc}") from None
        self._cache_root = Path(cache_dir) if cache_dir is not None else \
            self.path.with_name(self.path.name + ".cache")
        self._cache_ok: bool | None = None
        self._memory: dict[str, OrderedDict] = {}

    @classmethod
    def open(cls, path, cache_dir=None) -> TiledMap:
        """Open and check a map.tif (see the module docstring)."""
        return cls(path, cache_dir=cache_dir)

    def __reduce__(self):
        # pickled as its path: a Dask worker opens the file itself (a GDAL dataset does
        # not cross processes, and the tile caches stay behind)
        return (type(self), (self.path, self._cache_root))

    def close(self) -> None:
        self._ds.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _read_header(self) -> None:
        ds = self._ds
        tags = ds.tags()
        if "QPSFLY_MAP" not in tags:
            raise TerrainError("not a qpsfly map.tif (no QPSFLY_MAP tag); build it with "
                               "qpsfly terrain build")
        try:
            header = json.loads(tags["QPSFLY_MAP"])
            meta = json.loads(tags.get("QPSFLY_META", "{}"))
        except json.JSONDecodeError as exc:
            raise TerrainError(f"QPSFLY_MAP / QPSFLY_META tag is not JSON ({exc})") from None
        if not isinstance(header, dict) or header.get("format") != _FORMAT:
            raise TerrainError("QPSFLY_MAP tag is not a qpsfly-dsm header")
        if header.get("version") != _VERSION:
            raise TerrainError(f"map.tif version {header.get('version')!r} is not "
                               f"{_VERSION}")
        if ds.count != 1 or ds.dtypes[0] != "float32":
            raise TerrainError(f"band 1 must be the only band and float32, got {ds.count} "
                               f"band(s) of {ds.dtypes[0]}")
        try:
            self.i0, self.j0 = int(header["i0"]), int(header["j0"])
            self.resolution = float(header["resolution_m"])
            origin = [float(v) for v in header["origin"]]
            epsg = int(header["utm_epsg"])
            e0, n0 = (float(v) for v in header["origin_utm"])
            self.nodata = float(header["nodata"])
        except (KeyError, TypeError, ValueError) as exc:
            raise TerrainError(f"QPSFLY_MAP tag lacks or garbles {exc}") from None
        if not (math.isfinite(self.resolution) and self.resolution > 0):
            raise TerrainError(f"resolution must be > 0 metres, got {self.resolution!r}")
        self.nx, self.ny = int(ds.width), int(ds.height)
        if ds.crs is None or ds.crs.to_epsg() != epsg:
            raise TerrainError(f"CRS {ds.crs} is not the header's UTM zone EPSG:{epsg}")
        from qpsfly.frames import GeoPoint, utm_epsg_for

        geo = GeoPoint(*origin)
        if epsg != utm_epsg_for(geo.lat_deg, geo.lon_deg):
            raise TerrainError(f"utm_epsg {epsg} is not the UTM zone of the origin "
                               f"({geo.lat_deg:g}, {geo.lon_deg:g})")
        t, d = ds.transform, self.resolution
        want = (e0 + (self.i0 - 0.5) * d, n0 + (self.j0 + self.ny - 0.5) * d)
        tol = 1e-6 * d
        if (abs(t.a - d) > tol or abs(t.e + d) > tol or t.b != 0 or t.d != 0
                or abs(t.c - want[0]) > tol or abs(t.f - want[1]) > tol):
            raise TerrainError(f"geotransform {tuple(t)[:6]} does not put cell (i0, j0) = "
                               f"({self.i0}, {self.j0}) at its Eq. F centre")
        bx, by = ds.block_shapes[0][1], ds.block_shapes[0][0]
        if bx != by:
            raise TerrainError(f"internal tiles must be square, got {bx} x {by}")
        self.block = int(bx)
        self.meta = {**meta, "origin": origin, "utm_epsg": epsg, "origin_utm": [e0, n0]}

    # -- geometry -----------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx)."""
        return (self.ny, self.nx)

    @property
    def n_tiles(self) -> tuple[int, int]:
        """(tiles east, tiles north)."""
        return (-(-self.nx // self.block), -(-self.ny // self.block))

    @property
    def bounds_enu(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the union of the cell boxes, metres ENU."""
        d = self.resolution
        return ((self.i0 - 0.5) * d, (self.j0 - 0.5) * d,
                (self.i0 + self.nx - 0.5) * d, (self.j0 + self.ny - 0.5) * d)

    def index_of(self, x, y):
        """Eq. F horizontally: ``(floor(x/D + 1/2), floor(y/D + 1/2))``, int64 (or ints)."""
        return cell_index(x, y, self.resolution)

    def contains_index(self, i, j):
        """Whether grid index (i, j) is a cell of the map (bool or bool array)."""
        i, j = np.asarray(i), np.asarray(j)
        inside = (i >= self.i0) & (i < self.i0 + self.nx) & (j >= self.j0) & \
            (j < self.j0 + self.ny)
        return bool(inside) if inside.ndim == 0 else inside

    def tile_of(self, i, j) -> tuple[int, int]:
        """(tx, ty) of the tile holding cell (i, j) (which must be in the map)."""
        col, row = i - self.i0, self.ny - 1 - (j - self.j0)
        return col // self.block, row // self.block

    def tile_cells(self, tx: int, ty: int) -> tuple[int, int, int, int]:
        """The cells ``i_lo <= i < i_hi``, ``j_lo <= j < j_hi`` of tile (tx, ty)."""
        c0, c1 = tx * self.block, min(self.nx, (tx + 1) * self.block)
        r0, r1 = ty * self.block, min(self.ny, (ty + 1) * self.block)
        return (self.i0 + c0, self.i0 + c1, self.j0 + self.ny - r1, self.j0 + self.ny - r0)

    def tiles(self) -> Iterable[tuple[int, int]]:
        """Every (tx, ty)."""
        ntx, nty = self.n_tiles
        return ((tx, ty) for ty in range(nty) for tx in range(ntx))

    # -- M --------------------------------------------------------------------------------
    def _read_rows_cols(self, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
        """M of raster rows r0..r1-1, columns c0..c1-1 (inside), float64, north-up,
        +inf at nodata."""
        rasterio = _rasterio()
        from rasterio.windows import Window

        with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_MB):
            try:
                a = self._ds.read(1, window=Window(c0, r0, c1 - c0, r1 - r0))
            except rasterio.errors.RasterioError as exc:
                raise TerrainError(f"{self.path}: unreadable block ({exc})") from None
        out = a.astype(np.float64)
        out[(a == np.float32(self.nodata)) | ~np.isfinite(a)] = np.inf
        return out

    def elevation_tile(self, tx: int, ty: int) -> np.ndarray:
        """M of tile (tx, ty), float32 metres, north-up; NaN at nodata."""
        c0, r0 = tx * self.block, ty * self.block
        m = self._read_rows_cols(r0, min(self.ny, r0 + self.block), c0,
                                 min(self.nx, c0 + self.block))
        out = m.astype(np.float32)
        out[np.isinf(m)] = np.nan
        return out

    def layers(self, clearance_m: float) -> TiledLayers:
        """The view of this map with M_E and M_E' for clearance r = ``clearance_m``."""
        return TiledLayers(self, clearance_m)

    # -- cache ----------------------------------------------------------------------------
    def _cache_dir(self, clearance_m: float) -> Path | None:
        if self._cache_ok is None:
            self._cache_ok = self._prepare_cache()
        if not self._cache_ok:
            return None
        return self._cache_root / f"clear_{_fmt(clearance_m)}_{_fmt(self.resolution)}"

    def _source_stamp(self) -> dict:
        st = self.path.stat()
        return {"map": self.path.name, "size": st.st_size, "mtime_ns": st.st_mtime_ns}

    def _prepare_cache(self) -> bool:
        stamp = self._source_stamp()
        marker = self._cache_root / "source.json"
        try:
            if marker.exists():
                try:
                    if json.loads(marker.read_text()) == stamp:
                        return True
                except (json.JSONDecodeError, OSError):
                    pass
                for child in self._cache_root.glob("clear_*"):
                    shutil.rmtree(child, ignore_errors=True)
            self._cache_root.mkdir(parents=True, exist_ok=True)
            tmp = marker.with_name(f".source.{os.getpid()}.json")
            tmp.write_text(json.dumps(stamp, sort_keys=True))
            os.replace(tmp, marker)
            return True
        except OSError:
            return False

    def _cached(self, layer: str, clearance_m: float, tx: int, ty: int,
                compute: Callable[[], np.ndarray]) -> np.ndarray:
        key = f"{layer}_{_fmt(clearance_m)}"
        memory = self._memory.setdefault(key, OrderedDict())
        if (tx, ty) in memory:
            memory.move_to_end((tx, ty))
            return memory[(tx, ty)]
        directory = self._cache_dir(clearance_m)
        tile = None
        if directory is not None:
            file = directory / f"{layer}_{tx}_{ty}.npy"
            try:
                tile = np.load(file, allow_pickle=False)
            except (OSError, ValueError):
                tile = None
            expected = self._tile_shape(tx, ty)
            if tile is not None and tile.shape != expected:
                tile = None
        if tile is None:
            tile = compute()
            if directory is not None:
                try:
                    directory.mkdir(parents=True, exist_ok=True)
                    fd, name = tempfile.mkstemp(prefix=f".{layer}_{tx}_{ty}.", suffix=".npy",
                                                dir=directory)
                    with os.fdopen(fd, "wb") as fh:
                        np.save(fh, tile, allow_pickle=False)
                    os.replace(name, file)
                except OSError:
                    pass
        tile.setflags(write=False)
        memory[(tx, ty)] = tile
        while len(memory) > MEMORY_TILES:
            memory.popitem(last=False)
        return tile

    def _tile_shape(self, tx: int, ty: int) -> tuple[int, int]:
        return (min(self.ny, (ty + 1) * self.block) - ty * self.block,
                min(self.nx, (tx + 1) * self.block) - tx * self.block)

    def _expand_tile(self, clearance_m: float, tx: int, ty: int) -> np.ndarray:
        """M_E of one tile from the tile and a halo of its neighbours (see module doc)."""
        footprint, cap = cap_structure(self.resolution, clearance_m)
        h = footprint.shape[0] // 2
        c0, r0 = tx * self.block, ty * self.block
        c1, r1 = min(self.nx, c0 + self.block), min(self.ny, r0 + self.block)
        lo_r, hi_r = max(0, r0 - h), min(self.ny, r1 + h)
        lo_c, hi_c = max(0, c0 - h), min(self.nx, c1 + h)
        m = self._read_rows_cols(lo_r, hi_r, lo_c, hi_c)
        # Beyond the map edge the edge cells continue (minkowski_expand's mode="nearest").
        rows = np.clip(np.arange(r0 - h, r1 + h), 0, self.ny - 1) - lo_r
        cols = np.clip(np.arange(c0 - h, c1 + h), 0, self.nx - 1) - lo_c
        window = m[np.ix_(rows, cols)]
        expanded = ndimage.grey_dilation(window, footprint=footprint, structure=cap,
                                         mode="nearest")
        core = expanded[h:h + (r1 - r0), h:h + (c1 - c0)]
        return float32_ceil(core)

    def _discrete_tile(self, clearance_m: float, tx: int, ty: int) -> np.ndarray:
        e = self.expanded_tile(clearance_m, tx, ty)
        finite = np.isfinite(e)
        out = discretise(np.where(finite, e, 0.0), self.resolution)
        out[~finite] = _OUTSIDE_DISCRETE
        return out

    def expanded_tile(self, clearance_m: float, tx: int, ty: int) -> np.ndarray:
        """M_E of tile (tx, ty), float32 metres, north-up (+inf near nodata)."""
        return self._cached("expanded", clearance_m, tx, ty,
                            lambda: self._expand_tile(clearance_m, tx, ty))

    def discrete_tile(self, clearance_m: float, tx: int, ty: int) -> np.ndarray:
        """M_E' of tile (tx, ty), int32 k units, north-up (int32 max near nodata)."""
        return self._cached("discrete", clearance_m, tx, ty,
                            lambda: self._discrete_tile(clearance_m, tx, ty))


class TiledLayers:
    """A :class:`TiledMap` with one clearance: the queries of an ElevationMap, lazily.

    Parameters
    ----------
    tiled : TiledMap
    clearance_m : float
        r = epsilon + delta, metres.
    """

    def __init__(self, tiled: TiledMap, clearance_m: float):
        if not (math.isfinite(clearance_m) and clearance_m >= 0):
            raise TerrainError(f"clearance must be >= 0 metres, got {clearance_m!r}")
        self.tiled = tiled
        self.clearance = float(clearance_m)
        self.resolution = tiled.resolution
        self.i0, self.j0 = tiled.i0, tiled.j0
        self.meta = tiled.meta

    @property
    def shape(self) -> tuple[int, int]:
        return self.tiled.shape

    @property
    def bounds_enu(self):
        return self.tiled.bounds_enu

    def index_of(self, x, y):
        return self.tiled.index_of(x, y)

    def contains_index(self, i, j):
        return self.tiled.contains_index(i, j)

    def _tile_layer(self, layer: str, tx: int, ty: int) -> np.ndarray:
        if layer == "elevation":
            return self.tiled.elevation_tile(tx, ty)
        if layer == "expanded":
            return self.tiled.expanded_tile(self.clearance, tx, ty)
        return self.tiled.discrete_tile(self.clearance, tx, ty)

    def window(self, layer: str, i_lo: int, i_hi: int, j_lo: int, j_hi: int, *,
               fill=None, want: Callable[[int, int], bool] | None = None) -> np.ndarray:
        """One layer over cells ``i_lo <= i < i_hi``, ``j_lo <= j < j_hi``, indexed
        ``[j - j_lo, i - i_lo]`` (south-up, as map.npz).

        Parameters
        ----------
        layer : {"elevation", "expanded", "discrete"}
            M (float32, NaN at nodata), M_E (float32), M_E' (int32).
        i_lo, i_hi, j_lo, j_hi : int
            The window; cells outside the map get ``fill``.
        fill : scalar, optional
            Value of cells outside the map or in tiles ``want`` declines (default NaN for
            the float layers, int32 max for M_E').
        want : callable(tx, ty) -> bool, optional
            Which tiles to read; the others are never read nor computed.

        Returns
        -------
        numpy.ndarray, shape (j_hi - j_lo, i_hi - i_lo)
        """
        t = self.tiled
        dtype = np.int32 if layer == "discrete" else np.float32
        if fill is None:
            fill = _OUTSIDE_DISCRETE if layer == "discrete" else np.nan
        out = np.full((j_hi - j_lo, i_hi - i_lo), fill, dtype=dtype)
        a_lo, a_hi = max(i_lo, t.i0), min(i_hi, t.i0 + t.nx)
        b_lo, b_hi = max(j_lo, t.j0), min(j_hi, t.j0 + t.ny)
        if a_lo >= a_hi or b_lo >= b_hi:
            return out
        tx_lo, ty_hi = t.tile_of(a_lo, b_lo)
        tx_hi, ty_lo = t.tile_of(a_hi - 1, b_hi - 1)
        for ty in range(ty_lo, ty_hi + 1):
            for tx in range(tx_lo, tx_hi + 1):
                if want is not None and not want(tx, ty):
                    continue
                ti_lo, ti_hi, tj_lo, tj_hi = t.tile_cells(tx, ty)
                tile = self._tile_layer(layer, tx, ty)[::-1]  # south-up
                ci_lo, ci_hi = max(a_lo, ti_lo), min(a_hi, ti_hi)
                cj_lo, cj_hi = max(b_lo, tj_lo), min(b_hi, tj_hi)
                out[cj_lo - j_lo:cj_hi - j_lo, ci_lo - i_lo:ci_hi - i_lo] = \
                    tile[cj_lo - tj_lo:cj_hi - tj_lo, ci_lo - ti_lo:ci_hi - ti_lo]
        return out

    def _lookup(self, layer: str, i, j, outside):
        i = np.asarray(i, dtype=np.int64)
        j = np.asarray(j, dtype=np.int64)
        scalar = i.ndim == 0 and j.ndim == 0
        i, j = np.broadcast_arrays(np.atleast_1d(i), np.atleast_1d(j))
        t = self.tiled
        dtype = np.int32 if layer == "discrete" else np.float32
        out = np.full(i.shape, outside, dtype=dtype)
        inside = np.asarray(t.contains_index(i, j))
        col = i - t.i0
        row = t.ny - 1 - (j - t.j0)
        tx, ty = col // t.block, row // t.block
        for key in set(zip(tx[inside].tolist(), ty[inside].tolist())):
            sel = inside & (tx == key[0]) & (ty == key[1])
            tile = self._tile_layer(layer, *key)
            out[sel] = tile[row[sel] - key[1] * t.block, col[sel] - key[0] * t.block]
        return out[0] if scalar else out

    def elevation_at(self, x, y):
        """M of the cell containing (x, y) ENU metres; NaN outside. Vectorised."""
        i, j = self.index_of(x, y)
        return self._lookup("elevation", i, j, np.nan)

    def expanded_at(self, x, y):
        """M_E of the cell containing (x, y) ENU metres; NaN outside. Vectorised."""
        i, j = self.index_of(x, y)
        return self._lookup("expanded", i, j, np.nan)

    def discrete_at(self, i, j):
        """M_E'(i, j) in k units; int32 max outside. Vectorised."""
        return self._lookup("discrete", i, j, _OUTSIDE_DISCRETE)

    def to_elevation_map(self, i_lo=None, i_hi=None, j_lo=None, j_hi=None):
        """The map (or the window of it given) as an in-memory ElevationMap.

        M_E and M_E' in the window are those of the whole map (not of the window alone).

        Raises
        ------
        TerrainError
            The window holds nodata cells or lies partly outside the map.
        """
        from qpsfly.terrain.elevation_map import ElevationMap

        t = self.tiled
        i_lo = t.i0 if i_lo is None else int(i_lo)
        i_hi = t.i0 + t.nx if i_hi is None else int(i_hi)
        j_lo = t.j0 if j_lo is None else int(j_lo)
        j_hi = t.j0 + t.ny if j_hi is None else int(j_hi)
        if not (t.i0 <= i_lo < i_hi <= t.i0 + t.nx and t.j0 <= j_lo < j_hi <= t.j0 + t.ny):
            raise TerrainError(f"window i {i_lo}..{i_hi}, j {j_lo}..{j_hi} is not inside "
                               f"the map")
        elevation = self.window("elevation", i_lo, i_hi, j_lo, j_hi)
        if not np.isfinite(elevation).all():
            raise TerrainError(f"{t.path}: the window holds cells without data (nodata)")
        return ElevationMap(
            elevation=elevation,
            expanded=self.window("expanded", i_lo, i_hi, j_lo, j_hi),
            discrete=self.window("discrete", i_lo, i_hi, j_lo, j_hi),
            i0=i_lo, j0=j_lo, resolution=t.resolution, clearance=self.clearance,
            meta=dict(t.meta),
        )

    def crop_around(self, points_m, margin_m: float = 100.0):
        """:meth:`to_elevation_map` of the box around ENU points (n, 2+) grown by
        ``margin_m`` metres, clipped to the map."""
        p = np.asarray(points_m, dtype=float)[:, :2]
        t, d = self.tiled, self.resolution
        i_lo = max(t.i0, math.floor((p[:, 0].min() - margin_m) / d + 0.5))
        j_lo = max(t.j0, math.floor((p[:, 1].min() - margin_m) / d + 0.5))
        i_hi = min(t.i0 + t.nx, math.floor((p[:, 0].max() + margin_m) / d + 0.5) + 1)
        j_hi = min(t.j0 + t.ny, math.floor((p[:, 1].max() + margin_m) / d + 0.5) + 1)
        return self.to_elevation_map(i_lo, i_hi, j_lo, j_hi)
