"""LAS/LAZ ingest: header, CRS and units, chunked points in the local ENU frame.

* LAS 1.2-1.4 and LAZ (laspy with the lazrs backend), read in chunks.
* CRS: the file's WKT or GeoTIFF VLRs (``laspy`` ``parse_crs``), or an override. A file
  with neither is an error ("no CRS in file; pass --crs").
* Units: x and y are in the horizontal CRS's units and pyproj converts them. z is scaled to
  metres by the vertical CRS's unit (compound CRS), else by the horizontal unit (a projected
  CRS in feet has heights in feet), else (geographic, no vertical CRS) metres.
* Heights: the vertical datum is taken as AMSL (NAVD88 and similar orthometric datums are
  mean sea level to well within the map's metre cells); no geoid shift is applied.
* Returns of classification 7 (low noise) and 18 (high noise) and withheld points are
  dropped; every other class (ground, buildings, vegetation, bridge decks, ...) is obstacle.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import laspy
import numpy as np
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError, ProjError

from qpsfly.errors import TerrainError
from qpsfly.frames import LocalFrame

__all__ = ["NOISE_CLASSES", "LasTile", "PointChunk", "parse_crs_override"]

#: ASPRS classes dropped as noise: 7 low point (noise), 18 high noise (LAS 1.4).
NOISE_CLASSES = (7, 18)


def parse_crs_override(crs):
    """A user CRS string (``EPSG:2868``, WKT, PROJ) or pyproj CRS -> pyproj CRS."""
    if crs is None or isinstance(crs, CRS):
        return crs
    try:
        return CRS.from_user_input(crs)
    except CRSError:
        raise TerrainError(f"--crs {crs!r}: not a CRS pyproj knows") from None


def _unit_factor(axis) -> float:
    factor = float(axis.unit_conversion_factor)
    return factor if np.isfinite(factor) and factor > 0 else 1.0


@dataclass(frozen=True)
class CrsUnits:
    """The parts of a file's CRS that ingest needs.

    Attributes
    ----------
    horizontal : pyproj.CRS
        2-D CRS of x, y (pyproj converts its units).
    vertical_to_m : float
        Metres per unit of z.
    vertical_source : str
        Where ``vertical_to_m`` came from: "vertical CRS", "horizontal unit" or "default".
    """

    horizontal: object
    vertical_to_m: float
    vertical_source: str


def resolve_crs_units(crs) -> CrsUnits:
    """Split a (possibly compound or bound) CRS into its horizontal CRS and z unit."""
    base = crs.source_crs if crs.is_bound and crs.source_crs is not None else crs
    vertical = None
    horizontal = base
    if base.is_compound:
        subs = base.sub_crs_list
        horizontal = next((s for s in subs if not s.is_vertical), None)
        vertical = next((s for s in subs if s.is_vertical), None)
        if horizontal is None:
            raise TerrainError(f"CRS {crs.name!r} has no horizontal part")
        if horizontal.is_bound and horizontal.source_crs is not None:
            horizontal = horizontal.source_crs
    elif base.is_vertical:
        raise TerrainError(f"CRS {crs.name!r} is vertical only; pass a horizontal --crs")
    if vertical is not None:
        return CrsUnits(horizontal, _unit_factor(vertical.axis_info[0]), "vertical CRS")
    axes = horizontal.axis_info
    if len(axes) >= 3:
        z_to_m = _unit_factor(axes[2])
        horizontal = horizontal.to_2d()
        return CrsUnits(horizontal, z_to_m, "third axis")
    if horizontal.is_projected and axes:
        return CrsUnits(horizontal, _unit_factor(axes[0]), "horizontal unit")
    return CrsUnits(horizontal, 1.0, "default (metres)")


@dataclass(frozen=True)
class PointChunk:
    """One batch of returns in local ENU.

    Attributes
    ----------
    x, y, z : numpy.ndarray, float64, shape (n,)
        ENU metres (z AMSL).
    keep : numpy.ndarray, bool, shape (n,)
        Not noise (class 7, 18) and not withheld.
    noise, withheld : numpy.ndarray, bool, shape (n,)
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    keep: np.ndarray
    noise: np.ndarray
    withheld: np.ndarray


