"""The DSM raster: highest return per cell (Eq. F cells), and hole filling.

Cell (i, j) is the box ``[(i-1/2)D, (i+1/2)D) x [(j-1/2)D, (j+1/2)D)`` in local ENU, i.e.
``i = floor(x / D + 1/2)`` (Eq. F). A :class:`CellMaxGrid` covers the cells
``i0 <= i < i0 + nx``, ``j0 <= j < j0 + ny`` and keeps the highest height seen per cell.

Hole filling (cells with no return), documented choice: **highest neighbour, ring by ring**.
An empty cell takes the highest value among its 8 neighbours filled in the previous ring,
working outwards from the data; equivalently, the highest return within the Chebyshev
distance from the cell to the nearest data. It is conservative (a hole is never lower than
the highest return next to it, so a gap in a roof is not filled with ground) at the cost of
growing roofs by about one cell where the cell beside them happened to get no return.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

__all__ = ["CellMaxGrid", "GridGeometry", "fill_holes"]


@dataclass(frozen=True)
class GridGeometry:
    """Which Eq. F cells a raster covers.

    Attributes
    ----------
    i0, j0 : int
        Grid index of column 0 / row 0.
    nx, ny : int
        Number of columns (east) and rows (north).
    resolution_m : float
        D, metres.
    """

    i0: int
    j0: int
    nx: int
    ny: int
    resolution_m: float

    @classmethod
    def covering(cls, bounds_enu, resolution_m: float) -> GridGeometry:
        """The cells whose boxes meet ``bounds_enu = (xmin, ymin, xmax, ymax)`` (metres)."""
        xmin, ymin, xmax, ymax = (float(v) for v in bounds_enu)
        i0 = math.floor(xmin / resolution_m + 0.5)
        j0 = math.floor(ymin / resolution_m + 0.5)
        i1 = math.floor(xmax / resolution_m + 0.5)
        j1 = math.floor(ymax / resolution_m + 0.5)
        return cls(i0, j0, i1 - i0 + 1, j1 - j0 + 1, float(resolution_m))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.ny, self.nx)

    @property
    def n_cells(self) -> int:
        return self.nx * self.ny

    @property
    def bounds_enu(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the union of the cell boxes, metres."""
        d = self.resolution_m
        return (
            (self.i0 - 0.5) * d,
            (self.j0 - 0.5) * d,
            (self.i0 + self.nx - 0.5) * d,
            (self.j0 + self.ny - 0.5) * d,
        )

    def flat_index(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Row-major cell numbers of ENU points and a mask of those inside the grid.

        Parameters
        ----------
        x, y : numpy.ndarray, shape (n,)
            ENU metres.

        Returns
        -------
        flat : numpy.ndarray, int64, shape (m,)
            ``(j - j0) * nx + (i - i0)`` of the points inside.
        inside : numpy.ndarray, bool, shape (n,)
        """
        d = self.resolution_m
        col = np.floor(x / d + 0.5).astype(np.int64) - self.i0
        row = np.floor(y / d + 0.5).astype(np.int64) - self.j0
        inside = (col >= 0) & (col < self.nx) & (row >= 0) & (row < self.ny)
        return row[inside] * self.nx + col[inside], inside


@numba.njit(cache=True)
def _scatter_max(grid_flat, flat_index, z):
    for n in range(flat_index.size):
        k = flat_index[n]
        grid_flat[k] = max(grid_flat[k], z[n])


class CellMaxGrid:
    """Accumulates the highest height per cell over any number of point batches.

    Parameters
    ----------
    geometry : GridGeometry
    """

    def __init__(self, geometry: GridGeometry):
        self.geometry = geometry
        self._flat = np.full(geometry.n_cells, -np.inf, dtype=np.float64)

    def add(self, flat_index: np.ndarray, z: np.ndarray) -> None:
        """Fold points in: ``flat_index`` (m,) int64 cell numbers, ``z`` (m,) metres."""
        if flat_index.size:
            _scatter_max(
                self._flat,
                np.ascontiguousarray(flat_index, dtype=np.int64),
                np.ascontiguousarray(z, dtype=np.float64),
            )

    @property
    def maxima(self) -> np.ndarray:
        """(ny, nx) float64 highest height per cell, ``-inf`` where no point fell."""
        return self._flat.reshape(self.geometry.shape)


@numba.njit(cache=True)
def _fill_rings(grid, max_rings):
    ny, nx = grid.shape
    filled = np.isfinite(grid)
    queued = filled.copy()
    frontier = np.empty(ny * nx, dtype=np.int64)
    n_front = 0
    for r in range(ny):
        for c in range(nx):
            if filled[r, c]:
                frontier[n_front] = r * nx + c
                n_front += 1
    ring = np.empty(ny * nx, dtype=np.int64)
    n_ring_cells = 0
    rings = 0
    while n_front > 0 and (max_rings < 0 or rings < max_rings):
        rings += 1
        n_ring = 0
        for q in range(n_front):
            r = frontier[q] // nx
            c = frontier[q] % nx
            v = grid[r, c]
            for dr in range(-1, 2):
                rr = r + dr
                if rr < 0 or rr >= ny:
                    continue
                for dc in range(-1, 2):
                    cc = c + dc
                    if cc < 0 or cc >= nx or filled[rr, cc]:
                        continue
                    if not queued[rr, cc]:
                        queued[rr, cc] = True
                        ring[n_ring] = rr * nx + cc
                        n_ring += 1
                        grid[rr, cc] = v
                    elif v > grid[rr, cc]:
                        grid[rr, cc] = v
        # A ring becomes data for the next one only once it is complete.
        for q in range(n_ring):
            filled[ring[q] // nx, ring[q] % nx] = True
            frontier[q] = ring[q]
        n_front = n_ring
        n_ring_cells += n_ring
    return n_ring_cells


def fill_holes(maxima: np.ndarray, max_rings: int | None = None) -> tuple[np.ndarray, int]:
    """Fill empty cells (``-inf`` / NaN) with the highest neighbour, ring by ring.

    Parameters
    ----------
    maxima : numpy.ndarray, float, shape (ny, nx)
        Highest return per cell; non-finite = no return. At least one finite cell.
    max_rings : int, optional
        Fill only cells within this Chebyshev distance (cells) of a return; the others stay
        ``-inf``. Default: every cell. A cell's fill depends only on the returns within
        that distance, so a bounded fill of a window with a halo of ``max_rings`` cells is
        exact in the window's core.

    Returns
    -------
    filled : numpy.ndarray, float64, shape (ny, nx)
        Every cell finite (within ``max_rings`` of a return); data cells unchanged.
    n_filled : int
        How many cells were filled.
    """
    grid = np.array(maxima, dtype=np.float64, copy=True)
    grid[np.isnan(grid)] = -np.inf
    if not np.isfinite(grid).any():
        raise ValueError("fill_holes needs at least one cell with data")
    n_filled = int(_fill_rings(grid, -1 if max_rings is None else int(max_rings)))
    return grid, n_filled
