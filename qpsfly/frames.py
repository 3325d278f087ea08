"""Coordinate frames: the only place with WGS84 <-> UTM <-> local ENU <-> MAVLink NED.

Frames (the DESIGN.md contract)
-------------------------------
* **Geodetic**: WGS84 latitude/longitude in degrees, altitude in metres above mean sea
  level (AMSL).
* **Local ENU** (the paper's frame, used everywhere inside qpsfly): metres,
  ``x = E - E0``, ``y = N - N0`` with (E0, N0) the UTM coordinates of the mission origin in
  the UTM zone of the origin's longitude and hemisphere, and ``z`` = altitude AMSL. Note z
  is *not* offset by the origin altitude.
* **MAVLink LOCAL_NED**: ``x = north = y_enu``, ``y = east = x_enu``,
  ``z = -(z_enu - origin_alt)``.
* **MAVLink GLOBAL_INT**: latitude/longitude as int32 degrees * 1e7.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from pyproj import CRS, Transformer

from qpsfly.errors import QpsflyError

__all__ = [
    "GeoPoint",
    "LocalFrame",
    "deg_to_e7",
    "e7_to_deg",
    "enu_to_ned",
    "ned_to_enu",
    "quantise_enu_for_wire",
    "utm_epsg_for",
]


@dataclass(frozen=True)
class GeoPoint:
    """A WGS84 position: ``lat_deg``, ``lon_deg`` in degrees, ``alt_m`` in metres AMSL."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        if not (-90.0 <= self.lat_deg <= 90.0) or not np.isfinite(self.lat_deg):
            raise QpsflyError(f"latitude {self.lat_deg!r} outside [-90, 90] degrees")
        if not (-180.0 <= self.lon_deg <= 180.0) or not np.isfinite(self.lon_deg):
            raise QpsflyError(f"longitude {self.lon_deg!r} outside [-180, 180] degrees")
        if not np.isfinite(self.alt_m):
            raise QpsflyError(f"altitude {self.alt_m!r} is not finite")

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.lat_deg, self.lon_deg, self.alt_m)


def utm_epsg_for(lat_deg: float, lon_deg: float) -> int:
    """EPSG code of the WGS84 UTM zone containing (lat, lon): 326zz north, 327zz south."""
    zone = int(np.floor((lon_deg + 180.0) / 6.0)) % 60 + 1
    return (32600 if lat_deg >= 0.0 else 32700) + zone


@dataclass(frozen=True)
class LocalFrame:
    """The local ENU frame anchored at a geodetic origin.

    Parameters
    ----------
    origin : GeoPoint
        Origin of the frame. Its UTM easting/northing become (0, 0); its altitude is the
        zero of MAVLink LOCAL_NED's z axis (ENU z stays AMSL).
    utm_epsg : int, optional
        Override the UTM zone (default: the zone of the origin's longitude).
    """

    origin: GeoPoint
    utm_epsg: int = field(default=0)

    def __post_init__(self) -> None:
        if self.utm_epsg == 0:
            object.__setattr__(
                self, "utm_epsg", utm_epsg_for(self.origin.lat_deg, self.origin.lon_deg)
            )

    @cached_property
    def crs(self) -> CRS:
        """The projected CRS of the frame (WGS84 / UTM zone)."""
        return CRS.from_epsg(self.utm_epsg)

    @cached_property
    def _to_utm(self) -> Transformer:
        return Transformer.from_crs("EPSG:4326", self.crs, always_xy=True)

    @cached_property
    def _from_utm(self) -> Transformer:
        return Transformer.from_crs(self.crs, "EPSG:4326", always_xy=True)

    @cached_property
    def origin_utm(self) -> tuple[float, float]:
        """(easting, northing) of the origin in metres."""
        e, n = self._to_utm.transform(self.origin.lon_deg, self.origin.lat_deg)
        return float(e), float(n)

    # -- geodetic <-> ENU ---------------------------------------------------------------
    def geodetic_to_enu(self, lat_deg, lon_deg, alt_m):
        """WGS84 degrees and metres AMSL -> local ENU metres.

        Accepts scalars or equal-shaped arrays; returns ``(x, y, z)`` of that shape.
        """
        e, n = self._to_utm.transform(np.asarray(lon_deg, float), np.asarray(lat_deg, float))
        e0, n0 = self.origin_utm
        return np.asarray(e) - e0, np.asarray(n) - n0, np.asarray(alt_m, dtype=float)

    def enu_to_geodetic(self, x, y, z):
        """Local ENU metres -> ``(lat_deg, lon_deg, alt_m AMSL)``."""
        e0, n0 = self.origin_utm
        lon, lat = self._from_utm.transform(np.asarray(x, float) + e0, np.asarray(y, float) + n0)
        return np.asarray(lat), np.asarray(lon), np.asarray(z, dtype=float)

    def to_enu(self, point: GeoPoint) -> np.ndarray:
        """One GeoPoint -> ENU position, shape (3,), metres."""
        x, y, z = self.geodetic_to_enu(point.lat_deg, point.lon_deg, point.alt_m)
        return np.array([float(x), float(y), float(z)])

    def to_geo(self, enu) -> GeoPoint:
        """One ENU position (3,) -> GeoPoint."""
        lat, lon, alt = self.enu_to_geodetic(enu[0], enu[1], enu[2])
        return GeoPoint(float(lat), float(lon), float(alt))

    # -- ENU <-> MAVLink LOCAL_NED ------------------------------------------------------
    def enu_to_local_ned(self, enu) -> np.ndarray:
        """ENU position (..., 3) -> MAVLink LOCAL_NED (..., 3), z relative to origin alt."""
        return enu_to_ned(enu, self.origin.alt_m)

    def local_ned_to_enu(self, ned) -> np.ndarray:
        """MAVLink LOCAL_NED (..., 3) -> ENU position (..., 3), z AMSL."""
        return ned_to_enu(ned, self.origin.alt_m)