class LasTile:
    """One LAS/LAZ file opened for ingest into a :class:`~qpsfly.frames.LocalFrame`.

    Opening reads only the header and VLRs; :meth:`chunks` streams the points.

    Parameters
    ----------
    path : str or Path
    frame : LocalFrame
        Target frame: points go to its WGS84 UTM zone, minus the origin's UTM coordinates.
    crs : str or pyproj.CRS, optional
        Override for the file's CRS.
    """

    def __init__(self, path, frame: LocalFrame, crs=None):
        self.path = Path(path)
        self.frame = frame
        if not self.path.exists():
            raise TerrainError(f"{self.path}: file not found")
        if self.path.is_dir():
            raise TerrainError(f"{self.path}: is a directory, not a LAS/LAZ file")
        try:
            with laspy.open(self.path) as reader:
                self.header = reader.header
                file_crs = self.header.parse_crs()
        except laspy.errors.LaspyException as exc:
            raise TerrainError(f"{self.path}: not a readable LAS/LAZ file ({exc})") from None
        except (OSError, ValueError, RuntimeError, EOFError) as exc:
            raise TerrainError(f"{self.path}: not a readable LAS/LAZ file ({exc})") from None
        except Exception as exc:  # noqa: BLE001 - pyproj/laspy errors on garbage CRS VLRs
            raise TerrainError(f"{self.path}: unreadable CRS VLR ({exc})") from None
        override = parse_crs_override(crs)
        if override is not None:
            self.crs, self.crs_source = override, "override"
        elif file_crs is not None:
            self.crs, self.crs_source = file_crs, "file"
        else:
            raise TerrainError(f"{self.path}: no CRS in file; pass --crs")
        try:
            self.units = resolve_crs_units(self.crs)
        except TerrainError as exc:
            raise TerrainError(f"{self.path}: {exc}") from None
        try:
            self._transformer = Transformer.from_crs(
                self.units.horizontal, frame.crs, always_xy=True
            )
        except ProjError as exc:
            raise TerrainError(
                f"{self.path}: cannot transform CRS {self.crs.name!r} to "
                f"EPSG:{frame.utm_epsg} ({exc})"
            ) from None
        self.point_count = int(self.header.point_count)
        self.compressed = bool(self.header.are_points_compressed)
        self._check_size()

    def _check_size(self) -> None:
        if self.compressed:
            return
        need = int(self.header.offset_to_point_data) + self.point_count * int(
            self.header.point_format.size
        )
        have = os.path.getsize(self.path)
        if have < need:
            raise TerrainError(
                f"{self.path}: truncated LAS file ({have} bytes, header promises "
                f"{self.point_count} points = {need} bytes)"
            )

    # -- metadata -----------------------------------------------------------------------
    @property
    def version(self) -> str:
        return str(self.header.version)

    @property
    def point_format_id(self) -> int:
        return int(self.header.point_format.id)

    def _to_enu_xy(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        e, n = self._transformer.transform(x, y)
        e0, n0 = self.frame.origin_utm
        return np.asarray(e, dtype=np.float64) - e0, np.asarray(n, dtype=np.float64) - n0

    @property
    def bounds_enu(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) in ENU metres of the header's extent (densified)."""
        mins, maxs = self.header.mins, self.header.maxs
        try:
            e0, n0, e1, n1 = self._transformer.transform_bounds(
                float(mins[0]), float(mins[1]), float(maxs[0]), float(maxs[1]), densify_pts=21
            )
        except ProjError as exc:
            raise TerrainError(
                f"{self.path}: header extent cannot be transformed ({exc})"
            ) from None
        if not all(np.isfinite(v) for v in (e0, n0, e1, n1)):
            raise TerrainError(f"{self.path}: header extent is outside the CRS's area of use")
        oe, on = self.frame.origin_utm
        return (e0 - oe, n0 - on, e1 - oe, n1 - on)

    @property
    def footprint_enu(self) -> np.ndarray:
        """The header rectangle's corners in ENU metres, shape (4, 2), counter-clockwise."""
        mins, maxs = self.header.mins, self.header.maxs
        x = np.array([mins[0], maxs[0], maxs[0], mins[0]], dtype=np.float64)
        y = np.array([mins[1], mins[1], maxs[1], maxs[1]], dtype=np.float64)
        e, n = self._to_enu_xy(x, y)
        return np.column_stack([e, n])

    @property
    def epsg(self) -> int | None:
        """The EPSG code of the tile's CRS, if pyproj finds one (computed once)."""
        if not hasattr(self, "_epsg"):
            self._epsg = self.crs.to_epsg()
        return self._epsg

    def describe(self) -> dict:
        """JSON-able summary for map meta."""
        return {
            "path": str(self.path),
            "las_version": self.version,
            "point_format": self.point_format_id,
            "compressed": self.compressed,
            "point_count": self.point_count,
            "crs": self.crs.name,
            "crs_source": self.crs_source,
            "crs_epsg": self.epsg,
            "horizontal_crs": self.units.horizontal.name,
            "vertical_to_m": self.units.vertical_to_m,
            "vertical_unit_source": self.units.vertical_source,
        }

    # -- points -------------------------------------------------------------------------
    def chunks(self, chunk_size: int = 2_000_000) -> Iterator[PointChunk]:
        """Stream the points as :class:`PointChunk` batches of at most ``chunk_size``."""
        n_read = 0
        try:
            with laspy.open(self.path) as reader:
                for points in reader.chunk_iterator(chunk_size):
                    n = len(points)
                    if n == 0:
                        break
                    n_read += n
                    x, y = self._to_enu_xy(np.asarray(points.x), np.asarray(points.y))
                    z = np.asarray(points.z, dtype=np.float64) * self.units.vertical_to_m
                    classification = np.asarray(points.classification)
                    noise = np.isin(classification, NOISE_CLASSES)
                    withheld = np.asarray(points.withheld).astype(bool)
                    keep = ~noise & ~withheld & np.isfinite(x) & np.isfinite(y)
                    yield PointChunk(x, y, z, keep, noise, withheld)
        except TerrainError:
            raise
        except laspy.errors.LaspyException as exc:
            raise TerrainError(f"{self.path}: corrupt LAS/LAZ data ({exc})") from None
        except (OSError, ValueError, RuntimeError, EOFError) as exc:
            # lazrs raises RuntimeError, raw LAS a ValueError, on a cut-off file
            raise TerrainError(f"{self.path}: truncated or corrupt point data ({exc})") from None
        if n_read < self.point_count:
            raise TerrainError(
                f"{self.path}: truncated: {n_read} of {self.point_count} points readable"
            )
