"""Mission items on the wire: Plan <-> MAVLink mission items <-> timed route.

Pure functions and frozen value types, no sockets, shared by both ends of the link: the
ground side (:mod:`qpsfly.mavlink`) uploads what
:func:`plan_to_items` makes; the SITL vehicle turns what it received back into a timed route
with :func:`decode_route`.

Timed waypoints on the wire (DESIGN.md, MAVLink contract)
---------------------------------------------------------
Item 0 is home (the plan's first waypoint, ArduPilot convention, always in the absolute
frame MAV_FRAME_GLOBAL_INT). Item 1 is ``MAV_CMD_NAV_TAKEOFF`` at home's latitude/longitude
and the altitude of the plan's first waypoint (in the NAV items' frame): ArduCopter refuses
AUTO from the ground without one ("Missing Takeoff Cmd"). The plan's first waypoint is where
its first leg starts, so the takeoff climbs vertically to it (no climb when the vehicle
stands there, as the SITL's start pad puts it in hover at home) and the certified timing of
the legs starts where the takeoff ends: the takeoff item carries no speed item, it is timed
by the vehicle. Each leg n (waypoint n -> n+1) then becomes two items:

1. ``MAV_CMD_DO_CHANGE_SPEED`` (frame MAV_FRAME_MISSION): param1 = 1 (ground speed),
   param2 = L_n / T_n, param3 = -1 (throttle unchanged);
2. ``MAV_CMD_NAV_WAYPOINT``: param1 = hold time, param2 = acceptance radius, lat/lon as
   int32 deg*1e7, altitude float32 (AMSL, or relative to home with ``relative_alt``).

L_n is measured between the *quantised* coordinates of the previous NAV item and this one
(:func:`quantised_leg_lengths_m`, local ENU of :mod:`qpsfly.frames`), so the receiver
recomputes the same L_n and recovers ``T_n = L_n / speed`` to far better than 1 ms (the only
loss is float32 rounding of the speed, relative 6e-8).

A speed item applies to the next NAV item only: a NAV item not directly preceded (since the
previous NAV item) by a speed item has no recovered duration (``None``) and gets the
vehicle's default timing.

Other items (ArduCopter's ModeAuto)
-----------------------------------
``MAV_CMD_NAV_LOITER_TIME`` holds param1 seconds at its place. ``MAV_CMD_NAV_LAND`` and
``MAV_CMD_NAV_RETURN_TO_LAUNCH`` end the route (:class:`RouteEnd`): a LAND item's place is
flown to at the previous NAV item's altitude (ArduCopter does not use its altitude), then
the vehicle lands; later items are checked, not flown. ``MAV_CMD_DO_SET_ROI`` /
``_DO_SET_ROI_LOCATION`` / ``_DO_SET_ROI_NONE`` set or cancel the region of interest for
the legs from the next NAV item on (:attr:`MissionRoute.roi_geo`).

Full stops and non-stop legs
----------------------------
``MAV_CMD_NAV_WAYPOINT`` is a full stop: the sigma_3 leg, at rest at the waypoint.
``MAV_CMD_NAV_SPLINE_WAYPOINT`` (82) is a non-stop leg: a run of consecutive spline
waypoints (the NAV point before the first of them included, home for the first leg) is one
minimum-snap chain (:func:`qpsfly.dynamics.min_snap.min_snap_trajectory`, at rest at its
first and last point) through the decoded waypoints with the recovered durations. A
non-stop plan's durations are whole milliseconds, so a spline leg whose ``L / speed`` is not
one (to ``_WHOLE_MS_TOLERANCE_S``) was edited after planning: it decodes with no duration.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Any

import numpy as np

from qpsfly.errors import LinkError, QpsflyError
from qpsfly.frames import GeoPoint, LocalFrame, deg_to_e7
from qpsfly.plan import Plan, TrajectoryKind
from qpsfly.protocol.enums import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_DO_SET_ROI,
    MAV_CMD_DO_SET_ROI_LOCATION,
    MAV_CMD_DO_SET_ROI_NONE,
    MAV_CMD_NAV_LAND,
    MAV_CMD_NAV_LOITER_TIME,
    MAV_CMD_NAV_LOITER_TURNS,
    MAV_CMD_NAV_LOITER_UNLIM,
    MAV_CMD_NAV_RETURN_TO_LAUNCH,
    MAV_CMD_NAV_SPLINE_WAYPOINT,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_NAV_WAYPOINT,
    MAV_FRAME_GLOBAL,
    MAV_FRAME_GLOBAL_INT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    MAV_FRAME_GLOBAL_TERRAIN_ALT,
    MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
    MAV_FRAME_MISSION,
)

__all__ = [
    "ABSOLUTE_ALT_FRAMES",
    "GLOBAL_FRAMES",
    "RELATIVE_ALT_FRAMES",
    "ROUTE_NAV_COMMANDS",
    "MissionCodecError",
    "MissionItem",
    "MissionRoute",
    "RouteEnd",
    "RouteEndAction",
    "decode_route",
    "plan_to_items",
    "quantised_leg_lengths_m",
]


#: Frames whose x/y are latitude/longitude.
GLOBAL_FRAMES = frozenset(
    {
        MAV_FRAME_GLOBAL,
        MAV_FRAME_GLOBAL_RELATIVE_ALT,
        MAV_FRAME_GLOBAL_INT,
        MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        MAV_FRAME_GLOBAL_TERRAIN_ALT,
        MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
    }
)
ABSOLUTE_ALT_FRAMES = frozenset({MAV_FRAME_GLOBAL, MAV_FRAME_GLOBAL_INT})
RELATIVE_ALT_FRAMES = frozenset({MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
_TERRAIN_ALT_FRAMES = frozenset({MAV_FRAME_GLOBAL_TERRAIN_ALT, MAV_FRAME_GLOBAL_TERRAIN_ALT_INT})

#: NAV commands the route follows as positions (lat/lon/alt in x/y/z).
ROUTE_NAV_COMMANDS = frozenset(
    {
        MAV_CMD_NAV_WAYPOINT,
        MAV_CMD_NAV_SPLINE_WAYPOINT,
        MAV_CMD_NAV_LOITER_UNLIM,
        MAV_CMD_NAV_LOITER_TURNS,
        MAV_CMD_NAV_LOITER_TIME,
        MAV_CMD_NAV_LAND,
        MAV_CMD_NAV_TAKEOFF,
    }
)

#: DO commands that set or cancel the region of interest (yaw toward a place).
_ROI_COMMANDS = frozenset({MAV_CMD_DO_SET_ROI, MAV_CMD_DO_SET_ROI_LOCATION,
                           MAV_CMD_DO_SET_ROI_NONE})
_NO_ROI = (math.nan, math.nan, math.nan)

#: Waypoint-type commands that carry hold time in param1 and acceptance radius in param2.
_WAYPOINT_PARAM_COMMANDS = frozenset({MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_SPLINE_WAYPOINT})

_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1
#: A recovered spline-leg duration within this of a whole millisecond is that millisecond
#: (s); float32 speeds lose ~6e-8 relative, i.e. < 1e-5 s on legs shorter than 100 s.
_WHOLE_MS_TOLERANCE_S = 2e-5

#: A takeoff target this close to home's altitude (m, float32 wire rounding) climbs nothing.
_SAME_ALT_M = 1e-3


class MissionCodecError(LinkError):
    """A mission cannot be encoded, decoded, read or written (one line, names the problem)."""


def _f32(v: float) -> float:
    """Round to the nearest float32, as a Python float (the wire's precision)."""
    return float(np.float32(v))


@dataclass(frozen=True, eq=False)
class MissionItem:
    """One MAVLink mission item, quantised as on the wire.

    Attributes
    ----------
    seq : int
        Position in the mission (0 = home).
    frame, command, current, autocontinue : int
        MAV_FRAME, MAV_CMD, current flag, autocontinue flag.
    param1, param2, param3, param4 : float
        Command parameters, float32-rounded.
    x, y : int
        Latitude and longitude as int32 deg*1e7 for global frames; for other frames the
        integer param5/param6 (0 for DO commands).
    z : float
        Altitude in metres (float32-rounded): AMSL for MAV_FRAME_GLOBAL(_INT), relative to
        home for MAV_FRAME_GLOBAL_RELATIVE_ALT(_INT).
    mission_type : int
        MAV_MISSION_TYPE (0 = mission).
    """

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = 0

    def __post_init__(self) -> None:
        for name in ("seq", "frame", "command", "current", "autocontinue", "x", "y",
                     "mission_type"):
            object.__setattr__(self, name, int(getattr(self, name)))
        for name in ("param1", "param2", "param3", "param4", "z"):
            object.__setattr__(self, name, _f32(getattr(self, name)))
        if not (0 <= self.seq <= 0xFFFF):
            raise MissionCodecError(f"mission item seq {self.seq} outside 0..65535")
        # the wire's field widths (uint16 command, uint8 frame/current/autocontinue/type)
        if not (0 <= self.command <= 0xFFFF):
            raise MissionCodecError(f"mission item {self.seq}: command {self.command} "
                                    "outside 0..65535")
        for name in ("frame", "current", "autocontinue", "mission_type"):
            if not (0 <= getattr(self, name) <= 0xFF):
                raise MissionCodecError(f"mission item {self.seq}: {name} "
                                        f"{getattr(self, name)} outside 0..255")
        if not (_INT32_MIN <= self.x <= _INT32_MAX and _INT32_MIN <= self.y <= _INT32_MAX):
            raise MissionCodecError(f"mission item {self.seq}: x/y outside int32")

    # NaN params are common (QGC writes an unset yaw as null), and an item equals itself:
    # compare as the wire does, NaN equal to NaN
    def _key(self) -> tuple:
        return tuple("nan" if isinstance(v, float) and math.isnan(v) else v
                     for v in (self.seq, self.frame, self.command, self.current,
                               self.autocontinue, self.param1, self.param2, self.param3,
                               self.param4, self.x, self.y, self.z, self.mission_type))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MissionItem):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    # -- derived ------------------------------------------------------------------------
    @property
    def is_global(self) -> bool:
        """True when x/y hold latitude/longitude."""
        return self.frame in GLOBAL_FRAMES

    @property
    def lat_deg(self) -> float:
        return self.x / 1e7

    @property
    def lon_deg(self) -> float:
        return self.y / 1e7

    def with_seq(self, seq: int) -> MissionItem:
        return replace(self, seq=seq)

    # -- MAVLink messages -----------------------------------------------------------------
    @classmethod
    def from_message(cls, msg: Any) -> MissionItem:
        """Build from a pymavlink MISSION_ITEM_INT or (float) MISSION_ITEM message.

        Float MISSION_ITEM latitude/longitude (degrees, global frames) are rounded to the
        nearest 1e-7 degree. Raises :class:`MissionCodecError` on a message of another type
        or coordinates outside int32.
        """
        mtype = msg.get_type()
        mission_type = int(getattr(msg, "mission_type", 0) or 0)
        if mtype == "MISSION_ITEM_INT":
            x, y = int(msg.x), int(msg.y)
        elif mtype == "MISSION_ITEM":
            if not (math.isfinite(msg.x) and math.isfinite(msg.y)):
                raise MissionCodecError(f"MISSION_ITEM {msg.seq}: non-finite x/y")
            if int(msg.frame) in GLOBAL_FRAMES:
                x, y = int(deg_to_e7(msg.x)), int(deg_to_e7(msg.y))
            else:
                x, y = round(msg.x), round(msg.y)
        else:
            raise MissionCodecError(f"expected MISSION_ITEM_INT or MISSION_ITEM, got {mtype}")
        return cls(
            seq=msg.seq,
            frame=msg.frame,
            command=msg.command,
            current=msg.current,
            autocontinue=msg.autocontinue,
            param1=msg.param1,
            param2=msg.param2,
            param3=msg.param3,
            param4=msg.param4,
            x=x,
            y=y,
            z=msg.z,
            mission_type=mission_type,
        )

    def to_message(self, mav: Any, target_system: int, target_component: int) -> Any:
        """The MISSION_ITEM_INT message for this item (``mav`` is a pymavlink ``MAVLink``)."""
        return mav.mission_item_int_encode(
            target_system,
            target_component,
            self.seq,
            self.frame,
            self.command,
            self.current,
            self.autocontinue,
            self.param1,
            self.param2,
            self.param3,
            self.param4,
            self.x,
            self.y,
            self.z,
            self.mission_type,
        )


