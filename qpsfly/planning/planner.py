"""plan_mission_detailed: terrain map -> weighted A* -> simplified waypoints -> Algorithm 2 timing.

The spatial part turns the mission's true start and goal into grid indices with Eq. F,
searches the grid (:mod:`qpsfly.planning.astar`), and simplifies the chain
``[true start, A* nodes..., true goal]`` with the exact ``connectable`` test
(:mod:`qpsfly.planning.simplify`). Every raw edge of that chain is connectable (A* forbids
corner cutting, and a true endpoint lies in the column and k-slab of its own snapped node),
so the greedy pass always succeeds; the result is re-checked segment by segment anyway.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from qpsfly.dynamics.params import QPSParams
from qpsfly.errors import PlanningError
from qpsfly.frames import quantise_enu_for_wire
from qpsfly.plan import Leg, Plan, TrajectoryKind
from qpsfly.planning.astar import AStarResult, BudgetExhausted, Weighting, astar
from qpsfly.planning.geofence import apply_fence
from qpsfly.planning.grid import SearchGrid
from qpsfly.planning.simplify import (
    Simplification,
    connectable,
    min_time_indices,
    simplify_indices,
)
from qpsfly.planning.temporal import LegTiming, TimingSettings, certify_chain, time_legs

__all__ = [
    "MissionPlanning",
    "SearchFailed",
    "SpatialPlan",
    "plan_mission_detailed",
    "plan_spatial",
    "search_grid_for",
]

#: progress(stage, fraction): the terrain package's convention.
Progress = Callable[[str, float], None]


class SearchFailed(PlanningError):
    """A* exhausted the grid it was given without reaching the goal: unlike the other
    planning errors (its node budget spent, :class:`~qpsfly.planning.astar.BudgetExhausted`,
    included), a larger grid may help."""


@dataclass(frozen=True)
class SpatialPlan:
    """The spatial planner's answer.

    Attributes
    ----------
    waypoints_m : ndarray, shape (M, 3)
        Simplified waypoints p̄_n, metres ENU; first = true start, last = true goal.
    grid_path : ndarray of int64, shape (N, 3)
        The A* node chain (i, j, k), F(start) to F(goal).
    search : AStarResult
    start_index, goal_index : tuple of 3 int
        F(start), F(goal).
    simplify_s : float
        Wall time of the simplification.
    """

    waypoints_m: np.ndarray
    grid_path: np.ndarray
    search: AStarResult
    start_index: tuple[int, int, int]
    goal_index: tuple[int, int, int]
    simplify_s: float

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.waypoints_m, axis=0), axis=1).sum())


#: Legs shorter than this are merged into their neighbour: a true endpoint a hair away from
#: its snapped node would give a leg whose length does not survive the wire (1e-7 deg, ~1 cm)
#: and whose duration therefore cannot travel as a DO_CHANGE_SPEED.
MIN_LEG_M = 0.05


def _merge_short_legs(grid, waypoints: np.ndarray, start: np.ndarray, goal: np.ndarray):
    """Drop intermediate waypoints within MIN_LEG_M of a neighbour, keeping the true ends."""
    pts = [np.asarray(p, dtype=float) for p in waypoints]
    pts[0], pts[-1] = start, goal
    n = 1
    while n < len(pts):
        if np.linalg.norm(pts[n] - pts[n - 1]) >= MIN_LEG_M or len(pts) == 2:
            n += 1
            continue
        # Remove whichever of the two is not a true endpoint, if the bridge stays free;
        # else slide that point back along its other (connectable) segment, so that the
        # short leg grows to 2 * MIN_LEG_M, if that is free too.
        drop = n if n < len(pts) - 1 else n - 1
        keep = n - 1 if drop == n else n
        bridged = pts[:drop] + pts[drop + 1:]
        if connectable(grid, bridged[drop - 1], bridged[drop]):
            pts = bridged
            continue
        other = pts[drop + 1] if drop == n else pts[drop - 1]
        away = other - pts[drop]
        length = float(np.linalg.norm(away))
        if length > 2 * MIN_LEG_M:
            moved = pts[drop] + away * (2 * MIN_LEG_M / length)
            if connectable(grid, moved, pts[keep]):  # moved -> other lies on a free segment
                pts[drop] = moved
                n += 1
                continue
        raise PlanningError(
            f"waypoints {n - 1} and {n} are only "
            f"{np.linalg.norm(pts[n] - pts[n - 1]) * 100:.1f} cm apart and cannot be merged; "
            "move the start or goal by a few centimetres"
        )
    return np.array(pts)


def search_grid_for(elevation_map, max_altitude_agl_m: float | None = None) -> SearchGrid:
    """The :class:`SearchGrid` of an ElevationMap (with the mission's ceiling, if any)."""
    return SearchGrid.from_map(elevation_map, max_altitude_agl_m=max_altitude_agl_m)


def plan_spatial(
    grid: SearchGrid,
    start_m,
    goal_m,
    *,
    weight: float = 1.1,
    weighting: Weighting | str = Weighting.CONVENTIONAL,
    node_budget: int = 5_000_000,
    progress: Progress | None = None,
    frame=None,
    simplification: Simplification | str = Simplification.GREEDY,
    vehicle: QPSParams | None = None,
    check_search: Callable[[AStarResult], None] | None = None,
) -> SpatialPlan:
    """Weighted A* between the true endpoints and the greedy simplification.

    Parameters
    ----------
    grid : SearchGrid
    start_m, goal_m : array_like, shape (3,)
        True start and goal, metres ENU (z AMSL).
    weight, weighting, node_budget
        As :func:`qpsfly.planning.astar.astar`.
    simplification : Simplification or its value
        ``greedy``: the paper's pass (corrected); ``min_time``: the subset of the chain with
        the least total thrust-limited leg time (:func:`~.simplify.min_time_indices`).
    vehicle : QPSParams, optional
        The vehicle whose thrust limit weighs ``min_time`` legs (default: the paper's QPS).
    frame : qpsfly.frames.LocalFrame, optional
        When given, the waypoints are moved to where MAVLink GLOBAL_INT puts them (1e-7 deg,
        float32 altitude) before the final free-space check, so that the timing is computed
        for, and the vehicle flies, the same geometry.
    progress : callable(stage, fraction), optional
    check_search : callable(AStarResult), optional
        Called with the A* result before the simplification (it may raise to stop there).

    Raises
    ------
    PlanningError
        Endpoint outside the map or in expanded obstacle space; :class:`SearchFailed` when
        the goal is unreachable; ``BudgetExhausted`` when the node budget is spent.
    """
    try:
        simplification = Simplification(simplification)
    except ValueError:
        names = ", ".join(s.value for s in Simplification)
        raise PlanningError(f"unknown simplification {simplification!r} ({names})") from None
    try:
        weighting = Weighting(weighting)
    except ValueError:
        names = ", ".join(w.value for w in Weighting)
        raise PlanningError(f"unknown weighting {weighting!r} ({names})") from None
    start = np.asarray(start_m, dtype=float).reshape(3)
    goal = np.asarray(goal_m, dtype=float).reshape(3)
    if not (np.all(np.isfinite(start)) and np.all(np.isfinite(goal))):
        raise PlanningError("start and goal must be finite")
    if np.array_equal(start, goal):
        raise PlanningError("start and goal are the same point")
    si, gi = grid.index_of(start), grid.index_of(goal)
    if not grid.has_ceiling:
        grid = grid.with_top(max(si[2], gi[2]))

    if progress is not None:
        progress(f"A* from {si} to {gi} (w = {weight:g}, {weighting.value})", 0.0)

    def on_chunk(expansions: int, nodes: int, fraction: float) -> None:
        if progress is not None:
            progress(f"A* {expansions} expansions, {nodes} nodes", fraction)

    if not (grid.is_free(*si) and grid.is_free(*gi)):
        # an endpoint outside the free space: astar's own error says which and why (no
        # grid can help, so it is not a SearchFailed)
        astar(grid, si, gi, weight=weight, weighting=weighting, node_budget=node_budget)
    try:
        search = astar(
            grid,
            si,
            gi,
            weight=weight,
            weighting=weighting,
            node_budget=node_budget,
            progress=on_chunk,
        )
    except BudgetExhausted:
        raise
    except PlanningError as exc:  # the goal unreachable: the search exhausted the grid
        raise SearchFailed(str(exc)) from None
    if check_search is not None:
        check_search(search)
    t0 = time.perf_counter()
    D = grid.resolution_m
    chain_units = np.vstack([start / D, search.path.astype(float), goal / D])
    if simplification is Simplification.MIN_TIME:
        qps = vehicle or QPSParams.compose()
        keep = min_time_indices(grid, chain_units, accel_thrust_m_s2=qps.max_thrust_n / qps.mass_kg,
                                gravity_m_s2=qps.gravity_m_s2)
    else:
        keep = simplify_indices(grid, chain_units)
    chain_m = np.vstack([start, search.path * D, goal])
    waypoints = chain_m[keep]
    waypoints = _merge_short_legs(grid, waypoints, start, goal)
    if frame is not None:
        waypoints = quantise_enu_for_wire(frame, waypoints)
    for n, (a, b) in enumerate(itertools.pairwise(waypoints)):
        # Without a frame this cannot fail (every raw edge is connectable); with one, a
        # centimetre of wire quantisation could in principle push a grazing segment out.
        if not connectable(grid, a, b):
            raise PlanningError(
                f"segment {n} ({a.round(3).tolist()} -> {b.round(3).tolist()}) leaves the "
                "restricted free space" + (" after wire quantisation" if frame else "")
            )
    simplify_s = time.perf_counter() - t0
    if progress is not None:
        progress(f"A* done: {search.expansions} expansions, {len(waypoints)} waypoints", 1.0)
    return SpatialPlan(waypoints, search.path, search, si, gi, simplify_s)


@dataclass(frozen=True)
class MissionPlanning:
    """Everything :func:`plan_mission_detailed` computed.

    Attributes
    ----------
    plan : Plan
    elevation_map : qpsfly.terrain.ElevationMap
    grid : SearchGrid
    spatial : SpatialPlan
    legs : tuple of LegTiming
        The full-stop legs' bisections (empty for a non-stop plan).
    settings : TimingSettings
    non_stop : NonStopTiming or None
        The non-stop timing (None for a full-stop plan).
    """

    plan: Plan
    elevation_map: object
    grid: SearchGrid
    spatial: SpatialPlan
    legs: tuple
    settings: TimingSettings
    non_stop: object = None


def _check_map_fits(elevation_map, mission) -> None:
    """A given map must have the mission's D and r (else its M_E' means something else).

    A tiled map (map.tif) holds M only and takes the mission's r; it must have its D."""
    where = "elevation map"
    if abs(elevation_map.resolution - mission.terrain.resolution_m) > 1e-9:
        raise PlanningError(
            f"{where}: resolution {elevation_map.resolution:g} m differs from the mission's "
            f"{mission.terrain.resolution_m:g} m"
        )
    if hasattr(elevation_map, "layers") or hasattr(elevation_map, "window"):
        # a map.tif's cells are Eq. F cells of its own frame: the mission must share it
        origin = (elevation_map.meta or {}).get("origin") or [math.nan, math.nan]
        here = (mission.origin.lat_deg, mission.origin.lon_deg)
        if not all(abs(float(a) - b) <= 1e-9 for a, b in zip(origin[:2], here)):
            raise PlanningError(
                f"{where}: origin ({float(origin[0]):.7f}, {float(origin[1]):.7f}) differs "
                f"from the mission's ({here[0]:.7f}, {here[1]:.7f}); build the map.tif with "
                "the mission's origin")
    clearance = getattr(elevation_map, "clearance", None)
    if clearance is not None and abs(clearance - mission.safety.clearance_m) > 1e-9:
        raise PlanningError(
            f"{where}: clearance {clearance:g} m differs from the mission's "
            f"epsilon + delta = {mission.safety.clearance_m:g} m"
        )


def _check_endpoints_in_fence(grid: SearchGrid, fence, mission) -> None:
    """Say which fence rule an endpoint breaks (A* would only call it obstacle space)."""
    r = mission.safety.clearance_m
    for what, point in (("start", mission.start_enu), ("goal", mission.goal_enu)):
        i, j, k = grid.index_of(point)
        if grid.blocked is not None and grid.contains(i, j) and \
                grid.blocked[j - grid.j0, i - grid.i0]:
            raise PlanningError(
                f"{what} is within epsilon + delta = {r:g} m of a fence exclusion zone or of "
                "the outside of an inclusion zone")
        if grid.cap_k is not None and k > grid.cap_k:
            raise PlanningError(
                f"{what} at {point[2]:g} m AMSL is less than epsilon + delta = {r:g} m below "
                f"the fence ceiling {fence.ceiling_m:g} m")


def plan_mission_detailed(
    mission,
    elevation_map,
    *,
    progress: Progress | None = None,
    workers: int = 2,
    timing_overrides: dict | None = None,
) -> MissionPlanning:
    """Plan a mission over its elevation map: spatial search, simplification, leg timing.

    Parameters
    ----------
    mission : qpsfly.mission.Mission
    elevation_map : qpsfly.terrain.ElevationMap or qpsfly.terrain.tiled.TiledMap
        The mission's map (same resolution and clearance as the mission); building it from
        the mission's LIDAR is :func:`qpsfly.app.pipeline.plan_mission`'s job. A tiled map
        (map.tif, or its :class:`~qpsfly.terrain.tiled.TiledLayers`) is read only in a
        corridor around the start-goal line, widened as needed
        (:mod:`qpsfly.planning.corridor`).
    progress : callable(stage: str, fraction: float), optional
        A* chunks, and one call per timed leg.
    workers : int
        Processes for the leg timing.
    timing_overrides : dict, optional
        Fields of :class:`TimingSettings` to replace (e.g. ``guess="paper"``).

    Returns
    -------
    MissionPlanning
        ``.plan`` has ``parameters`` (mission summary, QPS, limits, weighting, D, search and timing
        statistics), ``control_law``, ``timings`` and ``expansions``.
    """
    timings: dict[str, float] = {"terrain_s": 0.0}
    _check_map_fits(elevation_map, mission)

    t1 = time.perf_counter()
    fence = mission.fence.fence()

    def search(grid: SearchGrid, check_search=None) -> SpatialPlan:
        _check_endpoints_in_fence(grid, fence, mission)
        return plan_spatial(
            grid,
            mission.start_enu,
            mission.goal_enu,
            weight=mission.planner.weight,
            weighting=mission.planner.weighting,
            node_budget=mission.planner.node_budget,
            progress=progress,
            frame=mission.frame,
            simplification=mission.planner.simplification,
            vehicle=mission.qps,
            check_search=check_search,
        )

    layers = _tiled_layers(elevation_map, mission)
    corridor = None
    if layers is None:
        grid = search_grid_for(elevation_map, mission.planner.max_altitude_agl_m)
        grid = apply_fence(grid, fence, mission.frame, mission.safety.clearance_m)
        spatial = search(grid)
    else:
        from qpsfly.planning.corridor import plan_in_corridor

        spatial, grid, corridor = plan_in_corridor(
            layers, mission.start_enu, mission.goal_enu, search,
            max_altitude_agl_m=mission.planner.max_altitude_agl_m,
            restrict=lambda g: apply_fence(g, fence, mission.frame,
                                           mission.safety.clearance_m),
            progress=progress,
            suboptimality=(mission.planner.weight
                           if mission.planner.weighting is Weighting.CONVENTIONAL else 1.0),
        )
    timings["spatial_s"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    settings = TimingSettings.from_mission(mission, **(timing_overrides or {}))

    def on_leg(done: int, total: int, timing: LegTiming) -> None:
        if progress is not None:
            progress(
                f"timing leg {done}/{total}: T = {timing.duration_s:.2f} s "
                f"({len(timing.tests)} tests)",
                done / total,
            )

    if mission.planner.trajectory is TrajectoryKind.NON_STOP:
        return _plan_non_stop(mission, elevation_map, grid, spatial, settings, timings, t2,
                              progress, corridor)
    legs = time_legs(settings, spatial.waypoints_m, workers=workers, progress=on_leg)
    # each leg was timed from rest; the vehicle flies it from the end of the one before
    chain = certify_chain(settings, spatial.waypoints_m, [leg.duration_s for leg in legs])
    if progress is not None:
        stretched = [n + 1 for n, k in enumerate(chain.stretches) if k]
        verdict = f"legs {stretched} stretched" if stretched else "held"
        progress(f"chain flown as one flight: {verdict}", 1.0)
    legs = [leg if k == 0 else replace(leg, duration_s=chain.durations_s[n])
            for n, (leg, k) in enumerate(zip(legs, chain.stretches, strict=True))]
    timings["temporal_s"] = time.perf_counter() - t2

    durations = np.array(chain.durations_s)
    arrival = np.concatenate([[0.0], np.cumsum(durations)])
    plan_legs = tuple(
        Leg(
            duration_s=leg.duration_s,
            length_m=leg.length_m,
            max_rotor_speed=flown.max_rotor_speed_rad_s,
            max_tracking_error=flown.max_tracking_error_m,
            min_rotor_speed=flown.min_rotor_speed_rad_s,
        )
        for leg, flown in zip(legs, chain.legs, strict=True)
    )
    parameters = _common_parameters(mission, grid, spatial, settings, corridor)
    parameters.update({
        "temporal": {
            "algorithm": "bisection (Algorithm 2), test(T) = simulate one sigma_3 leg from rest; "
                         "then the chain flown as one flight, a failing leg stretched",
            "guess": settings.guess.value,
            "delta_t": settings.delta_t,
            "rate_hz": settings.rate_hz,
            "disturbance_observer_rad_s": settings.disturbance_observer_rad_s,
            "plant": _plant_dict(settings),
            "tests_per_leg": [len(leg.tests) for leg in legs],
            "lower_bounds_s": [leg.lower_bound_s for leg in legs],
            "chain_stretches": list(chain.stretches),
        },
    })
    plan = Plan(
        origin=mission.origin,
        positions_enu=spatial.waypoints_m,
        arrival_times_s=arrival,
        legs=plan_legs,
        control_law=settings.control_law,
        parameters=parameters,
        timings=timings,
        expansions=spatial.search.expansions,
    )
    return MissionPlanning(plan, elevation_map, grid, spatial, tuple(legs), settings)


def _plant_dict(settings: TimingSettings) -> dict | None:
    """The air test(T) flew in, as plan.json records it (None: drag-free, calm)."""
    if settings.plant is None:
        return None
    out = {"drag_n_s_m": settings.plant.linear_drag_n_s_m,
           "wind_m_s": list(settings.plant.wind_m_s)}
    if settings.plant.quadratic_drag_n_s2_m2 > 0.0:
        out["drag_quadratic_n_s2_m2"] = settings.plant.quadratic_drag_n_s2_m2
    return out


def _kinematic_dict(settings: TimingSettings) -> dict:
    """The configured kinematic limits (None = not configured), as plan.json records them."""
    kin = settings.kinematic
    names = ("horizontal_speed_max_m_s", "climb_rate_max_m_s", "descent_rate_max_m_s",
             "tilt_max_deg")
    return {n: None if kin is None else getattr(kin, n) for n in names}


def _tiled_layers(elevation_map, mission):
    """The TiledLayers of a tiled map at the mission's clearance (None for an in-memory map)."""
    if hasattr(elevation_map, "layers"):  # a TiledMap: M only, any clearance
        return elevation_map.layers(mission.safety.clearance_m)
    if hasattr(elevation_map, "window"):  # TiledLayers, clearance checked by _check_map_fits
        return elevation_map
    return None


def _common_parameters(mission, grid: SearchGrid, spatial: SpatialPlan,
                       settings: TimingSettings, corridor=None) -> dict:
    out = {
        "mission": mission.to_dict(),
        "qps": mission.qps.to_dict(),
        "limits": {
            "rotor_speed_max_rad_s": settings.rotor_speed_max_rad_s,
            "tracking_error_max_m": settings.tracking_error_max_m,
            "epsilon_m": mission.safety.epsilon_m,
            "delta_m": mission.safety.delta_m,
            "clearance_m": mission.safety.clearance_m,
            **_kinematic_dict(settings),
        },
        "resolution_m": grid.resolution_m,
        "weight": mission.planner.weight,
        "weighting": mission.planner.weighting.value,
        "max_altitude_agl_m": mission.planner.max_altitude_agl_m,
        "spatial": {
            "start_index": list(spatial.start_index),
            "goal_index": list(spatial.goal_index),
            "grid_path_nodes": len(spatial.grid_path),
            "grid_path_length_m": spatial.search.length_m,
            "nodes_generated": spatial.search.nodes,
            "astar_wall_s": spatial.search.wall_s,
            "waypoints": len(spatial.waypoints_m),
            "path_length_m": spatial.length_m,
            "map_shape": list(grid.shape),
            "map_origin_index": [grid.i0, grid.j0],
        },
    }
    if corridor is not None:
        out["spatial"]["corridor"] = {"width_m": 2 * corridor.half_width_m,
                                      "tiles_read": corridor.tiles_read,
                                      "covers_map": corridor.covers_map}
    return out


def _plan_non_stop(mission, elevation_map, grid: SearchGrid, spatial: SpatialPlan,
                   settings: TimingSettings, timings: dict, t2: float,
                   progress: Progress | None, corridor=None) -> MissionPlanning:
    """The non-stop branch of :func:`plan_mission_detailed` (:mod:`.nonstop`)."""
    from qpsfly.planning.nonstop import CLEARANCE_DT_S, time_non_stop

    ns = time_non_stop(settings, grid, spatial.waypoints_m, mission.frame, progress=progress)
    timings["temporal_s"] = time.perf_counter() - t2
    wp = ns.waypoints_m
    lengths = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    legs = tuple(
        Leg(duration_s=int(ms) / 1000.0, length_m=float(length),
            max_rotor_speed=float(rmax), max_tracking_error=float(err),
            min_rotor_speed=float(rmin))
        for ms, length, rmax, err, rmin in zip(
            ns.durations_ms, lengths, ns.per_leg_max_rotor_speed_rad_s,
            ns.per_leg_max_tracking_error_m, ns.per_leg_min_rotor_speed_rad_s)
    )
    # integer milliseconds summed exactly, then seconds
    arrival = np.concatenate([[0], np.cumsum(ns.durations_ms)]) / 1000.0
    acc = ns.accepted
    lb = ns.allocation.lower_bound
    parameters = _common_parameters(mission, grid, spatial, settings, corridor)
    parameters["temporal"] = {
        "algorithm": "non-stop minimum-snap curve through the wire-quantised waypoints, "
                     "whole-ms durations by allocate_durations, certified by simulating the "
                     "whole curve (rotor, tracking and kinematic limits on the flown state)",
        "rate_hz": settings.rate_hz,
        "settle_s": settings.settle_s,
        "disturbance_observer_rad_s": settings.disturbance_observer_rad_s,
        "plant": _plant_dict(settings),
        "certifications": ns.certifications,
        "allocation_evaluations": ns.allocation.evaluations,
        "inserted_midpoints": ns.inserted,
        "clearance": {"dt_s": CLEARANCE_DT_S, "samples": ns.clearance.samples,
                      "max_deviation_m": ns.clearance.max_deviation_m},
        "lower_bound": {"T_lb_s": lb.T_lb, "T_h_s": lb.T_h, "T_up_s": lb.T_up,
                        "T_down_s": lb.T_down, "ratio": ns.allocation.ratio},
        "flown": {"max_rotor_speed_rad_s": acc.max_rotor_speed_rad_s,
                  "min_rotor_speed_rad_s": acc.min_rotor_speed_rad_s,
                  "max_tracking_error_m": acc.max_tracking_error_m,
                  "max_horizontal_speed_m_s": acc.max_horizontal_speed_m_s,
                  "max_climb_rate_m_s": acc.max_climb_rate_m_s,
                  "max_descent_rate_m_s": acc.max_descent_rate_m_s,
                  "max_tilt_deg": acc.max_tilt_deg},
    }
    plan = Plan(
        origin=mission.origin,
        positions_enu=wp,
        arrival_times_s=arrival,
        legs=legs,
        control_law=settings.control_law,
        parameters=parameters,
        timings=timings,
        expansions=spatial.search.expansions,
        trajectory=TrajectoryKind.NON_STOP,
    )
    return MissionPlanning(plan, elevation_map, grid, spatial, (), settings, ns)
