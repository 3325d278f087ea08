"""AUTO: the mission route being flown, its progress and its reached events.

Pure (no sockets, no clock of its own): sim time in seconds is passed in.

* :func:`plan_route` turns the uploaded :class:`qpsfly.protocol.mission_items.MissionRoute`
  into an :class:`ActiveRoute` flown from the vehicle's reference state: full stop at each
  waypoint, hold at NAV_WAYPOINT param1. A leg takes its recovered T_n when it starts where
  the mission says it does (the first leg: the reference within max(delta, 0.5 m) of the
  previous waypoint, or of home, and at rest), else the default timing of
  :mod:`sim.references`. Spline legs (NAV_SPLINE_WAYPOINT) fly the certified
  minimum-snap chain rebuilt from the items (:class:`sim.references.RouteReference`) when
  the route starts at rest at the chain's first point; otherwise (AUTO started inside a
  chain, a resume from a moving or displaced reference, a chain leg without its
  whole-millisecond duration) the vehicle brakes to a stop and flies that chain as full
  stops with the default timing, and :attr:`ActiveRoute.fallback` says why.
* :func:`progress` advances it: a waypoint is reached when the reference has arrived and
  the vehicle is within its acceptance radius (default delta); it is missed a quarter of
  the next leg after the reference left it.
* :func:`plan_record` is the ``/mission/plan`` record of a started route, built by the one
  builder :func:`qpsfly.telemetry.records.mission_plan_record`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from qpsfly.dynamics.controller import ControlLaw
from qpsfly.dynamics.params import QPSParams
from qpsfly.dynamics.trajectory import PiecewisePolynomial
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.protocol.enums import MissionState, mavlink
from qpsfly.protocol.mission_items import (
    MissionCodecError,
    MissionRoute,
    RouteEnd,
    decode_route,
)
from qpsfly.telemetry.records import MissionPlanRecord, mission_plan_record
from sim.references import (
    RouteReference,
    brake,
    brake_duration_s,
    brake_target,
    default_leg_duration_s,
)

__all__ = [
    "ActiveRoute",
    "AutoMission",
    "RouteComplete",
    "WaypointMissed",
    "WaypointReached",
    "first_waypoint_seq",
    "plan_record",
    "plan_route",
    "progress",
]

#: The first leg keeps its planned T_n when the reference is at rest (m/s) ...
_AT_REST_M_S = 0.05
#: ... within max(delta, this) of where the mission says the leg starts (m).
_START_MATCH_MIN_M = 0.5
#: Duration (s) assumed for the leg after the last waypoint (the missed-waypoint deadline).
_LAST_LEG_S = 2.0


@dataclass(frozen=True, eq=False)
class ActiveRoute:
    """The route AUTO flies: waypoints from ``seqs[0]`` on, in absolute sim time.

    Attributes
    ----------
    seqs : tuple of int
        Mission seq of each waypoint.
    positions_m : ndarray, shape (n, 3)
        Local ENU waypoints (m).
    arrivals_s, departures_s, durations_s : tuple of float
        When the reference arrives at and leaves each waypoint (sim s), each leg's duration.
    radii_m : tuple of float
        Acceptance radius of each waypoint (m).
    t0_s : float
        Sim time the route started.
    trajectory : PiecewisePolynomial
        The reference.
    next_index : int
        The first waypoint not reached (or missed) yet.
    spline : tuple of bool
        Per waypoint, whether its leg is flown as part of a certified minimum-snap chain.
    fallback : str
        Empty, or why spline legs are flown as full stops with the default timing.
    """

    seqs: tuple[int, ...]
    positions_m: np.ndarray
    arrivals_s: tuple[float, ...]
    departures_s: tuple[float, ...]
    durations_s: tuple[float, ...]
    radii_m: tuple[float, ...]
    t0_s: float
    trajectory: PiecewisePolynomial
    next_index: int = 0
    spline: tuple[bool, ...] = ()
    fallback: str = ""

    @property
    def complete(self) -> bool:
        return self.next_index >= len(self.seqs)

    @property
    def current_seq(self) -> int:
        """The seq flown to now (the last one once complete)."""
        return self.seqs[min(self.next_index, len(self.seqs) - 1)]


@dataclass(frozen=True)
class WaypointReached:
    seq: int
    next_seq: int | None  # None: it was the last


@dataclass(frozen=True)
class WaypointMissed:
    seq: int
    distance_m: float
    next_seq: int | None


@dataclass(frozen=True)
class RouteComplete:
    seq: int


def plan_route(route: MissionRoute, start_seq: int, *, frame: LocalFrame, ref: np.ndarray,
               t_s: float, params: QPSParams, delta_m: float,
               speed_m_s: float) -> ActiveRoute | None:
    """The route from the first waypoint at or after ``start_seq`` (None: no waypoints).

    Parameters
    ----------
    route : MissionRoute
    start_seq : int
        Mission seq to start at (the first waypoint when beyond the last).
    frame : LocalFrame
    ref : ndarray, shape (5, 3)
        The reference state now (the first leg starts from it).
    t_s : float
        Sim seconds now.
    params : QPSParams
    delta_m : float
        The tracking bound: default acceptance radius, first-leg start tolerance.
    speed_m_s : float
        Speed of the default timing.
    """
    if route is None or route.n_waypoints == 0:
        return None
    seqs = list(route.seqs)
    first = next((i for i, s in enumerate(seqs) if s >= start_seq), 0)
    wps_all = route.positions_enu(frame)
    home_geo = route.home_geo
    prev_point = (frame.to_enu(GeoPoint(*map(float, home_geo)))
                  if np.all(np.isfinite(home_geo)) else None)
    if first > 0:
        prev_point = wps_all[first - 1]
    n = route.n_waypoints
    at_rest_at_start = (
        prev_point is not None
        and float(np.linalg.norm(ref[0] - prev_point)) <= max(delta_m, _START_MATCH_MIN_M)
        and float(np.linalg.norm(ref[1])) < _AT_REST_M_S
    )
    spline, why = _flyable_chains(route, first, at_rest_at_start)
    t_start, start = float(t_s), np.asarray(ref, dtype=float)
    lead = None
    moving = (float(np.linalg.norm(start[1])) >= _AT_REST_M_S
              or float(np.linalg.norm(start[2])) >= _AT_REST_M_S)
    if why and route.is_spline(first) and not spline[0] and moving:
        # the certified curve cannot be joined from here: stop first, then full stops
        lead = brake(t_start, start)
        t_start += brake_duration_s(start)
        start = np.zeros_like(start)
        start[0] = brake_target(ref)
    durations = []
    for k, i in enumerate(range(first, n)):
        leg_start = start[0] if k == 0 else wps_all[i - 1]
        length = float(np.linalg.norm(wps_all[i] - leg_start))
        recovered = route.leg_durations_s[i]
        matches = k > 0 or at_rest_at_start or spline[k]
        if recovered is not None and recovered > 0 and matches and (
                spline[k] or not route.is_spline(i)):
            durations.append(float(recovered))
        else:
            durations.append(default_leg_duration_s(length, params, speed_m_s))
    wps = wps_all[first:]
    plan = RouteReference(t_start, start, wps, durations, route.hold_s[first:], spline,
                          prev_point if spline[0] else None)
    trajectory = plan.trajectory if lead is None else lead.then(plan.trajectory)
    radii = [r if r > 0 else delta_m for r in route.acceptance_radius_m[first:]]
    return ActiveRoute(
        seqs=tuple(int(s) for s in seqs[first:]), positions_m=wps,
        arrivals_s=tuple(float(t) for t in plan.arrival_times_s),
        departures_s=tuple(float(t) for t in plan.departure_times_s),
        durations_s=tuple(durations), radii_m=tuple(float(r) for r in radii),
        t0_s=float(t_s), trajectory=trajectory, spline=tuple(spline), fallback=why,
    )


def _flyable_chains(route: MissionRoute, first: int, at_rest_at_start: bool
                    ) -> tuple[list[bool], str]:
    """Which legs from ``first`` on fly as certified chains, and why any spline leg does not.

    A chain is a maximal run of spline legs without a hold inside. It flies as certified
    when all its legs have a recovered duration and, for the chain the route starts in,
    the route starts at the chain's first leg with the reference at rest at its start.
    """
    n = route.n_waypoints
    flags = [route.is_spline(i) for i in range(first, n)]
    out = [False] * len(flags)
    reasons: list[str] = []
    k = 0
    while k < len(flags):
        if not flags[k]:
            k += 1
            continue
        last = k
        while last + 1 < len(flags) and flags[last + 1] and route.hold_s[first + last] == 0.0:
            last += 1
        ok = True
        if k == 0:
            chain_first = first
            while (chain_first > 0 and route.is_spline(chain_first - 1)
                   and route.hold_s[chain_first - 1] == 0.0):
                chain_first -= 1
            if chain_first != first:
                ok = False
                reasons.append(f"started at item {route.seqs[first]} inside a spline chain")
            elif not at_rest_at_start:
                ok = False
                reasons.append("not at rest at the spline chain's start")
        if ok and any(route.leg_durations_s[first + i] is None for i in range(k, last + 1)):
            ok = False
            reasons.append(f"spline leg to item {route.seqs[first + k]}.. without its "
                           "planned duration")
        if ok:
            out[k:last + 1] = [True] * (last + 1 - k)
        k = last + 1
    return out, "; ".join(reasons)


def first_waypoint_seq(route: MissionRoute | None, seq: int) -> int | None:
    """The seq of the first waypoint at or after ``seq`` (the first one when beyond the
    last, as :func:`plan_route` starts), None without waypoints."""
    if route is None or route.n_waypoints == 0:
        return None
    seqs = [int(s) for s in route.seqs]
    return next((s for s in seqs if s >= seq), seqs[0])


def progress(active: ActiveRoute, t_s: float, position_m: np.ndarray
             ) -> tuple[ActiveRoute, list]:
    """Advance ``active`` at sim time ``t_s`` with the vehicle at ``position_m``.

    Returns the route with its new ``next_index`` and the events, in order:
    :class:`WaypointReached`, :class:`WaypointMissed`, then :class:`RouteComplete`.
    """
    n = len(active.seqs)
    k = active.next_index
    events: list = []
    while k < n:
        if t_s < active.arrivals_s[k] - 1e-9:
            break
        dist = float(np.linalg.norm(position_m - active.positions_m[k]))
        next_seq = active.seqs[k + 1] if k + 1 < n else None
        if dist <= active.radii_m[k]:
            events.append(WaypointReached(active.seqs[k], next_seq))
            k += 1
            continue
        next_leg = active.durations_s[k + 1] if k + 1 < n else _LAST_LEG_S
        if t_s > active.departures_s[k] + 0.25 * next_leg:
            events.append(WaypointMissed(active.seqs[k], dist, next_seq))
            k += 1
            continue
        break
    if k >= n and active.next_index < n:
        events.append(RouteComplete(active.seqs[-1]))
    return replace(active, next_index=k), events


def plan_record(active: ActiveRoute, *, t_ns: int, params: QPSParams, law: ControlLaw | str,
                 delta_m: float) -> MissionPlanRecord:
    """The ``/mission/plan`` record of a route started at ``t_ns`` (ns of sim time)."""
    return mission_plan_record(
        active.seqs, active.positions_m, np.asarray(active.arrivals_s) - active.t0_s,
        active.durations_s, {"params": params.to_dict(), "law": ControlLaw(law).value,
                             "delta_m": delta_m},
        int(t_ns))


class AutoMission:
    """The uploaded mission as AUTO flies it: the decoded route, the current seq (what
    MISSION_CURRENT reports), the MISSION_STATE and the :class:`ActiveRoute` being flown.

    Parameters
    ----------
    home_alt_m : float
        Home altitude AMSL (m), for items with relative altitudes.
    """

    def __init__(self, home_alt_m: float, terrain_alt_m=None):
        self.home_alt_m = float(home_alt_m)
        self.terrain_alt_m = terrain_alt_m  # (lat, lon) -> m AMSL, for terrain frames
        self.route: MissionRoute | None = None
        self.items: tuple = ()  # the uploaded items the route was decoded from
        self.seq = 0
        self.state = MissionState.NO_MISSION
        self.active: ActiveRoute | None = None

    @property
    def flyable(self) -> bool:
        """There are waypoints, or a LAND/RTL item, to fly."""
        return self.route is not None and (self.route.n_waypoints > 0
                                           or self.route.end is not None)

    def validate(self, items) -> tuple[int, str] | None:
        """None, or (MAV_MISSION_RESULT, text) for an upload this vehicle cannot fly."""
        try:
            decode_route(items, home_alt_m=self.home_alt_m, terrain_alt_m=self.terrain_alt_m)
        except MissionCodecError as exc:
            return mavlink.MAV_MISSION_ERROR, f"Mission rejected: {exc}"
        return None

    def load(self, items) -> None:
        """A new mission (item 0 is home): not started, AUTO starts at seq 1."""
        self.route = decode_route(items, home_alt_m=self.home_alt_m,
                                  terrain_alt_m=self.terrain_alt_m)
        self.items = tuple(items)
        self.seq = 1 if len(items) > 1 else 0
        self.state = MissionState.NOT_STARTED if self.route.n_waypoints else (
            MissionState.NO_MISSION)

    def clear(self) -> None:
        self.route, self.seq, self.state = None, 0, MissionState.NO_MISSION
        self.items = ()

    def same_items(self, items) -> bool:
        """Whether ``items`` is the loaded mission again (the current flags aside: a
        ground station may set it on another item when it uploads again)."""
        def key(seq):
            return tuple(replace(it, current=0) for it in seq)

        return self.route is not None and key(items) == key(self.items)

    def pause(self) -> bool:
        """An ACTIVE mission is PAUSED (the route stops); True when it was active."""
        self.active = None
        if self.state == MissionState.ACTIVE:
            self.state = MissionState.PAUSED
            return True
        return False

    def start(self, start_seq: int, **plan) -> ActiveRoute | None:
        """Fly from ``start_seq`` (:func:`plan_route` keywords); None: no waypoint to fly
        (:attr:`ending` then says whether the LAND/RTL item after them is flown now)."""
        end, seqs = self.route.end, self.route.seqs
        if end is not None and (not seqs or start_seq > seqs[-1]):
            self.active, self.seq, self.state = None, end.seq, MissionState.ACTIVE
            return None
        active = plan_route(self.route, start_seq, **plan)
        if active is not None:
            self.active, self.seq, self.state = active, active.seqs[0], MissionState.ACTIVE
        return active

    def advance(self, t_s: float, position_m: np.ndarray):
        """:func:`progress` of the active route, event by event (a generator): the seq
        follows each event as it is taken, so a MISSION_CURRENT sent for it reports it;
        COMPLETE at the end."""
        self.active, events = progress(self.active, t_s, position_m)
        for ev in events:
            if isinstance(ev, RouteComplete):
                self.active = None
                end = self.route.end
                if end is None:
                    self.state = MissionState.COMPLETE
                else:  # the LAND/RTL item is flown now: still active until touchdown
                    self.seq = end.seq
            elif ev.next_seq is not None:
                self.seq = ev.next_seq
            yield ev

    @property
    def ending(self) -> RouteEnd | None:
        """The LAND/RTL item being flown after the route's last waypoint (None: not)."""
        end = None if self.route is None else self.route.end
        if (end is not None and self.active is None and self.state == MissionState.ACTIVE
                and self.seq == end.seq):
            return end
        return None

    def landed(self) -> int | None:
        """Touchdown at the end of a LAND/RTL item: the mission is COMPLETE; its seq (for
        MISSION_ITEM_REACHED), None when no such item was being flown."""
        end = self.ending
        if end is None:
            return None
        self.state = MissionState.COMPLETE
        return end.seq
