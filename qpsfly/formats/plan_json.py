"""``plan.json``: the project's own plan file (layout: :meth:`qpsfly.plan.Plan.to_dict`)."""

from __future__ import annotations

import json
import math
from pathlib import Path

from qpsfly.fileio import write_text_atomic
from qpsfly.plan import Plan, PlanError

__all__ = ["read_plan", "write_plan"]


def write_plan(plan: Plan, path: str | Path) -> None:
    """Write plan.json atomically (a partial file never replaces a good one)."""
    write_text_atomic(path, json.dumps(plan.to_dict(), indent=2, allow_nan=False) + "\n",
                      PlanError, "plan")


def read_plan(path: str | Path) -> Plan:
    """Read plan.json; a one-line :class:`PlanError` on any problem."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise PlanError(f"{path}: plan file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PlanError(f"{path}: cannot read plan ({exc})") from None
    except json.JSONDecodeError as exc:
        raise PlanError(f"{path}: not JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(data, dict):
        raise PlanError(f"{path}: plan must be a JSON object")
    plan = Plan.from_dict(data, where=str(path))
    _check_consistent(plan, data, str(path))
    return plan


#: How far a waypoint's lat/lon/alt may sit from its x/y/z (the file stores both), metres.
_GEODETIC_TOLERANCE_M = 0.01
#: How far a leg's duration_s may differ from its arrival-time difference, seconds.
_DURATION_TOLERANCE_S = 1e-3


def _check_consistent(plan: Plan, data: dict, where: str) -> None:
    """Every number the file carries twice must agree (a hand-edited file may not)."""
    for n, (w, p) in enumerate(zip(data["waypoints"], plan.positions_enu)):
        try:
            lat, lon, alt = (float(w[k]) for k in ("lat", "lon", "alt_amsl"))
        except (KeyError, TypeError, ValueError):
            raise PlanError(f"{where}: waypoint {n}: lat, lon and alt_amsl must be numbers") \
                from None
        if not (math.isfinite(lat) and abs(lat) <= 90 and math.isfinite(lon)
                and abs(lon) <= 180 and math.isfinite(alt)):
            raise PlanError(f"{where}: waypoint {n}: lat/lon/alt_amsl {lat}, {lon}, {alt} "
                            "not finite or out of range")
        x, y, z = plan.frame.geodetic_to_enu(lat, lon, alt)
        off = math.dist((float(x), float(y), float(z)), tuple(p))
        if off > _GEODETIC_TOLERANCE_M:
            raise PlanError(f"{where}: waypoint {n}: lat/lon/alt_amsl is {off:.3g} m from its "
                            "x/y/z (the file disagrees with itself)")
    for n, (leg, d) in enumerate(zip(plan.legs, plan.durations_s)):
        if not (math.isfinite(leg.duration_s) and leg.duration_s > 0
                and abs(leg.duration_s - d) <= _DURATION_TOLERANCE_S):
            raise PlanError(f"{where}: leg {n}: duration_s {leg.duration_s} is not the "
                            f"arrival-time difference {d:.6g} s")
        if not (math.isfinite(leg.length_m) and leg.length_m >= 0):
            raise PlanError(f"{where}: leg {n}: length_m {leg.length_m} is not a length")
