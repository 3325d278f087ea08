"""QGroundControl ``.plan`` files (JSON, fileType "Plan")."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

from qpsfly.formats._mission_file import (
    check_sequence,
    items_of,
    read_mission_text,
    write_mission_file,
)
from qpsfly.frames import deg_to_e7
from qpsfly.plan import Plan
from qpsfly.protocol.enums import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_WAYPOINT,
    MAV_FRAME_GLOBAL_INT,
)
from qpsfly.protocol.mission_items import GLOBAL_FRAMES, MissionCodecError, MissionItem

__all__ = ["read_qgc_plan", "write_qgc_plan"]



def _json_num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def write_qgc_plan(plan_or_items: Plan | Sequence[MissionItem], path: str | Path, **kw) -> None:
    """Write a QGroundControl .plan (JSON, fileType "Plan", version 1, ArduPilot copter).

    Item 0 (home) becomes ``plannedHomePosition``; items 1.. become ``SimpleItem`` entries
    (params[7] = param1..4, lat deg, lon deg, alt; NaN as null). ``kw`` goes to
    :func:`plan_to_items`.
    """
    items = items_of(plan_or_items, kw)
    check_sequence(items, "mission")
    home = items[0]
    if not home.is_global:
        raise MissionCodecError("item 0 (home) must be in a global frame for a .plan file")
    speeds = [it.param2 for it in items
              if it.command == MAV_CMD_DO_CHANGE_SPEED and math.isfinite(it.param2)
              and it.param2 > 0]
    cruise = max(speeds) if speeds else 5.0
    mission_items = []
    for jump_id, it in enumerate(items[1:], start=1):
        if it.is_global:
            p5, p6 = it.x / 1e7, it.y / 1e7
        else:
            p5, p6 = float(it.x), float(it.y)
        mission_items.append(
            {
                "type": "SimpleItem",
                "autoContinue": bool(it.autocontinue),
                "command": it.command,
                "doJumpId": jump_id,
                "frame": it.frame,
                "params": [_json_num(v) for v in (it.param1, it.param2, it.param3,
                                                  it.param4, p5, p6, it.z)],
            }
        )
    doc = {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "qpsfly",
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "rallyPoints": {"points": [], "version": 2},
        "mission": {
            "version": 2,
            "firmwareType": 3,
            "vehicleType": 2,
            "cruiseSpeed": cruise,
            "hoverSpeed": cruise,
            "plannedHomePosition": [home.x / 1e7, home.y / 1e7, home.z],
            "items": mission_items,
        },
    }
    write_mission_file(Path(path), json.dumps(doc, indent=4, allow_nan=False) + "\n")


def read_qgc_plan(path: str | Path) -> list[MissionItem]:
    """Read a QGroundControl .plan into mission items (home from plannedHomePosition).

    Only ``SimpleItem`` entries are supported (complex survey/corridor items are refused).
    Raises :class:`MissionCodecError` naming the file and the problem.
    """
    path = Path(path)
    text = read_mission_text(path, ".plan")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MissionCodecError(f"{path}: not JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        raise MissionCodecError(f"{path}: not a QGroundControl plan (fileType is not 'Plan')")
    mission = doc.get("mission")
    if not isinstance(mission, dict):
        raise MissionCodecError(f"{path}: no 'mission' object")
    home = mission.get("plannedHomePosition")
    if (not isinstance(home, list) or len(home) != 3
            or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in home)):
        raise MissionCodecError(f"{path}: plannedHomePosition must be [lat, lon, alt]")
    if abs(home[0]) > 90 or abs(home[1]) > 180:
        raise MissionCodecError(f"{path}: plannedHomePosition out of range")
    items = [  # home: the current item, as plan_to_items writes it
        MissionItem(0, MAV_FRAME_GLOBAL_INT, MAV_CMD_NAV_WAYPOINT, 1, 1, 0.0, 0.0, 0.0, 0.0,
                    int(deg_to_e7(home[0])), int(deg_to_e7(home[1])), float(home[2]))
    ]
    entries = mission.get("items")
    if not isinstance(entries, list):
        raise MissionCodecError(f"{path}: mission.items must be a list")
    for k, entry in enumerate(entries):
        where = f"{path}: mission item {k}"
        if not isinstance(entry, dict):
            raise MissionCodecError(f"{where} is not an object")
        if entry.get("type") != "SimpleItem":
            raise MissionCodecError(f"{where}: type {entry.get('type')!r} unsupported "
                                    "(only SimpleItem)")
        try:
            command = int(entry["command"])
            frame = int(entry["frame"])
            params = entry["params"]
            if not isinstance(params, list) or len(params) != 7:
                raise ValueError("params must be a list of 7 numbers")
            vals = [math.nan if v is None else float(v) for v in params]
            autocontinue = int(bool(entry.get("autoContinue", True)))
        except (KeyError, TypeError, ValueError) as exc:
            raise MissionCodecError(f"{where}: malformed ({exc})") from None
        p5, p6, z = vals[4], vals[5], vals[6]
        if frame in GLOBAL_FRAMES:
            if not (math.isfinite(p5) and math.isfinite(p6)) or abs(p5) > 90 or abs(p6) > 180:
                raise MissionCodecError(f"{where}: latitude/longitude missing or out of range")
            x, y = int(deg_to_e7(p5)), int(deg_to_e7(p6))
        else:
            x = round(p5) if math.isfinite(p5) else 0
            y = round(p6) if math.isfinite(p6) else 0
        if not math.isfinite(z):
            z = 0.0
        try:
            items.append(MissionItem(len(items), frame, command, 0, autocontinue,
                                     vals[0], vals[1], vals[2], vals[3], x, y, z))
        except MissionCodecError as exc:
            raise MissionCodecError(f"{where}: {exc}") from None
    return items
