"""Geofence and rally points as data, and as MAVLink fence / rally mission items.

Value types (frozen, validated on construction):

* :class:`FencePolygon` -- an inclusion or exclusion polygon (WGS84 vertices);
* :class:`FenceCircle` -- an inclusion or exclusion circle (centre, radius in metres);
* :class:`Fence` -- polygons, circles, an optional ceiling (metres AMSL) and an optional
  breach return point;
* :class:`RallyPoint` -- a safe landing / loiter point, altitude relative to home.

Wire layout (MAVLink mission protocol, https://mavlink.io/en/services/geofence.html and
rally.html), as QGroundControl and MAVSDK write it:

* MAV_MISSION_TYPE_FENCE: each polygon vertex is one ``MAV_CMD_NAV_FENCE_POLYGON_VERTEX_
  INCLUSION`` / ``_EXCLUSION`` item, param1 = the polygon's vertex count, consecutive
  items of one polygon; each circle one ``MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION`` /
  ``_EXCLUSION`` item, param1 = radius (m); the breach return point one
  ``MAV_CMD_NAV_FENCE_RETURN_POINT`` (altitude relative to home). Frame GLOBAL_INT.
* MAV_MISSION_TYPE_RALLY: one ``MAV_CMD_NAV_RALLY_POINT`` per point, frame
  GLOBAL_RELATIVE_ALT_INT (QGC and ArduPilot keep rally altitudes relative to home).

The fence ceiling has no fence item (ArduPilot keeps it in the ``FENCE_ALT_MAX``
parameter), so :func:`fence_to_items` refuses a fence with a ceiling instead of dropping it.
Unlike a mission, fence and rally lists have no home item: seq starts at 0.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from enum import Enum

from qpsfly.frames import deg_to_e7
from qpsfly.protocol.enums import mavlink
from qpsfly.protocol.mission_items import (
    ABSOLUTE_ALT_FRAMES,
    GLOBAL_FRAMES,
    RELATIVE_ALT_FRAMES,
    MissionCodecError,
    MissionItem,
)

__all__ = [
    "MAV_MISSION_TYPE_FENCE",
    "MAV_MISSION_TYPE_MISSION",
    "MAV_MISSION_TYPE_RALLY",
    "Fence",
    "FenceCircle",
    "FenceError",
    "FencePolygon",
    "FenceZone",
    "RallyPoint",
    "fence_to_items",
    "items_to_fence",
    "items_to_rally",
    "rally_to_items",
]

MAV_MISSION_TYPE_MISSION = mavlink.MAV_MISSION_TYPE_MISSION
MAV_MISSION_TYPE_FENCE = mavlink.MAV_MISSION_TYPE_FENCE
MAV_MISSION_TYPE_RALLY = mavlink.MAV_MISSION_TYPE_RALLY

_VERTEX_INCLUSION = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
_VERTEX_EXCLUSION = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
_CIRCLE_INCLUSION = mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
_CIRCLE_EXCLUSION = mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION
_RETURN_POINT = mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT
_RALLY_POINT = mavlink.MAV_CMD_NAV_RALLY_POINT


class FenceError(MissionCodecError):
    """A fence or rally point is invalid or cannot travel (one line, names the problem)."""


class FenceZone(Enum):
    """Whether the vehicle must stay inside (inclusion) or outside (exclusion) a zone."""

    INCLUSION = "inclusion"
    EXCLUSION = "exclusion"


def _check_latlon(lat: float, lon: float, what: str) -> tuple[float, float]:
    try:
        lat, lon = float(lat), float(lon)
    except (TypeError, ValueError):
        raise FenceError(f"{what}: latitude/longitude must be numbers") from None
    if not (math.isfinite(lat) and math.isfinite(lon)) or abs(lat) > 90 or abs(lon) > 180:
        raise FenceError(f"{what}: latitude/longitude ({lat}, {lon}) missing or out of range")
    return lat, lon


@dataclass(frozen=True)
class FencePolygon:
    """A fence polygon.

    Attributes
    ----------
    vertices_deg : tuple of (lat_deg, lon_deg)
        At least 3 vertices, WGS84 degrees, in order (the polygon closes itself).
    zone : FenceZone
    """

    vertices_deg: tuple[tuple[float, float], ...]
    zone: FenceZone

    def __post_init__(self) -> None:
        if not isinstance(self.zone, FenceZone):
            raise FenceError(f"fence polygon: zone must be a FenceZone, got {self.zone!r}")
        verts = []
        for v in self.vertices_deg:
            if len(v) != 2:
                raise FenceError(f"fence polygon vertex {v!r}: must be [lat, lon]")
            verts.append(_check_latlon(*v, "fence polygon vertex"))
        if len(verts) < 3:
            raise FenceError(f"fence polygon: needs at least 3 vertices, got {len(verts)}")
        object.__setattr__(self, "vertices_deg", tuple(verts))


@dataclass(frozen=True)
class FenceCircle:
    """A fence circle: centre (lat_deg, lon_deg) and radius in metres (> 0)."""

    center_deg: tuple[float, float]
    radius_m: float
    zone: FenceZone

    def __post_init__(self) -> None:
        if not isinstance(self.zone, FenceZone):
            raise FenceError(f"fence circle: zone must be a FenceZone, got {self.zone!r}")
        if len(self.center_deg) != 2:
            raise FenceError(f"fence circle centre {self.center_deg!r}: must be [lat, lon]")
        object.__setattr__(self, "center_deg", _check_latlon(*self.center_deg,
                                                             "fence circle centre"))
        r = float(self.radius_m)
        if not (math.isfinite(r) and r > 0):
            raise FenceError(f"fence circle: radius must be > 0 m, got {self.radius_m!r}")
        object.__setattr__(self, "radius_m", r)


@dataclass(frozen=True)
class RallyPoint:
    """A rally point: WGS84 degrees and the altitude above home, metres."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        lat, lon = _check_latlon(self.lat_deg, self.lon_deg, "rally point")
        alt = float(self.alt_m)
        if not math.isfinite(alt):
            raise FenceError(f"rally point: altitude must be finite, got {self.alt_m!r}")
        object.__setattr__(self, "lat_deg", lat)
        object.__setattr__(self, "lon_deg", lon)
        object.__setattr__(self, "alt_m", alt)


