"""QGroundControl ``.plan`` files (JSON, fileType "Plan"): mission, geofence, rally points.

The keys are QGroundControl's (``PlanMasterController``, ``MissionController``,
``SimpleMissionItem``, ``GeoFenceController``, ``RallyPointController``):

* ``mission``: ``version`` 2, ``firmwareType`` (3 = ArduPilot), ``vehicleType`` (2 =
  quadrotor), ``cruiseSpeed`` / ``hoverSpeed`` (m/s), ``globalPlanAltitudeMode``,
  ``plannedHomePosition`` [lat, lon, alt AMSL] and ``items``. A ``SimpleItem`` has
  ``command``, ``frame``, ``params`` (param1..4, lat, lon, alt; NaN as null), ``autoContinue``,
  ``doJumpId`` and, for items with a coordinate, ``AltitudeMode`` / ``Altitude`` /
  ``AMSLAltAboveTerrain``. ``ComplexItem`` entries (survey, corridor scan) carry their
  expanded items in ``TransectStyleComplexItem.Items``; those are read, the rest (structure
  scan, landing patterns) are refused.
* ``geoFence``: ``version`` 2, ``circles`` [{``circle`` {``center`` [lat, lon],
  ``radius``}, ``inclusion``, ``version``}], ``polygons`` [{``polygon`` [[lat, lon], ...],
  ``inclusion``, ``version``}], optional ``breachReturn`` [lat, lon, alt].
* ``rallyPoints``: ``version`` 2, ``points`` [[lat, lon, alt above home], ...].

QGC's altitude modes (``AltitudeMode``, QGC's AltMode enum) and the frames it writes:

====================  ==========================================================
1 Relative            frame 3 (GLOBAL_RELATIVE_ALT), param7 = Altitude above home
2 Absolute            frame 0 (GLOBAL), param7 = Altitude AMSL
3 CalcAboveTerrain    frame 0, param7 = AMSLAltAboveTerrain (terrain + Altitude),
                      which QGC computes from its terrain data (null until it has)
4 TerrainFrame        frame 10 (GLOBAL_TERRAIN_ALT), param7 = Altitude above terrain
====================  ==========================================================

0 (Mixed) is only a plan-wide value, 5 (None) is for items without altitude.

The reader never invents an altitude: a coordinate item whose altitude it cannot resolve
(CalcAboveTerrain with a null AMSLAltAboveTerrain, a null param7, a frame that contradicts
the item's AltitudeMode) is refused in one line. Items the vehicle may refuse (e.g. a
terrain-frame waypoint) are read as they are and left to the vehicle.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import Any

from qpsfly.formats._mission_file import (
    check_sequence,
    items_of,
    read_mission_text,
    write_mission_file,
)
from qpsfly.frames import deg_to_e7
from qpsfly.plan import Plan
from qpsfly.protocol.enums import (
    MAV_CMD_NAV_WAYPOINT,
    MAV_FRAME_GLOBAL,
    MAV_FRAME_GLOBAL_INT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    MAV_FRAME_GLOBAL_TERRAIN_ALT,
    MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
    mavlink,
)
from qpsfly.protocol.fence import (
    Fence,
    FenceCircle,
    FenceError,
    FencePolygon,
    FenceZone,
    RallyPoint,
)
from qpsfly.protocol.mission_items import (
    ABSOLUTE_ALT_FRAMES,
    GLOBAL_FRAMES,
    RELATIVE_ALT_FRAMES,
    MissionCodecError,
    MissionItem,
)

__all__ = [
    "DEFAULT_SPEED_M_S",
    "QGC_FRAME",
    "AltitudeMode",
    "QgcPlan",
    "load_qgc_plan",
    "read_qgc_plan",
    "write_qgc_plan",
]

#: cruiseSpeed / hoverSpeed written when no speed limit is given: ArduCopter's default
#: WPNAV_SPEED (1000 cm/s). QGC uses them only for its time estimates and, when it opens
#: the file offline, copies them into its settings; the vehicle never sees them.
DEFAULT_SPEED_M_S = 10.0

#: The frame QGC writes for each global frame: the vehicle treats GLOBAL and GLOBAL_INT
#: alike, and QGC labels anything but 0 / 3 / 10 as AMSL.
QGC_FRAME = {
    MAV_FRAME_GLOBAL: MAV_FRAME_GLOBAL,
    MAV_FRAME_GLOBAL_INT: MAV_FRAME_GLOBAL,
    MAV_FRAME_GLOBAL_RELATIVE_ALT: MAV_FRAME_GLOBAL_RELATIVE_ALT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: MAV_FRAME_GLOBAL_RELATIVE_ALT,
    MAV_FRAME_GLOBAL_TERRAIN_ALT: MAV_FRAME_GLOBAL_TERRAIN_ALT,
    MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: MAV_FRAME_GLOBAL_TERRAIN_ALT,
}
_TERRAIN_FRAMES = frozenset({MAV_FRAME_GLOBAL_TERRAIN_ALT, MAV_FRAME_GLOBAL_TERRAIN_ALT_INT})
_DO_JUMP = mavlink.MAV_CMD_DO_JUMP
#: Complex items whose expanded items QGC saves with them.
_EXPANDABLE = ("survey", "CorridorScan")


class AltitudeMode(IntEnum):
    """QGroundControl's AltMode (``AltitudeMode`` and ``globalPlanAltitudeMode`` keys)."""

    MIXED = 0
    RELATIVE = 1
    ABSOLUTE = 2
    CALC_ABOVE_TERRAIN = 3
    TERRAIN_FRAME = 4
    NONE = 5


