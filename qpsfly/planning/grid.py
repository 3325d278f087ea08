"""The search grid of Eq. F: what A*, ``connectable`` and the planner share.

A :class:`SearchGrid` is a thin, pure-numpy view of an elevation map: the discrete expanded
map M_E' (the highest obstacle k-index per column) and, per column, the highest k-index the
planner may use (the ceiling). Node (i, j, k) is free iff (i, j) lies in the map and
``M_E'(i, j) < k <= ceiling_k(i, j)``; in continuous terms a point of column (i, j) is in
the allowed band iff ``(M_E'(i, j) + 1/2) D <= z <= (ceiling_k(i, j) + 1/2) D``, i.e. its
k-index F(z) is free (F rounds half up, so the band's upper edge is kept closed: a
conservative choice only at a measure-zero boundary).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from qpsfly.errors import PlanningError

__all__ = ["SearchGrid", "index_of_point"]

#: Ceiling value meaning "no ceiling" before :meth:`SearchGrid.build` caps it.
_NO_CEILING = np.iinfo(np.int32).max // 4


def index_of_point(position_m, resolution_m: float) -> tuple[int, int, int]:
    """Eq. F: (x, y, z) metres -> (floor(x/D + 1/2), floor(y/D + 1/2), floor(z/D + 1/2))."""
    p = np.asarray(position_m, dtype=float)
    return tuple(math.floor(c / resolution_m + 0.5) for c in p)  # type: ignore[return-value]


@dataclass(frozen=True)
class SearchGrid:
    """The discrete free space the planner searches.

    Attributes
    ----------
    discrete : ndarray of int32, shape (ny, nx)
        M_E', indexed ``[j - j0, i - i0]``.
    ceiling_k : ndarray of int32, shape (ny, nx)
        Highest usable k-index per column (from ``max_altitude_agl`` above M, or a global
        top layer above every obstacle when there is no ceiling).
    i0, j0 : int
        Grid index of column ``[0, 0]``.
    resolution_m : float
        D, metres.
    has_ceiling : bool
        Whether ``ceiling_k`` comes from a ``max_altitude_agl`` ceiling.
    blocked : ndarray of bool, shape (ny, nx), or None
        Columns with no free k at all (a geofence, :mod:`qpsfly.planning.geofence`): their
        ``ceiling_k`` is ``M_E' - 1``, an empty band.
    cap_k : int or None
        A global cap on ``ceiling_k`` (the fence ceiling).
    """

    discrete: np.ndarray
    ceiling_k: np.ndarray
    i0: int
    j0: int
    resolution_m: float
    has_ceiling: bool = False
    blocked: np.ndarray | None = None
    cap_k: int | None = None

    @classmethod
    def build(
        cls,
        discrete,
        i0: int,
        j0: int,
        resolution_m: float,
        *,
        elevation=None,
        max_altitude_agl_m: float | None = None,
        top_k: int | None = None,
    ) -> SearchGrid:
        """Make a grid from raw arrays.

        Parameters
        ----------
        discrete : array_like of int, shape (ny, nx)
            M_E'.
        i0, j0 : int
            Index of column ``[0, 0]``.
        resolution_m : float
            D, metres.
        elevation : array_like of float, shape (ny, nx), optional
            M (the DSM), needed for a ceiling: ``k D <= M(i, j) + max_altitude_agl_m``.
        max_altitude_agl_m : float, optional
            The ceiling above M; None for none.
        top_k : int, optional
            Without a ceiling, the highest layer searched. Default ``max(M_E') + 1``: every
            column is free there, and clamping a path's height to that layer never makes it
            longer (the clamp is 1-Lipschitz), so no optimal path is lost. The planner raises
            it to cover the start and goal.
        """
        disc = np.ascontiguousarray(discrete, dtype=np.int32)
        if disc.ndim != 2 or disc.size == 0:
            raise PlanningError(f"discrete map must be a non-empty 2D array, got {disc.shape}")
        if not (math.isfinite(resolution_m) and resolution_m > 0):
            raise PlanningError(f"resolution must be > 0, got {resolution_m!r}")
        if max_altitude_agl_m is not None:
            if elevation is None:
                raise PlanningError("a max_altitude_agl ceiling needs the elevation map M")
            elev = np.asarray(elevation, dtype=float)
            if elev.shape != disc.shape:
                raise PlanningError(f"elevation {elev.shape} and discrete {disc.shape} differ")
            ceiling = np.floor((elev + float(max_altitude_agl_m)) / resolution_m)
            ceiling = np.where(np.isfinite(ceiling), ceiling, -_NO_CEILING)
            ceiling = np.clip(ceiling, -_NO_CEILING, _NO_CEILING).astype(np.int32)
            has_ceiling = True
        else:
            top = int(disc.max()) + 1 if top_k is None else int(top_k)
            ceiling = np.full(disc.shape, top, dtype=np.int32)
            has_ceiling = False
        disc.setflags(write=False)
        ceiling.setflags(write=False)
        return cls(disc, ceiling, int(i0), int(j0), float(resolution_m), has_ceiling)

    @classmethod
    def from_map(
        cls, elevation_map, *, max_altitude_agl_m: float | None = None
    ) -> SearchGrid:
        """Grid of a :class:`qpsfly.terrain.ElevationMap` (uses .discrete, .elevation, i0, j0)."""
        return cls.build(
            elevation_map.discrete,
            elevation_map.i0,
            elevation_map.j0,
            elevation_map.resolution,
            elevation=elevation_map.elevation,
            max_altitude_agl_m=max_altitude_agl_m,
        )

    def with_top(self, top_k: int) -> SearchGrid:
        """Without a ceiling: raise the top layer to at least ``top_k`` (blocked columns and
        the cap stay)."""
        if self.has_ceiling or top_k <= self._top:
            return self
        ceiling = np.full(self.discrete.shape, int(top_k), dtype=np.int32)
        return SearchGrid(self.discrete, ceiling, self.i0, self.j0, self.resolution_m,
                          False)._restrict(self.blocked, self.cap_k)

    @property
    def _top(self) -> int:
        """The uniform top layer of a grid without ceiling, before any restriction."""
        if self.blocked is None or self.blocked.all():
            return int(self.ceiling_k.max())
        # max over the open columns without a boolean-indexed copy of the grid
        return int(np.max(self.ceiling_k, where=~self.blocked,
                          initial=np.iinfo(np.int32).min))

    def restricted(self, blocked: np.ndarray | None, cap_k: int | None) -> SearchGrid:
        """This grid with ``blocked`` columns emptied and ``ceiling_k`` capped at ``cap_k``
        (both kept by :meth:`with_top`); combines with earlier restrictions."""
        if blocked is not None:
            blocked = np.asarray(blocked, dtype=bool)
            if blocked.shape != self.discrete.shape:
                raise PlanningError(f"blocked {blocked.shape} and discrete "
                                    f"{self.discrete.shape} differ")
            if self.blocked is not None:
                blocked = blocked | self.blocked
        else:
            blocked = self.blocked
        if self.cap_k is not None:
            cap_k = self.cap_k if cap_k is None else min(cap_k, self.cap_k)
        return self._restrict(blocked, cap_k)

    def _restrict(self, blocked: np.ndarray | None, cap_k: int | None) -> SearchGrid:
        if blocked is None and cap_k is None:
            return self
        ceiling = self.ceiling_k.copy()
        if cap_k is not None:
            # when the cap is below the top layer, the cap is the top of the search
            ceiling = np.minimum(ceiling, np.int32(max(min(cap_k, 2**30), -(2**30))))
        if blocked is not None:
            ceiling = np.where(blocked, self.discrete - 1, ceiling).astype(np.int32)
            blocked = blocked.copy()
            blocked.setflags(write=False)
        ceiling.setflags(write=False)
        return SearchGrid(self.discrete, ceiling, self.i0, self.j0, self.resolution_m,
                          self.has_ceiling, blocked, cap_k)

    # -- queries ------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx)."""
        return self.discrete.shape  # type: ignore[return-value]

    def contains(self, i: int, j: int) -> bool:
        ny, nx = self.discrete.shape
        return 0 <= i - self.i0 < nx and 0 <= j - self.j0 < ny

    def is_free(self, i: int, j: int, k: int) -> bool:
        """Node (i, j, k) is free: in the map, above M_E', not above the ceiling."""
        if not self.contains(i, j):
            return False
        c = (j - self.j0, i - self.i0)
        return int(self.discrete[c]) < k <= int(self.ceiling_k[c])

    def index_of(self, position_m) -> tuple[int, int, int]:
        """Eq. F of a point, metres -> (i, j, k)."""
        return index_of_point(position_m, self.resolution_m)

    def position_of(self, index) -> np.ndarray:
        """Eq. F^-1: (i, j, k) -> (iD, jD, kD) metres, shape (3,)."""
        return np.asarray(index, dtype=float) * self.resolution_m
