"""Minkowski expansion of a DSM by a ball, and the discrete map of Eq. M_E'.

The obstacle space of a cell DSM ``M`` is the union of the cell boxes
``[(i-1/2)D, (i+1/2)D) x [(j-1/2)D, (j+1/2)D) x (-inf, M[j, i]]``. The paper keeps the
vehicle a distance ``r = epsilon + delta`` away from it. "Translate the surface along its
normal" leaves gaps at the sharp edges of a discrete DSM (DESIGN.md), so the expanded map is
the exact Minkowski sum of the obstacle space with a ball of radius ``r``, taken per cell so
that it holds for *every* point of the cell:

    d(c, c') = D * hypot(max(0, |di| - 1), max(0, |dj| - 1))   (closest horizontal distance
                                                                 between the two cell boxes)
    M_E[c]  = max over c' with d(c, c') <= r of  M[c'] + sqrt(r**2 - d(c, c')**2)

which is a grey dilation with a non-flat, spherical-cap structuring element. Consequence
(property-tested): every point ``(x, y, z)`` with ``z > M_E`` of its own cell is farther
than ``r`` from every DSM cell box.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = [
    "cap_structure",
    "discretise",
    "float32_ceil",
    "minkowski_expand",
]


def float32_ceil(values) -> np.ndarray:
    """Round float64 values *up* to float32, so a stored bound never drops below the exact one.

    Parameters
    ----------
    values : array_like, float64
        Heights in metres.

    Returns
    -------
    numpy.ndarray, float32, same shape
        The smallest float32 values that are >= ``values``.
    """
    exact = np.asarray(values, dtype=np.float64)
    rounded = exact.astype(np.float32)
    low = rounded.astype(np.float64) < exact
    if np.any(low):
        rounded[low] = np.nextafter(rounded[low], np.float32(np.inf))
    return rounded


def cap_structure(resolution: float, clearance: float) -> tuple[np.ndarray, np.ndarray]:
    """Footprint and spherical-cap heights of the expansion, offsets in cells.

    Parameters
    ----------
    resolution : float
        Cell size D in metres.
    clearance : float
        Ball radius r in metres (>= 0).

    Returns
    -------
    footprint : numpy.ndarray, bool, shape (2n+1, 2n+1), n = 1 + floor(r / D)
        Cells c' (offset (dj, di) from the centre) whose box is within r of the centre box.
    cap : numpy.ndarray, float64, same shape
        ``sqrt(r**2 - d**2)`` on the footprint (metres), 0 elsewhere.
    """
    # Cells adjacent to c touch it (d = 0), hence the "1 +".
    half = 1 + int(np.floor(clearance / resolution))
    offsets = np.arange(-half, half + 1)
    gap_i = np.maximum(0, np.abs(offsets)[None, :] - 1) * resolution
    gap_j = np.maximum(0, np.abs(offsets)[:, None] - 1) * resolution
    dist2 = gap_i**2 + gap_j**2
    footprint = dist2 <= clearance**2
    cap = np.where(footprint, np.sqrt(np.maximum(clearance**2 - dist2, 0.0)), 0.0)
    return footprint, cap


def minkowski_expand(elevation, resolution: float, clearance: float) -> np.ndarray:
    """Expanded map M_E: exact Minkowski sum of the DSM cell boxes with a ball of radius r.

    Parameters
    ----------
    elevation : array_like, shape (ny, nx)
        M in metres AMSL, finite.
    resolution : float
        D, metres.
    clearance : float
        r = epsilon + delta, metres.

    Returns
    -------
    numpy.ndarray, float32, shape (ny, nx)
        M_E in metres AMSL, rounded up to float32. Beyond the map edge the edge cells are
        assumed to continue (``mode="nearest"``).
    """
    m = np.asarray(elevation, dtype=np.float64)
    footprint, cap = cap_structure(resolution, clearance)
    expanded = ndimage.grey_dilation(m, footprint=footprint, structure=cap, mode="nearest")
    return float32_ceil(expanded)


def discretise(expanded, resolution: float) -> np.ndarray:
    """Discrete expanded map M_E' of Eq. M_E', in k index units.

    With Eq. F, ``k = floor(z / D + 1/2)``, and the expanded obstacle space closed
    (``z <= M_E``), the largest k of an obstacle point in column (i, j) is

        M_E'(i, j) = floor(M_E[i, j] / D + 1/2).

    So a node is free iff ``k > M_E'``, and then ``(k - 1/2) D > M_E``: the node's whole
    vertical cell lies above M_E, and so does every segment from it to a 26-neighbour inside
    its own cell's column (it drops at most D/2 there). ``k = M_E'`` is not free: the point
    ``(k - 1/2) D <= M_E`` of its cell is in the expanded obstacle space.

    Parameters
    ----------
    expanded : array_like, float, shape (ny, nx)
        M_E in metres.
    resolution : float
        D in metres.

    Returns
    -------
    numpy.ndarray, int32, shape (ny, nx)
    """
    e = np.asarray(expanded, dtype=np.float64)
    return np.floor(e / resolution + 0.5).astype(np.int32)