class RouteEndAction(str, Enum):
    """What ends a route that does not end in the air (ArduCopter's ``ModeAuto``)."""

    #: ``MAV_CMD_NAV_LAND``: descend and land where the route ends, then disarm.
    LAND = "land"
    #: ``MAV_CMD_NAV_RETURN_TO_LAUNCH``: RTL (climb, return home, land), then disarm.
    RTL = "rtl"


@dataclass(frozen=True)
class RouteEnd:
    """The LAND or RTL item that ends a route: the vehicle does it after the last waypoint,
    and the mission is complete once it has landed.

    Attributes
    ----------
    action : RouteEndAction
    seq : int
        The item's mission seq (MISSION_CURRENT while it is done, MISSION_ITEM_REACHED on
        touchdown).
    """

    action: RouteEndAction
    seq: int


@dataclass(frozen=True)
class MissionRoute:
    """The route a vehicle flies in AUTO, decoded from mission items.

    Attributes
    ----------
    seqs : tuple of int
        Mission seq of each NAV waypoint, in flying order (home, item 0, excluded).
    positions_geo : ndarray, shape (n, 3)
        lat_deg, lon_deg, alt_m AMSL of each NAV waypoint.
    leg_durations_s : tuple of (float or None)
        Per NAV waypoint, the recovered duration T of the leg arriving at it
        (``L / speed``, rounded to 1 ms; the previous NAV item of the first is home), or
        ``None`` where no speed item preceded it.
    hold_s : tuple of float
        Hold time at each waypoint, seconds.
    acceptance_radius_m : tuple of float
        Acceptance radius of each waypoint, metres (0 = vehicle default).
    home_geo : ndarray, shape (3,)
        Home (item 0) as lat_deg, lon_deg, alt_m AMSL, or NaNs when item 0 is missing.
    spline : tuple of bool
        Per NAV waypoint, True when the leg arriving at it is a non-stop (spline) leg
        (``MAV_CMD_NAV_SPLINE_WAYPOINT``); empty means none is.
    takeoff_seq : int or None
        Seq of a NAV_TAKEOFF that is the mission's first NAV item and ends where it starts
        (home's latitude/longitude and altitude, as :func:`plan_to_items` writes it): the
        vehicle already hovers there, so it is done at once and is not a waypoint; the
        route's first leg starts at home with its certified timing. A takeoff that climbs
        is a waypoint like any other NAV item (its leg gets the vehicle's default timing).
    end : RouteEnd or None
        The LAND or RTL item the route ends with (None: it ends holding in the air, at its
        last waypoint). Items after it are checked but not flown: the vehicle has landed.
    roi_geo : tuple of (tuple of 3 float or None)
        Per NAV waypoint, the region of interest a DO_SET_ROI / DO_SET_ROI_LOCATION item
        between the previous NAV item and it sets for its leg (lat_deg, lon_deg, alt_m
        AMSL, alt NaN when unknown); NaNs: cancelled (DO_SET_ROI_NONE, or a DO_SET_ROI at
        0, 0); None: unchanged. Empty means no ROI item.
    """

    seqs: tuple[int, ...]
    positions_geo: np.ndarray
    leg_durations_s: tuple[float | None, ...]
    hold_s: tuple[float, ...]
    acceptance_radius_m: tuple[float, ...]
    home_geo: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    spline: tuple[bool, ...] = ()
    takeoff_seq: int | None = None
    end: RouteEnd | None = None
    roi_geo: tuple = ()

    @property
    def n_waypoints(self) -> int:
        return len(self.seqs)

    @property
    def mission_seqs(self) -> tuple[int, ...]:
        """The seqs the vehicle reports reached, in order: the waypoints, then the RTL
        item that ends the route (a LAND item that names a place is its last waypoint)."""
        if self.end is not None and (not self.seqs or self.seqs[-1] != self.end.seq):
            return (*self.seqs, self.end.seq)
        return self.seqs

    def roi_in_effect(self, index: int) -> tuple[float, float, float] | None:
        """The region of interest while flying the leg into waypoint ``index``: the last
        ROI item at or before it (None: none, or cancelled)."""
        for i in range(min(index, len(self.roi_geo) - 1), -1, -1):
            roi = self.roi_geo[i]
            if roi is not None:
                return None if math.isnan(roi[0]) else roi
        return None

    def is_spline(self, index: int) -> bool:
        """Whether the leg into waypoint ``index`` is a non-stop (spline) leg."""
        return bool(self.spline[index]) if index < len(self.spline) else False

    def positions_enu(self, frame: LocalFrame) -> np.ndarray:
        """The waypoints in the local ENU frame ``frame``, shape (n, 3), metres."""
        g = self.positions_geo
        if len(g) == 0:
            return np.zeros((0, 3))
        x, y, z = frame.geodetic_to_enu(g[:, 0], g[:, 1], g[:, 2])
        return np.stack([x, y, z], axis=1)