#: The frames each per-item altitude mode goes with (QGC's own, then the _INT twin).
_MODE_FRAMES = {
    AltitudeMode.RELATIVE: RELATIVE_ALT_FRAMES,
    AltitudeMode.ABSOLUTE: ABSOLUTE_ALT_FRAMES,
    AltitudeMode.CALC_ABOVE_TERRAIN: ABSOLUTE_ALT_FRAMES,
    AltitudeMode.TERRAIN_FRAME: _TERRAIN_FRAMES,
}


def _mode_of_frame(frame: int) -> AltitudeMode | None:
    if frame in RELATIVE_ALT_FRAMES:
        return AltitudeMode.RELATIVE
    if frame in ABSOLUTE_ALT_FRAMES:
        return AltitudeMode.ABSOLUTE
    if frame in _TERRAIN_FRAMES:
        return AltitudeMode.TERRAIN_FRAME
    return None


@dataclass(frozen=True)
class QgcPlan:
    """Everything a ``.plan`` holds that qpsfly carries.

    Attributes
    ----------
    items : tuple of MissionItem
        The mission, item 0 = home (from ``plannedHomePosition``).
    fence : Fence
        The geofence (no ceiling: a .plan has none).
    rally : tuple of RallyPoint
    cruise_speed_m_s, hover_speed_m_s : float or None
        QGC's planning speeds (None when the file has none).
    altitude_mode : AltitudeMode or None
        ``globalPlanAltitudeMode`` (None when absent).
    """

    items: tuple[MissionItem, ...]
    fence: Fence = field(default_factory=Fence)
    rally: tuple[RallyPoint, ...] = ()
    cruise_speed_m_s: float | None = None
    hover_speed_m_s: float | None = None
    altitude_mode: AltitudeMode | None = None


# -- writing ------------------------------------------------------------------------------


def _json_num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _speed(value: float | None, name: str) -> float:
    if value is None:
        return DEFAULT_SPEED_M_S
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise MissionCodecError(f"{name} must be > 0 m/s, got {value!r}")
    return v


def _simple_item(it: MissionItem, jump_id: int) -> dict[str, Any]:
    frame = QGC_FRAME.get(it.frame, it.frame)
    if it.is_global:
        p5, p6 = it.x / 1e7, it.y / 1e7
    else:
        p5, p6 = float(it.x), float(it.y)
    entry: dict[str, Any] = {}
    mode = _mode_of_frame(it.frame)
    if mode is not None:
        # what SimpleMissionItem saves for an item with a coordinate
        entry["AMSLAltAboveTerrain"] = None
        entry["Altitude"] = _json_num(it.z)
        entry["AltitudeMode"] = int(mode)
    entry.update({
        "autoContinue": bool(it.autocontinue),
        "command": it.command,
        "doJumpId": jump_id,
        "frame": frame,
        "params": [_json_num(v) for v in (it.param1, it.param2, it.param3, it.param4,
                                          p5, p6, it.z)],
        "type": "SimpleItem",
    })
    return entry