def enu_to_ned(enu, z_ref: float = 0.0) -> np.ndarray:
    """Position or vector ENU -> NED: (x, y, z) -> (y, x, -(z - z_ref)).

    Use ``z_ref = 0`` for velocities and accelerations.
    """
    v = np.asarray(enu, dtype=float)
    if v.shape == (3,):  # one vector (telemetry, several per message burst): no stack
        return np.array([v[1], v[0], -(v[2] - z_ref)])
    return np.stack([v[..., 1], v[..., 0], -(v[..., 2] - z_ref)], axis=-1)


def ned_to_enu(ned, z_ref: float = 0.0) -> np.ndarray:
    """Position or vector NED -> ENU: (n, e, d) -> (e, n, z_ref - d)."""
    v = np.asarray(ned, dtype=float)
    return np.stack([v[..., 1], v[..., 0], z_ref - v[..., 2]], axis=-1)


def deg_to_e7(deg) -> np.ndarray | int:
    """Degrees -> MAVLink int32 degrees*1e7 (rounded to nearest)."""
    if np.ndim(deg) == 0:  # Python's round() rounds half to even, as np.rint does
        return round(float(deg) * 1e7)
    return np.rint(np.asarray(deg, dtype=float) * 1e7).astype(np.int64)


def e7_to_deg(e7) -> np.ndarray | float:
    """MAVLink int32 degrees*1e7 -> degrees."""
    a = np.asarray(e7, dtype=np.int64) / 1e7
    return float(a) if a.ndim == 0 else a


def quantise_enu_for_wire(frame: LocalFrame, enu) -> np.ndarray:
    """Move ENU points (..., 3) to where they land after a MAVLink GLOBAL_INT round trip.

    Latitude and longitude become int32 degrees * 1e7 (about 1 cm) and the altitude a
    float32, as in MISSION_ITEM_INT; the result is converted back to ENU. Planning on these
    points means the vehicle flies exactly the geometry whose timing was tested.
    """
    p = np.asarray(enu, dtype=float)
    lat, lon, alt = frame.enu_to_geodetic(p[..., 0], p[..., 1], p[..., 2])
    lat_q = np.asarray(deg_to_e7(lat)) / 1e7
    lon_q = np.asarray(deg_to_e7(lon)) / 1e7
    alt_q = np.asarray(alt, dtype=np.float32).astype(float)
    x, y, z = frame.geodetic_to_enu(lat_q, lon_q, alt_q)
    return np.stack([x, y, z], axis=-1)
