"""Terrain: LAS/LAZ ingest, the DSM M, its Minkowski expansion M_E, the discrete M_E'.

Public API::

    from qpsfly.terrain import (ElevationMap, TerrainError, build_map, build_mission_map,
                                synthesize_campus)

Names are imported lazily so that ``qpsfly --help`` does not load laspy, pyproj or numba.
"""

from __future__ import annotations

import importlib

from qpsfly.errors import TerrainError

__all__ = [
    "ElevationMap",
    "TerrainError",
    "build_map",
    "build_mission_map",
    "synthesize_campus",
]

_LAZY = {
    "ElevationMap": "qpsfly.terrain.elevation_map",
    "build_map": "qpsfly.terrain.build",
    "build_mission_map": "qpsfly.terrain.build",
    "synthesize_campus": "qpsfly.terrain.synthetic",
}


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'qpsfly.terrain' has no attribute {name!r}")


def __dir__():
    return sorted(__all__)