def _fence_json(fence: Fence) -> dict[str, Any]:
    if fence.ceiling_m is not None:
        raise FenceError(
            f"the fence ceiling ({fence.ceiling_m:g} m AMSL) has no place in a .plan file "
            "(QGC keeps it as the vehicle's FENCE_ALT_MAX parameter)")
    doc: dict[str, Any] = {
        "circles": [{"circle": {"center": list(c.center_deg), "radius": c.radius_m},
                     "inclusion": c.zone is FenceZone.INCLUSION, "version": 1}
                    for c in fence.circles],
        "polygons": [{"inclusion": p.zone is FenceZone.INCLUSION,
                      "polygon": [list(v) for v in p.vertices_deg], "version": 1}
                     for p in fence.polygons],
        "version": 2,
    }
    if fence.breach_return is not None:
        b = fence.breach_return
        doc["breachReturn"] = [b.lat_deg, b.lon_deg, b.alt_m]
    return doc


def write_qgc_plan(
    plan_or_items: Plan | Sequence[MissionItem] | QgcPlan,
    path: str | Path,
    *,
    fence: Fence | None = None,
    rally: Sequence[RallyPoint] | None = None,
    cruise_speed_m_s: float | None = None,
    hover_speed_m_s: float | None = None,
    **kw,
) -> None:
    """Write a QGroundControl .plan (fileType "Plan", version 1, ArduPilot quadrotor).

    Item 0 (home) becomes ``plannedHomePosition``; items 1.. become ``SimpleItem`` entries
    as QGC writes them: global frames as 0 / 3 / 10 with AltitudeMode 2 / 1 / 4 and
    ``Altitude`` = param7, ``doJumpId`` = seq (QGC's numbering, home = 0).

    Parameters
    ----------
    plan_or_items : Plan, sequence of MissionItem or QgcPlan
        A Plan is encoded with :func:`plan_to_items` (``kw`` goes there); a QgcPlan brings
        its fence, rally points and speeds (the keyword arguments override them).
    path : path
    fence : Fence, optional
        Written to ``geoFence``; a fence with a ceiling is refused (a .plan has no place for
        it).
    rally : sequence of RallyPoint, optional
        Written to ``rallyPoints`` (altitude above home, as QGC keeps it).
    cruise_speed_m_s, hover_speed_m_s : float, optional
        The mission's speed limit, m/s, when it has one; default
        :data:`DEFAULT_SPEED_M_S` (ArduCopter's WPNAV_SPEED).
    """
    if isinstance(plan_or_items, QgcPlan):
        doc_plan = plan_or_items
        plan_or_items = list(doc_plan.items)
        fence = doc_plan.fence if fence is None else fence
        rally = doc_plan.rally if rally is None else rally
        cruise_speed_m_s = (doc_plan.cruise_speed_m_s if cruise_speed_m_s is None
                            else cruise_speed_m_s)
        hover_speed_m_s = doc_plan.hover_speed_m_s if hover_speed_m_s is None \
            else hover_speed_m_s
    items = items_of(plan_or_items, kw)
    check_sequence(items, "mission")
    home = items[0]
    if not home.is_global:
        raise MissionCodecError("item 0 (home) must be in a global frame for a .plan file")
    fence = Fence() if fence is None else fence
    rally = () if rally is None else tuple(rally)
    for p in rally:
        if not isinstance(p, RallyPoint):
            raise FenceError(f"rally: {type(p).__name__} is not a RallyPoint")
    mission_items = [_simple_item(it, jump_id) for jump_id, it in enumerate(items[1:], 1)]
    modes = {e["AltitudeMode"] for e in mission_items if "AltitudeMode" in e}
    doc = {
        "fileType": "Plan",
        "geoFence": _fence_json(fence),
        "groundStation": "qpsfly",
        "mission": {
            "cruiseSpeed": _speed(cruise_speed_m_s, "cruise speed"),
            "firmwareType": 3,
            "globalPlanAltitudeMode": modes.pop() if len(modes) == 1 else
            int(AltitudeMode.MIXED),
            "hoverSpeed": _speed(hover_speed_m_s, "hover speed"),
            "items": mission_items,
            "plannedHomePosition": [home.x / 1e7, home.y / 1e7, home.z],
            "vehicleType": 2,
            "version": 2,
        },
        "rallyPoints": {"points": [[p.lat_deg, p.lon_deg, p.alt_m] for p in rally],
                        "version": 2},
        "version": 1,
    }
    write_mission_file(Path(path), json.dumps(doc, indent=4, allow_nan=False) + "\n")