@dataclass(frozen=True)
class Fence:
    """A geofence.

    Attributes
    ----------
    polygons : tuple of FencePolygon
    circles : tuple of FenceCircle
    ceiling_m : float or None
        Altitude the vehicle must stay below, metres AMSL (None: no ceiling).
    breach_return : RallyPoint or None
        Where the vehicle goes on a breach (altitude above home), None for none.

    The vehicle must be inside every inclusion zone and outside every exclusion zone (as
    ArduPilot's polygon fence checks it; with several inclusion zones, the strictest reading).
    """

    polygons: tuple[FencePolygon, ...] = ()
    circles: tuple[FenceCircle, ...] = ()
    ceiling_m: float | None = None
    breach_return: RallyPoint | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "polygons", tuple(self.polygons))
        object.__setattr__(self, "circles", tuple(self.circles))
        for p in self.polygons:
            if not isinstance(p, FencePolygon):
                raise FenceError(f"fence: {type(p).__name__} is not a FencePolygon")
        for c in self.circles:
            if not isinstance(c, FenceCircle):
                raise FenceError(f"fence: {type(c).__name__} is not a FenceCircle")
        if self.ceiling_m is not None:
            c = float(self.ceiling_m)
            if not math.isfinite(c):
                raise FenceError(f"fence: ceiling must be finite, got {self.ceiling_m!r}")
            object.__setattr__(self, "ceiling_m", c)
        if self.breach_return is not None and not isinstance(self.breach_return, RallyPoint):
            raise FenceError("fence: breach_return must be a RallyPoint")

    @property
    def has_zones(self) -> bool:
        """True when there is at least one polygon or circle."""
        return bool(self.polygons or self.circles)

    @property
    def is_empty(self) -> bool:
        """No zone, no ceiling, no return point."""
        return not self.has_zones and self.ceiling_m is None and self.breach_return is None


# -- encoding -----------------------------------------------------------------------------


def _item(seq: int, frame: int, command: int, param1: float, lat: float, lon: float,
          z: float, mission_type: int) -> MissionItem:
    return MissionItem(seq, frame, command, 0, 0, param1, 0.0, 0.0, 0.0,
                       int(deg_to_e7(lat)), int(deg_to_e7(lon)), z, mission_type)


def fence_to_items(fence: Fence) -> list[MissionItem]:
    """The MAV_MISSION_TYPE_FENCE items of a fence (polygons, then circles, then return).

    Raises
    ------
    FenceError
        The fence has a ceiling (no fence item carries one).
    """
    if not isinstance(fence, Fence):
        raise FenceError(f"expected a Fence, got {type(fence).__name__}")
    if fence.ceiling_m is not None:
        raise FenceError(
            f"the fence ceiling ({fence.ceiling_m:g} m AMSL) cannot travel as fence items "
            "(ArduPilot keeps it in the FENCE_ALT_MAX parameter)")
    items: list[MissionItem] = []
    frame = mavlink.MAV_FRAME_GLOBAL_INT
    for poly in fence.polygons:
        cmd = _VERTEX_INCLUSION if poly.zone is FenceZone.INCLUSION else _VERTEX_EXCLUSION
        n = len(poly.vertices_deg)
        for lat, lon in poly.vertices_deg:
            items.append(_item(len(items), frame, cmd, n, lat, lon, 0.0, MAV_MISSION_TYPE_FENCE))
    for circle in fence.circles:
        cmd = _CIRCLE_INCLUSION if circle.zone is FenceZone.INCLUSION else _CIRCLE_EXCLUSION
        lat, lon = circle.center_deg
        items.append(_item(len(items), frame, cmd, circle.radius_m, lat, lon, 0.0,
                           MAV_MISSION_TYPE_FENCE))
    if fence.breach_return is not None:
        b = fence.breach_return
        items.append(_item(len(items), mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, _RETURN_POINT,
                           0.0, b.lat_deg, b.lon_deg, b.alt_m, MAV_MISSION_TYPE_FENCE))
    return items


