"""The planning pipeline: mission file -> elevation map -> plan.

The one place where terrain building and planning meet; the domain packages below
(:mod:`qpsfly.terrain`, :mod:`qpsfly.planning`) do not know of each other's inputs.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

from qpsfly.plan import Plan
from qpsfly.planning.planner import MissionPlanning, plan_mission_detailed
from qpsfly.terrain.build import build_mission_map
from qpsfly.terrain.tiled import TiledMap, is_tiled_path

__all__ = ["plan_mission", "run_planning"]

#: progress(stage, fraction), the convention of every long-running stage.
Progress = Callable[[str, float], None]


def run_planning(
    mission,
    *,
    elevation_map=None,
    progress: Progress | None = None,
    workers: int = 2,
    timing_overrides: dict | None = None,
) -> MissionPlanning:
    """Plan ``mission``, building its elevation map first unless one is given.

    Parameters
    ----------
    mission : qpsfly.mission.Mission
    elevation_map : qpsfly.terrain.ElevationMap or qpsfly.terrain.tiled.TiledMap, optional
        A map built before (``plan.timings["terrain_s"]`` is then 0). Without one, a
        mission whose ``[terrain] files`` is one map.tif plans from it (read in a corridor,
        never whole); other terrain is built into memory from its LIDAR.
    progress : callable(stage: str, fraction: float), optional
        Terrain stages, A* chunks and one call per timed leg.
    workers : int
        Processes for the leg timing.
    timing_overrides : dict, optional
        Fields of :class:`qpsfly.planning.temporal.TimingSettings` to replace.

    Returns
    -------
    MissionPlanning
    """
    terrain_s = 0.0
    files = mission.terrain.files
    if elevation_map is None and len(files) == 1 and is_tiled_path(files[0]):
        elevation_map = TiledMap.open(files[0])
    if elevation_map is None:
        t0 = time.perf_counter()
        elevation_map = build_mission_map(mission, progress=progress)
        terrain_s = time.perf_counter() - t0
    result = plan_mission_detailed(mission, elevation_map, progress=progress, workers=workers,
                                   timing_overrides=timing_overrides)
    if terrain_s:
        plan = dataclasses.replace(result.plan,
                                   timings={**result.plan.timings, "terrain_s": terrain_s})
        result = dataclasses.replace(result, plan=plan)
    return result


def plan_mission(mission, **kwargs) -> Plan:
    """:func:`run_planning`, returning only the Plan."""
    return run_planning(mission, **kwargs).plan