# -- reading ------------------------------------------------------------------------------


def _number(v: Any) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float))


def _opt_num(v: Any, where: str, name: str) -> float:
    """A JSON number or null (NaN, as QGC writes it)."""
    if v is None:
        return math.nan
    if not _number(v):
        raise MissionCodecError(f"{where}: {name} must be a number or null, got {v!r}")
    return float(v)


def _item_from_json(entry: Any, seq: int, where: str) -> MissionItem:
    """One SimpleItem (or one item of a complex item's expansion) -> MissionItem."""
    if not isinstance(entry, dict):
        raise MissionCodecError(f"{where} is not an object")
    try:
        command = int(entry["command"])
        frame = int(entry["frame"])
        params = entry["params"]
        if not isinstance(params, list) or len(params) != 7:
            raise ValueError("params must be a list of 7 numbers")
        vals = [_opt_num(v, where, f"param{i + 1}") for i, v in enumerate(params)]
        autocontinue = int(bool(entry.get("autoContinue", True)))
    except (KeyError, TypeError, ValueError) as exc:
        raise MissionCodecError(f"{where}: malformed ({exc})") from None
    p5, p6, p7 = vals[4], vals[5], vals[6]
    if frame in GLOBAL_FRAMES:
        if not (math.isfinite(p5) and math.isfinite(p6)) or abs(p5) > 90 or abs(p6) > 180:
            raise MissionCodecError(f"{where}: latitude/longitude missing or out of range")
        x, y = int(deg_to_e7(p5)), int(deg_to_e7(p6))
        z = _altitude(entry, frame, p7, where)
    else:
        # no coordinate: unused params are null or 0, both sent as 0
        x = round(p5) if math.isfinite(p5) else 0
        y = round(p6) if math.isfinite(p6) else 0
        z = p7 if math.isfinite(p7) else 0.0
    try:
        return MissionItem(seq, frame, command, 0, autocontinue,
                           vals[0], vals[1], vals[2], vals[3], x, y, z)
    except MissionCodecError as exc:
        raise MissionCodecError(f"{where}: {exc}") from None


def _altitude(entry: dict, frame: int, p7: float, where: str) -> float:
    """The altitude of a coordinate item, resolved as QGC resolves it, or a refusal."""
    keys = ("AltitudeMode", "Altitude", "AMSLAltAboveTerrain")
    present = [k for k in keys if k in entry]
    if not present:  # a raw item (older QGC, a complex item's expansion): param7 as is
        if not math.isfinite(p7):
            raise MissionCodecError(f"{where}: altitude (param7) is null")
        return p7
    if len(present) != 3:
        missing = [k for k in keys if k not in entry]
        raise MissionCodecError(f"{where}: {missing[0]} missing (QGC writes AltitudeMode, "
                                "Altitude and AMSLAltAboveTerrain together)")
    raw_mode = entry["AltitudeMode"]
    if not (_number(raw_mode) and raw_mode in {int(m) for m in AltitudeMode}):
        raise MissionCodecError(f"{where}: AltitudeMode {raw_mode!r} is not one of QGC's 0..5")
    mode = AltitudeMode(int(raw_mode))
    altitude = _opt_num(entry["Altitude"], where, "Altitude")
    amsl_above_terrain = _opt_num(entry["AMSLAltAboveTerrain"], where, "AMSLAltAboveTerrain")
    if mode not in _MODE_FRAMES:
        raise MissionCodecError(f"{where}: AltitudeMode {int(mode)} ({mode.name.lower()}) "
                                "gives a coordinate item no altitude")
    if frame not in _MODE_FRAMES[mode]:
        raise MissionCodecError(f"{where}: frame {frame} contradicts AltitudeMode "
                                f"{int(mode)} ({mode.name.lower()})")
    if mode is AltitudeMode.CALC_ABOVE_TERRAIN:
        if not math.isfinite(amsl_above_terrain):
            raise MissionCodecError(
                f"{where}: AltitudeMode 3 (calc. above terrain) with AMSLAltAboveTerrain "
                "null: QGC had no terrain height here, so the AMSL altitude is unknown")
        if math.isfinite(p7) and abs(p7 - amsl_above_terrain) > 1e-3:
            raise MissionCodecError(f"{where}: param7 {p7:g} m and AMSLAltAboveTerrain "
                                    f"{amsl_above_terrain:g} m disagree")
        return amsl_above_terrain
    if not math.isfinite(p7):
        raise MissionCodecError(f"{where}: altitude (param7) is null")
    if math.isfinite(altitude) and abs(altitude - p7) > 1e-3:
        raise MissionCodecError(f"{where}: Altitude {altitude:g} m and param7 {p7:g} m disagree")
    return p7