# -- encoding ---------------------------------------------------------------------------


def quantised_leg_lengths_m(geo_e7: np.ndarray) -> np.ndarray:
    """Straight-line lengths between consecutive quantised points.

    Parameters
    ----------
    geo_e7 : ndarray, shape (n, 3)
        lat as deg*1e7 ints, lon as deg*1e7 ints, alt in metres AMSL (float32 values),
        exactly as on the wire.

    Returns
    -------
    ndarray, shape (n - 1,)
        3-D lengths in metres, measured in the local ENU (UTM) frame of :mod:`qpsfly.frames`
        anchored at the first point. Both ends of the link call this same function.
    """
    g = np.asarray(geo_e7, dtype=float)
    if g.shape[0] < 2:
        return np.zeros(0)
    lat = g[:, 0] / 1e7
    lon = g[:, 1] / 1e7
    frame = _frame_at(float(lat[0]), float(lon[0]))
    x, y, z = frame.geodetic_to_enu(lat, lon, g[:, 2])
    p = np.stack([x, y, z], axis=1)
    return np.linalg.norm(np.diff(p, axis=0), axis=1)


_FRAME_CACHE: dict[tuple[float, float], LocalFrame] = {}


def _frame_at(lat_deg: float, lon_deg: float) -> LocalFrame:
    key = (lat_deg, lon_deg)
    frame = _FRAME_CACHE.get(key)
    if frame is None:
        if len(_FRAME_CACHE) > 64:
            _FRAME_CACHE.clear()
        try:
            frame = LocalFrame(GeoPoint(lat_deg, lon_deg, 0.0))
        except QpsflyError as exc:  # GeoPoint range checks
            raise MissionCodecError(f"position ({lat_deg}, {lon_deg}) unusable: {exc}") from None
        _FRAME_CACHE[key] = frame
    return frame


