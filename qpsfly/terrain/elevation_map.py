"""ElevationMap: the DSM M, its expansion M_E, the discrete M_E', and the map.npz contract.

map.npz (a contract: other tools read it; :meth:`ElevationMap.load` checks its layers agree)::

    elevation   float32 (ny, nx)  M,   metres AMSL, indexed [j - j0, i - i0]
    expanded    float32 (ny, nx)  M_E, metres AMSL (Minkowski expansion by r = clearance)
    discrete    int32   (ny, nx)  M_E' in k units: node (i, j, k) is free iff k > M_E'
    i0, j0      int64 scalars     grid index of column 0 / row 0 (Eq. F)
    resolution  float64 scalar    D, metres; cell (i, j) is centred at (i D, j D) ENU
    clearance   float64 scalar    r = epsilon + delta, metres
    meta        str (JSON)        origin, utm_epsg, source files, CRS, point counts, ...
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from qpsfly.errors import QpsflyError, TerrainError
from qpsfly.fileio import atomic_output
from qpsfly.frames import GeoPoint, utm_epsg_for
from qpsfly.terrain.expand import cap_structure, discretise, float32_ceil, minkowski_expand

__all__ = ["OUTSIDE_DISCRETE", "ElevationMap", "cell_index"]

#: discrete_at() outside the map: no k is above it, so nothing outside is free.
OUTSIDE_DISCRETE = int(np.iinfo(np.int32).max)

_ARRAY_KEYS = ("elevation", "expanded", "discrete")
_SCALAR_KEYS = ("i0", "j0", "resolution", "clearance", "meta")


def cell_index(x, y, resolution: float):
    """Eq. F horizontally: ``(floor(x/D + 1/2), floor(y/D + 1/2))``, int64 (or ints)."""
    i = np.floor(np.asarray(x, dtype=np.float64) / resolution + 0.5).astype(np.int64)
    j = np.floor(np.asarray(y, dtype=np.float64) / resolution + 0.5).astype(np.int64)
    if i.ndim == 0 and j.ndim == 0:
        return int(i), int(j)
    return i, j


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class ElevationMap:
    """An elevation map on the grid of Eq. F.

    Attributes
    ----------
    elevation : numpy.ndarray, float32, shape (ny, nx)
        M, metres AMSL, indexed ``[j - j0, i - i0]``: the highest kept return per cell.
    expanded : numpy.ndarray, float32, shape (ny, nx)
        M_E, metres AMSL: exact Minkowski expansion of the cell boxes by a ball of radius
        ``clearance`` (see :mod:`qpsfly.terrain.expand`).
    discrete : numpy.ndarray, int32, shape (ny, nx)
        M_E' = floor(M_E / D + 1/2); node (i, j, k) is free iff ``k > M_E'``.
    i0, j0 : int
        Grid index of column 0 / row 0. Cell (i, j) is centred at (i D, j D) in local ENU.
    resolution : float
        D, metres.
    clearance : float
        r = epsilon + delta, metres, used for ``expanded``.
    meta : dict
        JSON-able provenance: origin, utm_epsg, sources, CRS, point counts, ...
    """

    elevation: np.ndarray
    expanded: np.ndarray
    discrete: np.ndarray
    i0: int
    j0: int
    resolution: float
    clearance: float
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        elevation = np.asarray(self.elevation)
        if elevation.ndim != 2 or elevation.size == 0:
            raise TerrainError(f"elevation must be a non-empty 2-D array, got {elevation.shape}")
        for name in _ARRAY_KEYS:
            a = np.asarray(getattr(self, name))
            if a.shape != elevation.shape:
                raise TerrainError(f"{name} has shape {a.shape}, elevation {elevation.shape}")
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise TerrainError(f"resolution must be > 0 metres, got {self.resolution!r}")
        if not (np.isfinite(self.clearance) and self.clearance >= 0):
            raise TerrainError(f"clearance must be >= 0 metres, got {self.clearance!r}")
        object.__setattr__(self, "elevation", _frozen(float32_ceil(elevation)))
        object.__setattr__(self, "expanded", _frozen(float32_ceil(self.expanded)))
        object.__setattr__(self, "discrete", _frozen(np.asarray(self.discrete, np.int32)))
        object.__setattr__(self, "i0", int(self.i0))
        object.__setattr__(self, "j0", int(self.j0))
        object.__setattr__(self, "resolution", float(self.resolution))
        object.__setattr__(self, "clearance", float(self.clearance))
        object.__setattr__(self, "meta", dict(self.meta or {}))
        if not np.isfinite(self.elevation).all() or not np.isfinite(self.expanded).all():
            raise TerrainError("elevation map has NaN or infinite heights")

    # -- construction -------------------------------------------------------------------
    @classmethod
    def from_elevation(
        cls,
        elevation,
        i0: int,
        j0: int,
        resolution: float,
        clearance: float,
        meta: dict | None = None,
    ) -> ElevationMap:
        """Build a map from M alone: computes M_E (Minkowski) and M_E' (Eq. M_E').

        Parameters
        ----------
        elevation : array_like, shape (ny, nx)
            M, metres AMSL, finite, indexed ``[j - j0, i - i0]``.
        i0, j0 : int
            Grid index of column 0 / row 0.
        resolution : float
            D, metres.
        clearance : float
            r, metres.
        meta : dict, optional
        """
        m = np.asarray(elevation, dtype=np.float64)
        if m.ndim != 2 or m.size == 0:
            raise TerrainError(f"elevation must be a non-empty 2-D array, got shape {m.shape}")
        if not np.isfinite(m).all():
            raise TerrainError("elevation has NaN or infinite cells")
        if not (np.isfinite(resolution) and resolution > 0):
            raise TerrainError(f"resolution must be > 0 metres, got {resolution!r}")
        if not (np.isfinite(clearance) and clearance >= 0):
            raise TerrainError(f"clearance must be >= 0 metres, got {clearance!r}")
        m32 = float32_ceil(m)
        expanded = minkowski_expand(m32, resolution, clearance)
        meta = dict(meta or {})
        meta.setdefault("expansion", "minkowski ball, grey dilation with spherical cap")
        meta.setdefault("discrete", "floor(expanded / resolution + 1/2); free iff k > discrete")
        return cls(
            elevation=m32,
            expanded=expanded,
            discrete=discretise(expanded, resolution),
            i0=int(i0),
            j0=int(j0),
            resolution=float(resolution),
            clearance=float(clearance),
            meta=meta,
        )

    # -- geometry -----------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx)."""
        return tuple(self.elevation.shape)

    @property
    def bounds_enu(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the union of the cell boxes, metres ENU."""
        ny, nx = self.shape
        d = self.resolution
        return (
            (self.i0 - 0.5) * d,
            (self.j0 - 0.5) * d,
            (self.i0 + nx - 0.5) * d,
            (self.j0 + ny - 0.5) * d,
        )

    def index_of(self, x, y):
        """Eq. F horizontally: ``(floor(x/D + 1/2), floor(y/D + 1/2))``, int64 (or ints)."""
        return cell_index(x, y, self.resolution)

    def k_of(self, z):
        """Eq. F vertically: ``floor(z/D + 1/2)``, int64 (or int)."""
        k = np.floor(np.asarray(z, dtype=np.float64) / self.resolution + 0.5).astype(np.int64)
        return int(k) if k.ndim == 0 else k

    def contains_index(self, i, j):
        """Whether grid index (i, j) is a cell of the map (bool or bool array)."""
        ny, nx = self.shape
        i = np.asarray(i)
        j = np.asarray(j)
        inside = (i >= self.i0) & (i < self.i0 + nx) & (j >= self.j0) & (j < self.j0 + ny)
        return bool(inside) if inside.ndim == 0 else inside

    def _lookup(self, grid: np.ndarray, i, j, outside):
        i = np.asarray(i, dtype=np.int64)
        j = np.asarray(j, dtype=np.int64)
        inside = np.asarray(self.contains_index(i, j))
        col = np.where(inside, i - self.i0, 0)
        row = np.where(inside, j - self.j0, 0)
        values = np.where(inside, grid[row, col], outside)
        return values[()] if values.ndim == 0 else values

    def elevation_at(self, x, y):
        """M of the cell containing (x, y) ENU metres; NaN outside. Vectorised."""
        i, j = self.index_of(x, y)
        return self._lookup(self.elevation, i, j, np.float32(np.nan))

    def expanded_at(self, x, y):
        """M_E of the cell containing (x, y) ENU metres; NaN outside. Vectorised."""
        i, j = self.index_of(x, y)
        return self._lookup(self.expanded, i, j, np.float32(np.nan))

    def discrete_at(self, i, j):
        """M_E'(i, j) in k units; ``np.iinfo(np.int32).max`` outside. Vectorised."""
        return self._lookup(self.discrete, i, j, np.int32(OUTSIDE_DISCRETE))

    def is_free_node(self, i, j, k):
        """Eq. M_E' test of Algorithm 1: node (i, j, k) is free iff ``k > M_E'(i, j)``."""
        free = np.asarray(k) > self.discrete_at(i, j)
        return bool(free) if free.ndim == 0 else free

    # -- files --------------------------------------------------------------------------
    def save(self, path) -> Path:
        """Write the map.npz contract, atomically (temporary file + rename).

        Parameters
        ----------
        path : str or Path
            Destination; written as given (no ``.npz`` appended).
        """
        path = Path(path)
        try:
            meta_json = json.dumps(self.meta, allow_nan=False, sort_keys=True)
        except (TypeError, ValueError) as exc:
            raise TerrainError(f"{path}: map meta is not JSON-able ({exc})") from None
        with atomic_output(path, TerrainError, "map") as tmp, open(tmp, "wb") as fh:
            # A file object, so numpy does not append ".npz" to the name.
            np.savez_compressed(
                fh,
                elevation=self.elevation,
                expanded=self.expanded,
                discrete=self.discrete,
                i0=np.int64(self.i0),
                j0=np.int64(self.j0),
                resolution=np.float64(self.resolution),
                clearance=np.float64(self.clearance),
                meta=np.array(meta_json),
            )
        return path

    @classmethod
    def load(cls, path) -> ElevationMap:
        """Read a map.npz written by :meth:`save` (or by anything honouring the contract)."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as npz:
                missing = [k for k in _ARRAY_KEYS + _SCALAR_KEYS if k not in npz.files]
                if missing:
                    raise TerrainError(f"{path}: not a qpsfly map (no '{missing[0]}')")
                data = {k: npz[k] for k in _ARRAY_KEYS + _SCALAR_KEYS}
        except FileNotFoundError:
            raise TerrainError(f"{path}: map file not found") from None
        except IsADirectoryError:
            raise TerrainError(f"{path}: is a directory, not a map file") from None
        except (zipfile.BadZipFile, ValueError, EOFError, OSError) as exc:
            raise TerrainError(f"{path}: not a readable .npz map ({exc})") from None
        for name in ("elevation", "expanded"):
            a = data[name]
            if a.ndim != 2 or a.dtype.kind != "f":
                raise TerrainError(f"{path}: '{name}' must be a 2-D float array")
        if data["discrete"].ndim != 2 or data["discrete"].dtype.kind not in "iu":
            raise TerrainError(f"{path}: 'discrete' must be a 2-D integer array")
        scalars: dict[str, Any] = {}
        for name, kind in (("i0", "iu"), ("j0", "iu"), ("resolution", "fiu"), ("clearance", "fiu")):
            a = data[name]
            if a.ndim != 0 or a.dtype.kind not in kind:
                raise TerrainError(f"{path}: '{name}' must be a scalar")
            scalars[name] = a.item()
        try:
            meta = json.loads(str(data["meta"]))
        except json.JSONDecodeError as exc:
            raise TerrainError(f"{path}: 'meta' is not JSON ({exc})") from None
        if not isinstance(meta, dict):
            raise TerrainError(f"{path}: 'meta' must be a JSON object")
        try:
            emap = cls(
                elevation=data["elevation"],
                expanded=data["expanded"],
                discrete=data["discrete"],
                meta=meta,
                **scalars,
            )
            emap.check_consistent()
        except TerrainError as exc:
            raise TerrainError(f"{path}: {exc}") from None
        return emap

    def check_consistent(self) -> None:
        """Refuse layers that contradict each other (a map file is input, not a promise).

        The planner reads only M_E'; the check reads M. A file whose layers disagree
        would plan through what the check calls a building. Exact tests, cheap (one grey
        dilation and one maximum filter, ~30 ms for the campus map):

        * M_E >= M in every cell;
        * M_E' == floor(M_E / D + 1/2) in every cell (Eq. M_E');
        * M_E >= the Minkowski expansion of M by ``clearance`` in every cell (a larger
          M_E is conservative, hence accepted);
        * M_E == M + clearance (rounded up to float32) at every cell that is the highest
          within reach of its ball ("flat" cells: there the expansion is exactly M + r, so
          a stated clearance that M_E - M does not show is refused);
        * ``meta`` origin a [lat, lon, alt] and its ``utm_epsg`` that origin's zone.

        Raises
        ------
        TerrainError
            One line naming the layer that disagrees and the first cell (i, j) where.
        """
        m = self.elevation.astype(np.float64)
        e = self.expanded.astype(np.float64)
        d, r = self.resolution, self.clearance

        def first(bad: np.ndarray) -> str:
            jj, ii = np.unravel_index(int(np.argmax(bad)), bad.shape)
            return (f"{int(bad.sum())} of {bad.size} cells, first (i, j) = "
                    f"({ii + self.i0}, {jj + self.j0})")

        bad = e < m
        if bad.any():
            raise TerrainError(f"expanded (M_E) is below elevation (M) at {first(bad)}")
        bad = self.discrete != discretise(self.expanded, d)
        if bad.any():
            raise TerrainError(f"discrete (M_E') is not floor(M_E / {d:g} + 1/2) at {first(bad)}")
        bad = self.expanded < minkowski_expand(self.elevation, d, r)
        if bad.any():
            raise TerrainError(f"expanded (M_E) is below the expansion of elevation (M) by "
                               f"clearance {r:g} m at {first(bad)}")
        footprint, _ = cap_structure(d, r)
        top = m >= ndimage.maximum_filter(m, footprint=footprint, mode="nearest")
        bad = top & (self.expanded != float32_ceil(m + r))
        if bad.any():
            jj, ii = np.unravel_index(int(np.argmax(bad)), bad.shape)
            raise TerrainError(
                f"clearance {r:g} m disagrees with expanded - elevation = "
                f"{e[jj, ii] - m[jj, ii]:.6g} m at flat cells: {first(bad)}")
        origin = self.meta.get("origin")
        if origin is not None:
            try:
                geo = GeoPoint(*(float(v) for v in origin))
            except (TypeError, ValueError, QpsflyError) as exc:
                raise TerrainError(f"meta origin must be [lat, lon, alt] ({exc})") from None
            epsg = self.meta.get("utm_epsg")
            if epsg is not None and epsg != utm_epsg_for(geo.lat_deg, geo.lon_deg):
                raise TerrainError(
                    f"meta utm_epsg {epsg} is not the UTM zone of meta origin "
                    f"({geo.lat_deg:g}, {geo.lon_deg:g}): EPSG:"
                    f"{utm_epsg_for(geo.lat_deg, geo.lon_deg)}")