def _expand_complex(entry: dict, where: str) -> list:
    kind = entry.get("complexItemType")
    if kind in _EXPANDABLE:
        transect = entry.get("TransectStyleComplexItem")
        expanded = transect.get("Items") if isinstance(transect, dict) else None
        if isinstance(expanded, list) and expanded:
            return expanded
        raise MissionCodecError(f"{where}: complex item {kind!r} without its expanded items "
                                "(TransectStyleComplexItem.Items); re-save it with QGC 4")
    raise MissionCodecError(f"{where}: complex item {kind!r} cannot be expanded here "
                            "(qpsfly reads survey and CorridorScan items); convert it to "
                            "waypoints in QGC")


def _latlon(v: Any, n: int, where: str) -> list[float]:
    if not (isinstance(v, list) and len(v) == n and all(_number(c) for c in v)):
        raise MissionCodecError(f"{where}: must be a list of {n} numbers, got {v!r}")
    return [float(c) for c in v]


def _read_fence(doc: dict, where: str) -> Fence:
    raw = doc.get("geoFence")
    if raw is None:
        return Fence()
    if not isinstance(raw, dict):
        raise MissionCodecError(f"{where}: geoFence must be an object")
    if raw.get("version", 1) == 1 and not raw.get("circles") and not raw.get("polygons"):
        return Fence()  # QGC ignores version 1 fences too; an empty one carries nothing
    if raw.get("version") != 2:
        raise MissionCodecError(f"{where}: geoFence version {raw.get('version')!r} "
                                "unsupported (QGC writes 2)")
    circles, polygons = raw.get("circles", []), raw.get("polygons", [])
    if not isinstance(circles, list) or not isinstance(polygons, list):
        raise MissionCodecError(f"{where}: geoFence circles/polygons must be lists")
    try:
        out_p = []
        for k, p in enumerate(polygons):
            w = f"{where}: geoFence polygon {k}"
            if not isinstance(p, dict) or not isinstance(p.get("inclusion"), bool) or \
                    not isinstance(p.get("polygon"), list):
                raise MissionCodecError(f"{w}: needs 'polygon' and 'inclusion'")
            zone = FenceZone.INCLUSION if p["inclusion"] else FenceZone.EXCLUSION
            verts = tuple(tuple(_latlon(v, 2, f"{w} vertex")) for v in p["polygon"])
            try:
                out_p.append(FencePolygon(verts, zone))
            except FenceError as exc:
                raise MissionCodecError(f"{w}: {exc}") from None
        out_c = []
        for k, c in enumerate(circles):
            w = f"{where}: geoFence circle {k}"
            body = c.get("circle") if isinstance(c, dict) else None
            if not isinstance(body, dict) or not isinstance(c.get("inclusion"), bool) or \
                    not _number(body.get("radius")):
                raise MissionCodecError(f"{w}: needs circle {{center, radius}} and inclusion")
            zone = FenceZone.INCLUSION if c["inclusion"] else FenceZone.EXCLUSION
            center = _latlon(body.get("center"), 2, f"{w} center")
            try:
                out_c.append(FenceCircle((center[0], center[1]), body["radius"], zone))
            except FenceError as exc:
                raise MissionCodecError(f"{w}: {exc}") from None
        breach = None
        if "breachReturn" in raw:
            lat, lon, alt = _latlon(raw["breachReturn"], 3, f"{where}: geoFence breachReturn")
            breach = RallyPoint(lat, lon, alt)
        return Fence(tuple(out_p), tuple(out_c), None, breach)
    except FenceError as exc:
        raise MissionCodecError(f"{where}: geoFence: {exc}") from None


