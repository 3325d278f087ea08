"""Landing: the surface a landing touches down on, the RTL route and altitude, touchdown.

Pure (no sockets, no clock of its own): sim time in seconds is passed in.

* :class:`LandingSite` is home and the mission's terrain map. With a map the ground under
  the vehicle is the terrain wherever it is (:meth:`LandingSite.ground_m`, the plant's
  ground contact, updated every chunk): the highest DSM return under the vehicle's
  footprint (radius epsilon) that is not above it -- a roof, the street -- and at home a
  pad of the footprint at the home altitude (the start may be above the terrain, on a
  platform the LIDAR does not see); off the map the home altitude. LAND touches down on
  the same surface. :meth:`LandingSite.collision_depth_m` says how deep the vehicle is
  inside the DSM (a DSM box above it within the footprint, off the pad): a crash.
* :func:`landing_reference` and :func:`rtl_plan` are the references LAND and RTL fly.
  RTL climbs over its reference to max(current altitude, home + 5 m) -- with a terrain
  grid also at least 1 m above the free-band floor of every column on the way
  (:func:`qpsfly.planning.rtl.rtl_cruise_altitude`) -- flies straight to above home and
  lands.
* :class:`Touchdown` says when a landing has settled (reference at rest, on the ground for
  0.25 s of sim time: disarm); :class:`GroundTracker` gives the takeoff and landed events.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from qpsfly.dynamics.params import QPSParams
from qpsfly.dynamics.trajectory import PiecewisePolynomial
from qpsfly.protocol.enums import LandedState
from sim.references import (
    RouteReference,
    brake,
    brake_duration_s,
    brake_target,
    catch_up,
    default_leg_duration_s,
    transition,
)

__all__ = [
    "GroundTracker",
    "LandingSite",
    "RtlPlan",
    "Touchdown",
    "landed_state",
    "landing_reference",
    "landing_spot",
    "rtl_plan",
]

LANDING_SPEED_M_S = 0.75
RTL_MIN_CLIMB_M = 5.0
#: An RTL entered at speed (a fence breach mid-leg) stops ahead with this brake
#: (:func:`sim.references.brake`'s decel, m/s^2: T = 3 |v| / decel), firmer than LOITER's
#: 2 so that it stays near the fence (0.19 v^2 m past the breach, 4.1 m at 4.7 m/s).
RTL_BRAKE_DECEL_M_S2 = 8.0
#: Above the terrain floor of the return corridor: RTL legs are timed by the default
#: speed profile, not verified by simulation like a planned leg.
RTL_TERRAIN_MARGIN_M = 1.0
#: The reference ends this far below the surface, so the ground contact takes the weight.
TOUCHDOWN_DEPTH_M = 0.02
#: Sim seconds a landing must stay settled before it disarms.
TOUCHDOWN_SETTLE_S = 0.25
#: A DSM return at most this above the vehicle still counts as the ground it stands on (m):
#: the contact pushes it up that far rather than letting it sink into a roof.
CONTACT_TOLERANCE_M = 0.05
#: A DSM box reaching more than this above the vehicle inside its footprint is a crash (m)
#: (a flight the planner certified stays epsilon + delta clear of every box).
COLLISION_DEPTH_M = 0.1
#: The /safety/violations kind of a crash into the terrain (value: depth, m).
COLLISION_KIND = "terrain_collision"


@dataclass(frozen=True, eq=False)
class LandingSite:
    """Home and the terrain under the vehicle.

    Parameters
    ----------
    home_m : ndarray, shape (3,)
        Home in local ENU (m).
    home_alt_m : float
        Home altitude AMSL (m): the ground at home and off the map.
    footprint_m : float
        The vehicle's radius for the landing surface (the mission's epsilon), m.
    terrain_map : qpsfly.terrain.ElevationMap, optional
        The mission's map (None: the ground is the home altitude everywhere).
    """

    home_m: np.ndarray
    home_alt_m: float
    footprint_m: float = 0.65
    terrain_map: object = None
    _highest_cache: dict = field(default_factory=dict, repr=False, compare=False)

    def on_pad(self, x_m: float, y_m: float) -> bool:
        """Over the start pad: within the footprint plus one cell of home (map or not)."""
        d = self.footprint_m + (self.terrain_map.resolution if self.terrain_map is not None
                                else 0.0)
        return math.hypot(x_m - self.home_m[0], y_m - self.home_m[1]) <= d

    def surface_m(self, x_m: float, y_m: float, below_z_m: float = math.inf) -> float:
        """World z a landing at (x, y) touches down on.

        Home altitude at home (the start sits there by definition: the pad) and off the
        map; else the highest DSM return under the footprint that is below ``below_z_m``
        (a wall beside a low vehicle is not under it).
        """
        emap = self.terrain_map
        if emap is None or self.on_pad(x_m, y_m):
            return float(self.home_alt_m)
        n = math.ceil(self.footprint_m / emap.resolution)
        i, j = emap.index_of(x_m, y_m)
        ii, jj = np.meshgrid(np.arange(i - n, i + n + 1), np.arange(j - n, j + n + 1))
        heights = np.asarray(emap.elevation_at(ii * emap.resolution, jj * emap.resolution),
                             dtype=float)
        if not np.isfinite(heights).all():
            return float(self.home_alt_m)
        under = heights[heights < below_z_m]
        return float(under.max()) if under.size else float(below_z_m)

    def clear_above(self, points_m: np.ndarray, margin_m: float) -> np.ndarray:
        """Per point (n, 3) (local ENU, m): whether a vehicle within ``margin_m`` of it is
        clear of the DSM under its footprint and of the ground contact, the start pad
        excluded -- the point at least ``margin_m`` above the highest return within
        ``footprint_m + margin_m`` of it (off the map: above home's altitude, the ground
        there). Conservative (a square window of whole cells). Shape (n,) bool."""
        pts = np.asarray(points_m, dtype=float).reshape(-1, 3)
        pad = self.footprint_m + (self.terrain_map.resolution if self.terrain_map is not None
                                  else 0.0)
        off_pad = np.hypot(pts[:, 0] - self.home_m[0], pts[:, 1] - self.home_m[1]) > pad
        highest = np.full(len(pts), float(self.home_alt_m))
        emap = self.terrain_map
        if emap is not None and not hasattr(emap, "elevation"):  # a tiled map, read lazily
            highest = self._highest_around(pts, margin_m)
        elif emap is not None:
            top, n = self._highest_within(margin_m)
            i, j = emap.index_of(pts[:, 0], pts[:, 1])
            # the filtered raster reaches n cells beyond the map: a point just off it still
            # sees the buildings on it
            col, row = np.asarray(i) - emap.i0 + n, np.asarray(j) - emap.j0 + n
            near = (col >= 0) & (row >= 0) & (col < top.shape[1]) & (row < top.shape[0])
            highest[near] = top[row[near], col[near]]
        return off_pad & (pts[:, 2] >= highest + margin_m)

    def _highest_around(self, pts: np.ndarray, margin_m: float) -> np.ndarray:
        """:meth:`_highest_within` at the cells of points (n, 3) of a tiled map, from
        lookups (off the map: home's altitude; a cell without data: +inf, never clear)."""
        emap = self.terrain_map
        n = math.ceil((self.footprint_m + margin_m) / emap.resolution) + 1
        i, j = emap.index_of(pts[:, 0], pts[:, 1])
        offsets = np.arange(-n, n + 1)
        ii = (np.asarray(i)[:, None, None] + offsets[None, None, :]).repeat(2 * n + 1, 1)
        jj = (np.asarray(j)[:, None, None] + offsets[None, :, None]).repeat(2 * n + 1, 2)
        d = emap.resolution
        heights = np.asarray(emap.elevation_at(ii.ravel() * d, jj.ravel() * d), dtype=float)
        inside = np.asarray(emap.contains_index(ii.ravel(), jj.ravel()))
        heights = np.where(inside, np.where(np.isnan(heights), np.inf, heights),
                           float(self.home_alt_m))
        return heights.reshape(len(pts), -1).max(axis=1)

    def _highest_within(self, margin_m: float) -> tuple[np.ndarray, int]:
        """The DSM's highest return within footprint + margin of each cell, on the map
        padded by that reach n (cells; off the map: home's altitude), and n (cached)."""
        key = round(float(margin_m), 6)
        cached = self._highest_cache.get(key)
        if cached is None:
            from scipy.ndimage import maximum_filter

            emap = self.terrain_map
            n = math.ceil((self.footprint_m + margin_m) / emap.resolution) + 1
            padded = np.pad(np.asarray(emap.elevation, dtype=np.float32), n,
                            constant_values=np.float32(self.home_alt_m))
            cached = (maximum_filter(padded, size=2 * n + 1, mode="nearest"), n)
            self._highest_cache[key] = cached
        return cached

    def ground_m(self, x_m: float, y_m: float, z_m: float, hovering: bool = False) -> float:
        """The ground contact under a vehicle at (x, y, z): :meth:`surface_m` of the
        returns not more than :data:`CONTACT_TOLERANCE_M` above it (the home altitude
        everywhere without a map).

        ``hovering`` (armed, not landing): the pad is :data:`TOUCHDOWN_DEPTH_M` below home,
        so the armed vehicle (hover thrust at once) starts in free hover -- the state the
        planner's test(T) flies a first leg from -- rather than held level by the contact,
        which fights a first leg that starts sideways; a landing puts it back.
        """
        surface = self.surface_m(x_m, y_m, below_z_m=float(z_m) + CONTACT_TOLERANCE_M)
        if hovering and self.terrain_map is not None and self.on_pad(x_m, y_m):
            return surface - TOUCHDOWN_DEPTH_M
        return surface

    def collision_depth_m(self, x_m: float, y_m: float, z_m: float) -> float:
        """How far the DSM reaches above a vehicle at (x, y, z) inside its footprint (m).

        The footprint is exact here: the disc of radius ``footprint_m`` meets a cell's box
        (the planner's guarantee is about boxes too). 0 without a map, on the pad (the
        start is where it is) and off the map.
        """
        emap = self.terrain_map
        if emap is None or self.on_pad(x_m, y_m):
            return 0.0
        D = emap.resolution
        n = math.ceil(self.footprint_m / D) + 1
        i, j = emap.index_of(x_m, y_m)
        ii, jj = np.meshgrid(np.arange(i - n, i + n + 1), np.arange(j - n, j + n + 1))
        dx = np.maximum(np.abs(x_m - ii * D) - D / 2, 0.0)
        dy = np.maximum(np.abs(y_m - jj * D) - D / 2, 0.0)
        meets = np.hypot(dx, dy) < self.footprint_m
        heights = np.asarray(emap.elevation_at(ii[meets] * D, jj[meets] * D), dtype=float)
        heights = heights[np.isfinite(heights)]
        return max(float(heights.max()) - float(z_m), 0.0) if heights.size else 0.0


def landing_spot(ref: np.ndarray) -> tuple[float, float]:
    """Where a landing from the reference state ``ref`` (5, 3) touches down: where it
    stops horizontally (:func:`sim.references.brake_target`; straight below when at rest)."""
    x, y, _ = brake_target(ref)
    return float(x), float(y)


def landing_reference(t_s: float, ref: np.ndarray, surface_z_m: float,
                      params: QPSParams) -> PiecewisePolynomial:
    """Down from the reference state ``ref`` (5, 3) to ``surface_z_m`` at 0.75 m/s.

    Straight down from rest. A moving reference stops horizontally as LOITER's brake does
    (at :func:`landing_spot`, in the brake's time) while it descends in the descent's
    time: one polynomial for both would swing far out over a long descent.
    """
    x, y = landing_spot(ref)
    target = np.array([x, y, surface_z_m - TOUCHDOWN_DEPTH_M])
    height = max(float(ref[0, 2] - target[2]), 0.0)
    duration = default_leg_duration_s(height, params, LANDING_SPEED_M_S)
    if float(np.linalg.norm(ref[1:4, :2])) < 1e-9:
        return transition(t_s, ref, target, duration)
    stop = brake_duration_s(ref)
    hold = PiecewisePolynomial.hold(target, t_s)
    return catch_up(t_s, ref, hold, (stop, stop, duration), free_position=False)


@dataclass(frozen=True, eq=False)
class RtlPlan:
    """The RTL reference and why its altitude is what it is."""

    trajectory: PiecewisePolynomial
    cruise_z_m: float
    terrain_limited: bool = False  # the terrain, not home + 5 m, set the altitude
    leaves_map: bool = False  # the way home leaves the terrain map


def rtl_plan(t_s: float, ref: np.ndarray, home_m: np.ndarray, params: QPSParams,
             speed_m_s: float, terrain_grid=None) -> RtlPlan:
    """Climb, fly straight to above home, land at home (module docstring).

    Parameters
    ----------
    t_s : float
        Sim seconds now.
    ref : ndarray, shape (5, 3)
        The reference state now (local ENU).
    home_m : ndarray, shape (3,)
        Home (local ENU, m; its z is the surface it lands on).
    params : QPSParams
    speed_m_s : float
        Cruise speed for the default timing.
    terrain_grid : qpsfly.planning.SearchGrid, optional
        The mission's free band: the return altitude clears it.
    """
    cruise_z = max(float(ref[0, 2]), float(home_m[2]) + RTL_MIN_CLIMB_M)
    # a moving reference climbs over where it stops (LOITER's brake), not back over the
    # point it has passed, and takes at least the brake's time to get there
    stop = brake_target(ref, RTL_BRAKE_DECEL_M_S2)
    limited = leaves = False
    if terrain_grid is not None:
        from qpsfly.planning.rtl import rtl_cruise_altitude

        for a, b in ((ref[0], stop), (stop, home_m)):  # the braking stretch, then home
            alt = rtl_cruise_altitude(terrain_grid, a, b, min_z_m=cruise_z,
                                      margin_m=RTL_TERRAIN_MARGIN_M)
            cruise_z = alt.cruise_z_m
            limited |= alt.terrain_limited
            leaves |= alt.leaves_map
    start, t_start, lead = np.asarray(ref, dtype=float), float(t_s), None
    if float(np.linalg.norm(start[1])) >= 1e-3 or float(np.linalg.norm(start[2])) >= 1e-3:
        lead = brake(t_start, start, RTL_BRAKE_DECEL_M_S2)
        t_start += brake_duration_s(start, RTL_BRAKE_DECEL_M_S2)
        start = np.zeros_like(start)
        start[0] = stop
    above_here = np.array([stop[0], stop[1], cruise_z])
    above_home = np.array([home_m[0], home_m[1], cruise_z])
    down = np.array([home_m[0], home_m[1], home_m[2] - TOUCHDOWN_DEPTH_M])
    wps = np.stack([above_here, above_home, down])
    prev = np.vstack([start[0], wps[:-1]])
    lengths = np.linalg.norm(wps - prev, axis=1)
    speeds = (speed_m_s, speed_m_s, LANDING_SPEED_M_S)
    durations = [default_leg_duration_s(L, params, v) for L, v in zip(lengths, speeds)]
    route = RouteReference(t_start, start, wps, durations, [0.0, 0.0, 0.0])
    trajectory = route.trajectory if lead is None else lead.then(route.trajectory)
    return RtlPlan(trajectory, float(cruise_z), bool(limited), bool(leaves))


class Touchdown:
    """Whether a landing (LAND, RTL, the failsafe) is under way, and when it has settled."""

    def __init__(self):
        self.landing = False
        self._settled_since_s: float | None = None

    def start(self) -> None:
        self.landing = True

    def cancel(self) -> None:
        self.landing = False
        self._settled_since_s = None

    def update(self, t_s: float, armed: bool, reference_speed_m_s: float,
               on_ground: bool) -> bool:
        """True once the landing has been settled for 0.25 s of sim time (disarm now)."""
        if not (self.landing and armed):
            self._settled_since_s = None
            return False
        if not (reference_speed_m_s < 1e-3 and on_ground):
            self._settled_since_s = None
            return False
        if self._settled_since_s is None:
            self._settled_since_s = float(t_s)
            return False
        if t_s - self._settled_since_s >= TOUCHDOWN_SETTLE_S:
            self.cancel()
            return True
        return False


class GroundTracker:
    """Airborne or not (the takeoff and landed events) and a takeoff's target altitude."""

    def __init__(self):
        self.airborne = False
        self.takeoff_target_z: float | None = None

    def update(self, z_m: float, ground_z_m: float, armed: bool, contact: bool,
               on_ground: bool) -> str | None:
        """``"takeoff"`` or ``"landed"`` when that just happened, else None.

        ``contact`` is the plant's ground contact, ``on_ground`` the vehicle's view (in
        contact, or within 5 cm of the ground and slower than 0.2 m/s).
        """
        event = None
        if not self.airborne and armed and z_m - ground_z_m > 0.1 and not contact:
            self.airborne, event = True, "takeoff"
        elif self.airborne and on_ground:
            self.airborne, event = False, "landed"
        if self.takeoff_target_z is not None and z_m > self.takeoff_target_z - 0.2:
            self.takeoff_target_z = None
        return event


def landed_state(tracker: GroundTracker, touchdown: Touchdown,
                 on_ground: bool) -> LandedState:
    """EXTENDED_SYS_STATE.landed_state."""
    if not tracker.airborne and on_ground:
        return LandedState.ON_GROUND
    if touchdown.landing:
        return LandedState.LANDING
    if tracker.takeoff_target_z is not None:
        return LandedState.TAKEOFF
    return LandedState.IN_AIR
