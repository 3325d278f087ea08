"""A fence in local ENU: the zones the vehicle enforces and ``qpsfly check`` tests.

Pure. :class:`LocalFence` is a :class:`qpsfly.protocol.fence.Fence` re-expressed in a local
ENU frame (metres, z AMSL); :meth:`LocalFence.breach` says why a position is outside it
(outside an inclusion zone, inside an exclusion zone, above the ceiling), as ArduCopter's
AC_Fence checks each of them; :meth:`LocalFence.to_payload` is the ``/mission/fence`` log
record the vehicle writes and :meth:`LocalFence.from_payload` reads it back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.protocol.fence import Fence, FenceZone

__all__ = ["LocalFence", "point_in_polygon"]


def point_in_polygon(x: np.ndarray, y: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Whether each point (x, y) is inside the polygon (even-odd rule), vectorised.

    Parameters
    ----------
    x, y : ndarray, shape (n,)
        Points, m.
    vertices : ndarray, shape (k, 2)
        The polygon's vertices in order, m (it closes itself).
    """
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    inside = np.zeros(x.shape, dtype=bool)
    vx, vy = vertices[:, 0], vertices[:, 1]
    for a in range(len(vertices)):
        b = a - 1
        crosses = (vy[a] > y) != (vy[b] > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = vx[a] + (y - vy[a]) * (vx[b] - vx[a]) / (vy[b] - vy[a])
        inside ^= crosses & (x < x_at)
    return inside


def _distance_to_boundary(x: np.ndarray, y: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Distance of each point (x, y) to the polygon's edges, m, vectorised, shape (n,)."""
    a = vertices
    b = np.roll(vertices, 1, axis=0)
    ab = b - a  # (k, 2)
    length2 = np.maximum(np.sum(ab * ab, axis=1), 1e-18)
    px = x[:, None] - a[None, :, 0]
    py = y[:, None] - a[None, :, 1]
    t = np.clip((px * ab[None, :, 0] + py * ab[None, :, 1]) / length2[None, :], 0.0, 1.0)
    dx = px - t * ab[None, :, 0]
    dy = py - t * ab[None, :, 1]
    return np.sqrt(np.min(dx * dx + dy * dy, axis=1))


@dataclass(frozen=True, eq=False)
class LocalFence:
    """A fence in local ENU (m, z AMSL).

    Attributes
    ----------
    circles : tuple of (zone, x_m, y_m, radius_m)
    polygons : tuple of (zone, ndarray (k, 2))
    ceiling_m : float or None
        Highest allowed altitude, m AMSL.
    """

    circles: tuple[tuple[FenceZone, float, float, float], ...] = ()
    polygons: tuple[tuple[FenceZone, np.ndarray], ...] = ()
    ceiling_m: float | None = None

    @classmethod
    def from_fence(cls, fence: Fence, frame: LocalFrame) -> LocalFence:
        circles = []
        for c in fence.circles:
            p = frame.to_enu(GeoPoint(c.center_deg[0], c.center_deg[1], 0.0))
            circles.append((c.zone, float(p[0]), float(p[1]), float(c.radius_m)))
        polygons = []
        for poly in fence.polygons:
            lat = np.array([v[0] for v in poly.vertices_deg])
            lon = np.array([v[1] for v in poly.vertices_deg])
            x, y, _ = frame.geodetic_to_enu(lat, lon, np.zeros_like(lat))
            verts = np.column_stack([x, y])
            verts.setflags(write=False)
            polygons.append((poly.zone, verts))
        return cls(tuple(circles), tuple(polygons), fence.ceiling_m)

    @property
    def is_empty(self) -> bool:
        return not self.circles and not self.polygons and self.ceiling_m is None

    def inside(self, points_m: np.ndarray) -> np.ndarray:
        """Whether each ENU point (n, 3) keeps the fence (inside every inclusion zone,
        outside every exclusion zone, not above the ceiling)."""
        p = np.atleast_2d(np.asarray(points_m, float))
        ok = np.all(np.isfinite(p), axis=1)
        for zone, cx, cy, r in self.circles:
            within = np.hypot(p[:, 0] - cx, p[:, 1] - cy) <= r
            ok &= within if zone is FenceZone.INCLUSION else ~within
        for zone, verts in self.polygons:
            within = point_in_polygon(p[:, 0], p[:, 1], verts)
            ok &= within if zone is FenceZone.INCLUSION else ~within
        if self.ceiling_m is not None:
            ok &= p[:, 2] <= self.ceiling_m
        return ok

    def margin_m(self, points_m: np.ndarray) -> np.ndarray:
        """How far each ENU point (n, 3) keeps from breaching (m): the least, over the zones
        and the ceiling, of its distance to the boundary on the allowed side; negative
        outside the fence; +inf with no zone and no ceiling. Shape (n,)."""
        p = np.atleast_2d(np.asarray(points_m, float))
        margin = np.full(len(p), np.inf)
        for zone, cx, cy, r in self.circles:
            d = np.hypot(p[:, 0] - cx, p[:, 1] - cy) - r  # > 0 outside the circle
            margin = np.minimum(margin, -d if zone is FenceZone.INCLUSION else d)
        for zone, verts in self.polygons:
            d = _distance_to_boundary(p[:, 0], p[:, 1], verts)
            within = point_in_polygon(p[:, 0], p[:, 1], verts)
            keeps = within if zone is FenceZone.INCLUSION else ~within
            margin = np.minimum(margin, np.where(keeps, d, -d))
        if self.ceiling_m is not None:
            margin = np.minimum(margin, self.ceiling_m - p[:, 2])
        return np.where(np.all(np.isfinite(p), axis=1), margin, -np.inf)

    def breach(self, position_m: np.ndarray) -> str | None:
        """Why ``position_m`` (ENU, m) breaches the fence, None when it keeps it."""
        x, y, z = (float(c) for c in position_m)
        for k, (zone, cx, cy, r) in enumerate(self.circles):
            d = float(np.hypot(x - cx, y - cy))
            if zone is FenceZone.INCLUSION and d > r:
                return f"outside inclusion circle {k} ({d - r:.1f} m)"
            if zone is FenceZone.EXCLUSION and d <= r:
                return f"inside exclusion circle {k}"
        for k, (zone, verts) in enumerate(self.polygons):
            within = bool(point_in_polygon(np.array([x]), np.array([y]), verts)[0])
            if zone is FenceZone.INCLUSION and not within:
                return f"outside inclusion polygon {k}"
            if zone is FenceZone.EXCLUSION and within:
                return f"inside exclusion polygon {k}"
        if self.ceiling_m is not None and z > self.ceiling_m:
            return f"above the ceiling {self.ceiling_m:.1f} m ({z - self.ceiling_m:.1f} m)"
        return None

    def to_payload(self) -> dict:
        """The ``/mission/fence`` message body (ENU m, z AMSL)."""
        return {
            "circles": [{"zone": z.value, "x": x, "y": y, "radius_m": r}
                        for z, x, y, r in self.circles],
            "polygons": [{"zone": z.value, "vertices": [float(v) for v in verts.ravel()]}
                         for z, verts in self.polygons],
            "ceiling_m": self.ceiling_m,
        }

    @classmethod
    def from_payload(cls, payload: dict) -> LocalFence:
        """Back from :meth:`to_payload` (what ``qpsfly check`` reads from a log)."""
        circles = tuple((FenceZone(c["zone"]), float(c["x"]), float(c["y"]),
                         float(c["radius_m"])) for c in payload.get("circles", ()))
        polygons = tuple((FenceZone(p["zone"]),
                          np.asarray(p["vertices"], float).reshape(-1, 2))
                         for p in payload.get("polygons", ()))
        ceiling = payload.get("ceiling_m")
        return cls(circles, polygons, None if ceiling is None else float(ceiling))
