"""Spatial and temporal planning (the paper's Planning section).

Public API::

    from qpsfly.planning import (plan_mission_detailed, plan_spatial, astar,
                                 astar_reference, connectable, simplify_path, SearchGrid,
                                 Weighting, time_leg, time_legs, TimingSettings, format_table3,
                                 time_non_stop, curve_clearance, NonStopTiming)

Names load lazily so that ``qpsfly --help`` does not import numba.
"""

from __future__ import annotations

import importlib

__all__ = [
    "AStarResult",
    "LegTiming",
    "NonStopTiming",
    "SearchGrid",
    "TimingSettings",
    "Weighting",
    "astar",
    "astar_reference",
    "connectable",
    "curve_clearance",
    "format_table3",
    "plan_mission_detailed",
    "plan_spatial",
    "plot_plan",
    "simplify_path",
    "time_leg",
    "time_legs",
    "time_non_stop",
]

_LAZY = {
    "SearchGrid": "qpsfly.planning.grid",
    "Weighting": "qpsfly.planning.astar",
    "AStarResult": "qpsfly.planning.astar",
    "astar": "qpsfly.planning.astar",
    "astar_reference": "qpsfly.planning.astar_reference",
    "connectable": "qpsfly.planning.simplify",
    "simplify_path": "qpsfly.planning.simplify",
    "TimingSettings": "qpsfly.planning.temporal",
    "LegTiming": "qpsfly.planning.temporal",
    "time_leg": "qpsfly.planning.temporal",
    "time_legs": "qpsfly.planning.temporal",
    "plan_spatial": "qpsfly.planning.planner",
    "plan_mission_detailed": "qpsfly.planning.planner",
    "format_table3": "qpsfly.planning.export",
    "plot_plan": "qpsfly.planning.export",
    "NonStopTiming": "qpsfly.planning.nonstop",
    "curve_clearance": "qpsfly.planning.nonstop",
    "time_non_stop": "qpsfly.planning.nonstop",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'qpsfly.planning' has no attribute {name!r}")