def _read_rally(doc: dict, where: str) -> tuple[RallyPoint, ...]:
    raw = doc.get("rallyPoints")
    if raw is None:
        return ()
    if not isinstance(raw, dict) or not isinstance(raw.get("points", []), list):
        raise MissionCodecError(f"{where}: rallyPoints must be an object with a points list")
    points = raw.get("points", [])
    if points and raw.get("version") != 2:
        raise MissionCodecError(f"{where}: rallyPoints version {raw.get('version')!r} "
                                "unsupported (QGC writes 2)")
    out = []
    for k, p in enumerate(points):
        w = f"{where}: rally point {k}"
        lat, lon, alt = _latlon(p, 3, w)
        try:
            out.append(RallyPoint(lat, lon, alt))
        except FenceError as exc:
            raise MissionCodecError(f"{w}: {exc}") from None
    return tuple(out)


def _speed_key(mission: dict, name: str, where: str) -> float | None:
    v = mission.get(name)
    if v is None:
        return None
    if not (_number(v) and math.isfinite(v) and v > 0):
        raise MissionCodecError(f"{where}: mission.{name} must be > 0 m/s, got {v!r}")
    return float(v)


def load_qgc_plan(path: str | Path) -> QgcPlan:
    """Read a QGroundControl .plan: mission items (home from plannedHomePosition), geofence,
    rally points and planning speeds.

    Raises :class:`MissionCodecError` naming the file, the item and the problem (one line).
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
            or not all(_number(v) and math.isfinite(v) for v in home)):
        raise MissionCodecError(f"{path}: plannedHomePosition must be [lat, lon, alt]")
    if abs(home[0]) > 90 or abs(home[1]) > 180:
        raise MissionCodecError(f"{path}: plannedHomePosition out of range")
    global_mode = mission.get("globalPlanAltitudeMode")
    if global_mode is not None:
        if not (_number(global_mode) and global_mode in {int(m) for m in AltitudeMode}):
            raise MissionCodecError(f"{path}: globalPlanAltitudeMode {global_mode!r} is not "
                                    "one of QGC's 0..5")
        global_mode = AltitudeMode(int(global_mode))
    items = [  # home: the current item in the frame QGC uploads it in
        MissionItem(0, MAV_FRAME_GLOBAL, MAV_CMD_NAV_WAYPOINT, 1, 1, 0.0, 0.0, 0.0, 0.0,
                    int(deg_to_e7(home[0])), int(deg_to_e7(home[1])), float(home[2]))
    ]
    entries = mission.get("items")
    if not isinstance(entries, list):
        raise MissionCodecError(f"{path}: mission.items must be a list")
    jump_ids: list[tuple[int, Any]] = []
    for k, entry in enumerate(entries):
        where = f"{path}: mission item {k}"
        if not isinstance(entry, dict):
            raise MissionCodecError(f"{where} is not an object")
        kind = entry.get("type")
        if kind == "SimpleItem":
            raw_items = [entry]
        elif kind == "ComplexItem":
            raw_items = _expand_complex(entry, where)
        else:
            raise MissionCodecError(f"{where}: type {kind!r} unsupported "
                                    "(SimpleItem or ComplexItem)")
        for n, raw in enumerate(raw_items):
            w = where if kind == "SimpleItem" else f"{where} ({entry['complexItemType']} " \
                f"item {n})"
            item = _item_from_json(raw, len(items), w)
            jump_ids.append((item.seq, raw.get("doJumpId") if isinstance(raw, dict) else None))
            items.append(item)
    if any(it.command == _DO_JUMP for it in items):
        # QGC numbers doJumpId like the uploaded seq (home 0); DO_JUMP param1 refers to it
        for seq, jid in jump_ids:
            if jid is not None and jid != seq:
                raise MissionCodecError(f"{path}: mission item with doJumpId {jid!r} is "
                                        f"item {seq}: DO_JUMP targets would be wrong")
    return QgcPlan(
        items=tuple(items),
        fence=_read_fence(doc, str(path)),
        rally=_read_rally(doc, str(path)),
        cruise_speed_m_s=_speed_key(mission, "cruiseSpeed", str(path)),
        hover_speed_m_s=_speed_key(mission, "hoverSpeed", str(path)),
        altitude_mode=global_mode,
    )


def read_qgc_plan(path: str | Path) -> list[MissionItem]:
    """The mission items of a .plan (see :func:`load_qgc_plan` for fence and rally)."""
    return list(load_qgc_plan(path).items)