def plan_to_items(
    plan: Plan,
    *,
    acceptance_radius_m: float = 0.35,
    hold_s: float = 0.0,
    relative_alt: bool = False,
) -> list[MissionItem]:
    """Encode a plan as mission items (home, then DO_CHANGE_SPEED + a NAV item per leg).

    A full-stop plan's NAV items are ``MAV_CMD_NAV_WAYPOINT``; a non-stop plan's are
    ``MAV_CMD_NAV_SPLINE_WAYPOINT`` (param1 hold 0, param2 acceptance radius) with the
    whole-millisecond durations, from which the vehicle rebuilds the certified curve.

    Parameters
    ----------
    plan : Plan
        Timed waypoints; waypoint 0 becomes home (item 0).
    acceptance_radius_m : float
        NAV_WAYPOINT param2, metres (the paper's delta by default).
    hold_s : float
        NAV_WAYPOINT param1, seconds (0: the sigma_3 full stop is the only pause).
    relative_alt : bool
        NAV waypoints in MAV_FRAME_GLOBAL_RELATIVE_ALT_INT (altitude relative to home)
        instead of MAV_FRAME_GLOBAL_INT (AMSL). Home stays absolute.

    Returns
    -------
    list of MissionItem, length 2 + 2 (N - 1)
        Home, NAV_TAKEOFF to the first waypoint's altitude above home, then a speed item and
        a NAV_WAYPOINT per leg.
    """
    if not isinstance(plan, Plan):
        raise MissionCodecError(f"expected a Plan, got {type(plan).__name__}")
    if not (math.isfinite(acceptance_radius_m) and acceptance_radius_m >= 0.0):
        raise MissionCodecError(f"acceptance radius {acceptance_radius_m!r} m must be >= 0")
    if not (math.isfinite(hold_s) and hold_s >= 0.0):
        raise MissionCodecError(f"hold time {hold_s!r} s must be >= 0")
    geo = plan.geodetic()
    lat_e7 = np.asarray(deg_to_e7(geo[:, 0]), dtype=np.int64)
    lon_e7 = np.asarray(deg_to_e7(geo[:, 1]), dtype=np.int64)
    alt_amsl = np.array([_f32(a) for a in geo[:, 2]])
    home_alt = alt_amsl[0]
    if relative_alt:
        wire_z = np.array([_f32(a - home_alt) for a in alt_amsl])
        wire_z[0] = home_alt
        # what the receiver reconstructs as AMSL from the relative wire value
        amsl_seen = np.concatenate([[home_alt], wire_z[1:] + home_alt])
    else:
        wire_z = alt_amsl
        amsl_seen = alt_amsl
    lengths = quantised_leg_lengths_m(np.stack([lat_e7, lon_e7, amsl_seen], axis=1))
    non_stop = plan.trajectory is TrajectoryKind.NON_STOP
    durations = plan.durations_ms() / 1000.0 if non_stop else plan.durations_s
    nav_command = MAV_CMD_NAV_SPLINE_WAYPOINT if non_stop else MAV_CMD_NAV_WAYPOINT
    # a hold inside a chain would stop the curve: non-stop waypoints never hold
    nav_hold = 0.0 if non_stop else hold_s
    nav_frame = MAV_FRAME_GLOBAL_RELATIVE_ALT_INT if relative_alt else MAV_FRAME_GLOBAL_INT

    # home is the one item flagged current, as MAVProxy and QGC write it (MAVSDK refuses a
    # mission without exactly one current item)
    items = [
        MissionItem(0, MAV_FRAME_GLOBAL_INT, MAV_CMD_NAV_WAYPOINT, 1, 1,
                    0.0, 0.0, 0.0, 0.0, int(lat_e7[0]), int(lon_e7[0]), float(home_alt)),
        # the takeoff ends where the first leg starts (the plan's waypoint 0, above home)
        MissionItem(1, nav_frame, MAV_CMD_NAV_TAKEOFF, 0, 1, 0.0, 0.0, 0.0, 0.0,
                    int(lat_e7[0]), int(lon_e7[0]), float(wire_z[0] if not relative_alt
                                                          else 0.0)),
    ]
    for n, (length, duration) in enumerate(zip(lengths, durations)):
        if not length > 1e-3:
            raise MissionCodecError(
                f"leg {n} (waypoint {n} -> {n + 1}) is {length:.4f} m long on the wire: "
                "its duration cannot travel as a speed"
            )
        speed = length / duration
        items.append(
            MissionItem(len(items), MAV_FRAME_MISSION, MAV_CMD_DO_CHANGE_SPEED, 0, 1,
                        1.0, speed, -1.0, 0.0, 0, 0, 0.0)
        )
        items.append(
            MissionItem(len(items), nav_frame, nav_command, 0, 1,
                        nav_hold, acceptance_radius_m, 0.0, 0.0,
                        int(lat_e7[n + 1]), int(lon_e7[n + 1]), float(wire_z[n + 1]))
        )
    return items