def rally_to_items(points: Iterable[RallyPoint]) -> list[MissionItem]:
    """The MAV_MISSION_TYPE_RALLY items of rally points (altitude relative to home)."""
    items = []
    for p in points:
        if not isinstance(p, RallyPoint):
            raise FenceError(f"expected a RallyPoint, got {type(p).__name__}")
        items.append(_item(len(items), mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, _RALLY_POINT,
                           0.0, p.lat_deg, p.lon_deg, p.alt_m, MAV_MISSION_TYPE_RALLY))
    return items


# -- decoding -----------------------------------------------------------------------------


def _relative_alt(item: MissionItem, home_alt_m: float | None, what: str) -> float:
    if item.frame in RELATIVE_ALT_FRAMES:
        return item.z
    if item.frame in ABSOLUTE_ALT_FRAMES:
        if home_alt_m is None:
            raise FenceError(f"{what} {item.seq}: altitude is AMSL (frame {item.frame}) and "
                             "home is unknown")
        return item.z - float(home_alt_m)
    raise FenceError(f"{what} {item.seq}: frame {item.frame} unsupported "
                     "(need GLOBAL or GLOBAL_RELATIVE_ALT)")


def _sorted(items: Sequence[MissionItem], mission_type: int, what: str) -> list[MissionItem]:
    out = sorted(items, key=lambda it: it.seq)
    for i, it in enumerate(out):
        if it.seq != i:
            raise FenceError(f"{what}: item {i} has seq {it.seq} (expected {i})")
        if it.mission_type != mission_type:
            raise FenceError(f"{what} item {it.seq}: mission_type {it.mission_type} "
                             f"(expected {mission_type})")
    return out


def items_to_fence(items: Sequence[MissionItem], *, home_alt_m: float | None = None) -> Fence:
    """Decode MAV_MISSION_TYPE_FENCE items into a :class:`Fence` (no ceiling).

    Raises
    ------
    FenceError
        An item that is no fence command, a polygon whose vertex count does not match its
        run of vertices, a frame without latitude/longitude.
    """
    polygons: list[FencePolygon] = []
    circles: list[FenceCircle] = []
    breach: RallyPoint | None = None
    seq_sorted = _sorted(items, MAV_MISSION_TYPE_FENCE, "fence")
    k = 0
    while k < len(seq_sorted):
        it = seq_sorted[k]
        where = f"fence item {it.seq}"
        if it.frame not in GLOBAL_FRAMES:
            raise FenceError(f"{where}: frame {it.frame} has no latitude/longitude")
        if it.command in (_VERTEX_INCLUSION, _VERTEX_EXCLUSION):
            n = it.param1
            if not (math.isfinite(n) and n >= 3 and n == int(n)):
                raise FenceError(f"{where}: polygon vertex count (param1) {n!r} must be an "
                                 "integer >= 3")
            run = seq_sorted[k:k + int(n)]
            if len(run) < n or any(r.command != it.command or r.param1 != n for r in run):
                raise FenceError(f"{where}: polygon of {int(n)} vertices is not {int(n)} "
                                 "consecutive vertex items")
            zone = FenceZone.INCLUSION if it.command == _VERTEX_INCLUSION else \
                FenceZone.EXCLUSION
            polygons.append(FencePolygon(tuple((r.lat_deg, r.lon_deg) for r in run), zone))
            k += int(n)
            continue
        if it.command in (_CIRCLE_INCLUSION, _CIRCLE_EXCLUSION):
            zone = FenceZone.INCLUSION if it.command == _CIRCLE_INCLUSION else \
                FenceZone.EXCLUSION
            try:
                circles.append(FenceCircle((it.lat_deg, it.lon_deg), it.param1, zone))
            except FenceError as exc:
                raise FenceError(f"{where}: {exc}") from None
        elif it.command == _RETURN_POINT:
            if breach is not None:
                raise FenceError(f"{where}: a second breach return point")
            breach = RallyPoint(it.lat_deg, it.lon_deg,
                                _relative_alt(it, home_alt_m, "fence item"))
        else:
            raise FenceError(f"{where}: command {it.command} is no fence item")
        k += 1
    return Fence(tuple(polygons), tuple(circles), None, breach)


def items_to_rally(items: Sequence[MissionItem], *,
                   home_alt_m: float | None = None) -> tuple[RallyPoint, ...]:
    """Decode MAV_MISSION_TYPE_RALLY items (AMSL altitudes need ``home_alt_m``)."""
    points = []
    for it in _sorted(items, MAV_MISSION_TYPE_RALLY, "rally"):
        if it.command != _RALLY_POINT:
            raise FenceError(f"rally item {it.seq}: command {it.command} is no rally point")
        if it.frame not in GLOBAL_FRAMES:
            raise FenceError(f"rally item {it.seq}: frame {it.frame} has no latitude/longitude")
        points.append(RallyPoint(it.lat_deg, it.lon_deg,
                                 _relative_alt(it, home_alt_m, "rally item")))
    return tuple(points)