# -- decoding ---------------------------------------------------------------------------


def decode_route(
    items: Iterable[MissionItem],
    *,
    home_alt_m: float | None = None,
    default_speed_m_s: float | None = None,
    terrain_alt_m: Callable[[float, float], float] | None = None,
) -> MissionRoute:
    """Decode mission items into the timed route flown in AUTO.

    Parameters
    ----------
    items : iterable of MissionItem
        The mission, sorted by seq here; item 0 (home) is not part of the route but is the
        start of the first leg.
    home_alt_m : float, optional
        Home altitude AMSL used for relative-altitude frames. Default: item 0's altitude
        when item 0 is in an absolute frame, else 0.
    default_speed_m_s : float, optional
        When given, full-stop legs without a speed item get ``T = L / default_speed_m_s``
        instead of ``None`` (a spline leg never does: its duration is the planned one or
        none).
    terrain_alt_m : callable, optional
        ``terrain_alt_m(lat_deg, lon_deg)``: the terrain altitude (m AMSL; NaN where there is
        none) under a point, for terrain-relative frames (MAV_FRAME_GLOBAL_TERRAIN_ALT(_INT),
        altitude = terrain + z). Without it those frames are refused.

    Raises
    ------
    MissionCodecError
        A NAV item in a frame without lat/lon, terrain-relative altitude, or a non-finite
        coordinate.
    """
    seq_sorted = sorted(items, key=lambda it: it.seq)
    if default_speed_m_s is not None and not (
        math.isfinite(default_speed_m_s) and default_speed_m_s > 0
    ):
        raise MissionCodecError(f"default speed {default_speed_m_s!r} m/s must be > 0")
    home: MissionItem | None = seq_sorted[0] if seq_sorted and seq_sorted[0].seq == 0 else None
    if home_alt_m is None:
        home_alt_m = home.z if home is not None and home.frame in ABSOLUTE_ALT_FRAMES else 0.0

    def amsl(item: MissionItem) -> float:
        if item.frame in ABSOLUTE_ALT_FRAMES:
            return item.z
        if item.frame in RELATIVE_ALT_FRAMES:
            return item.z + float(home_alt_m)
        if item.frame in _TERRAIN_ALT_FRAMES and terrain_alt_m is not None:
            ground = float(terrain_alt_m(item.lat_deg, item.lon_deg))
            if not math.isfinite(ground):
                raise MissionCodecError(f"mission item {item.seq}: no terrain under "
                                        f"({item.lat_deg}, {item.lon_deg})")
            return item.z + ground
        raise MissionCodecError(
            f"mission item {item.seq}: frame {item.frame} unsupported "
            "(need GLOBAL or GLOBAL_RELATIVE_ALT, int or float)"
        )

    points: list[tuple[int, int, float]] = []  # quantised lat_e7, lon_e7, alt AMSL
    if home is not None and home.is_global:
        points.append((home.x, home.y, amsl(home)))
    seqs: list[int] = []
    speeds: list[float | None] = []
    holds: list[float] = []
    radii: list[float] = []
    splines: list[bool] = []
    pending_speed: float | None = None
    pending_roi: tuple[float, float, float] | None = None
    rois: list[tuple[float, float, float] | None] = []
    takeoff_seq: int | None = None
    end: RouteEnd | None = None
    for item in seq_sorted:
        if item.seq == 0 or item.mission_type != 0:
            continue
        if end is not None:
            # after the LAND/RTL that ends the flight: refused as at upload, never flown
            if item.command in ROUTE_NAV_COMMANDS and item.is_global:
                amsl(item)
            continue
        if item.command == MAV_CMD_DO_CHANGE_SPEED:
            if math.isfinite(item.param2) and item.param2 > 0.0:
                pending_speed = item.param2
            continue
        if item.command == MAV_CMD_NAV_RETURN_TO_LAUNCH:
            end = RouteEnd(RouteEndAction.RTL, item.seq)
            continue
        if item.command in _ROI_COMMANDS:
            if item.command == MAV_CMD_DO_SET_ROI_NONE or (item.x == 0 and item.y == 0):
                pending_roi = _NO_ROI
            elif not item.is_global:
                raise MissionCodecError(f"mission item {item.seq}: ROI in frame "
                                        f"{item.frame} has no latitude/longitude")
            else:
                pending_roi = (item.lat_deg, item.lon_deg,
                               amsl(item) if item.frame not in _TERRAIN_ALT_FRAMES
                               or terrain_alt_m is not None else math.nan)
            continue
        if item.command not in ROUTE_NAV_COMMANDS:
            continue
        if not item.is_global:
            raise MissionCodecError(
                f"mission item {item.seq}: frame {item.frame} has no latitude/longitude"
            )
        x, y = item.x, item.y
        if x == 0 and y == 0 and points:  # takeoff/land "here"
            x, y = points[-1][0], points[-1][1]
        alt = amsl(item)
        if not math.isfinite(alt):
            raise MissionCodecError(f"mission item {item.seq}: altitude is not finite")
        if item.command == MAV_CMD_NAV_LAND and points:
            # ArduCopter's do_land: fly to the place at the current altitude (the item's
            # altitude is not used), then descend; "here" flies nowhere first
            end = RouteEnd(RouteEndAction.LAND, item.seq)
            if (x, y) == points[-1][:2]:
                continue
            alt = points[-1][2]
        if (item.command == MAV_CMD_NAV_TAKEOFF and not seqs and len(points) == 1
                and (x, y) == points[0][:2] and abs(alt - points[0][2]) < _SAME_ALT_M):
            # a takeoff to where the vehicle hovers at home: done at once, not a leg
            takeoff_seq = item.seq
            continue
        points.append((x, y, alt))
        seqs.append(item.seq)
        splines.append(item.command == MAV_CMD_NAV_SPLINE_WAYPOINT)
        speeds.append(pending_speed)
        pending_speed = None
        rois.append(pending_roi)
        pending_roi = None
        is_wp = item.command in _WAYPOINT_PARAM_COMMANDS
        # LOITER_TIME holds param1 seconds where it is, from when it is reached (ArduCopter)
        has_hold = is_wp or item.command == MAV_CMD_NAV_LOITER_TIME
        holds.append(max(item.param1, 0.0) if has_hold and math.isfinite(item.param1)
                     else 0.0)
        radii.append(max(item.param2, 0.0) if is_wp and math.isfinite(item.param2) else 0.0)

    pts = np.array(points, dtype=float).reshape(-1, 3)
    for lat_e7 in pts[:, 0]:
        if abs(lat_e7) > 90e7:
            raise MissionCodecError(f"latitude {lat_e7 / 1e7} outside [-90, 90] degrees")
    for lon_e7 in pts[:, 1]:
        if abs(lon_e7) > 180e7:
            raise MissionCodecError(f"longitude {lon_e7 / 1e7} outside [-180, 180] degrees")
    has_home = home is not None and home.is_global
    lengths = quantised_leg_lengths_m(pts)
    if not has_home:  # the first waypoint has no previous point: no leg to time
        lengths = np.concatenate([[math.nan], lengths])
    durations: list[float | None] = []
    for length, speed, spline in zip(lengths, speeds, splines):
        if speed is None and default_speed_m_s is not None and not spline:
            speed = default_speed_m_s
        if speed is None or not math.isfinite(length):
            durations.append(None)
            continue
        raw = float(length) / speed
        ms = round(raw, 3)
        if spline and not (ms > 0 and abs(raw - ms) <= _WHOLE_MS_TOLERANCE_S):
            durations.append(None)  # not the certified timing: the item was edited
        else:
            durations.append(ms)
    route_pts = pts[1:] if has_home else pts
    geo = np.column_stack([route_pts[:, 0] / 1e7, route_pts[:, 1] / 1e7, route_pts[:, 2]])
    home_geo = (
        np.array([pts[0, 0] / 1e7, pts[0, 1] / 1e7, pts[0, 2]]) if has_home
        else np.full(3, np.nan)
    )
    geo.setflags(write=False)
    home_geo.setflags(write=False)
    return MissionRoute(tuple(seqs), geo, tuple(durations), tuple(holds), tuple(radii), home_geo,
                        tuple(splines), takeoff_seq, end,
                        tuple(rois) if any(r is not None for r in rois) else ())
