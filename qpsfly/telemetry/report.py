"""Flight report: the paper's figures plus tracking error, and planned vs flown arrivals.

PNG files (matplotlib, Agg backend): ``path3d.png`` (3D path over the DSM, from ``--map`` or
/terrain/grid; drawn in the map's frame, the samples re-expressed through WGS84 when the
map's origin is not the log's), ``rotor_speeds.png`` (with the s_max line), ``position.png`` (flown and
reference x, y, z), ``tracking_error.png`` (with the delta line), ``limits.png``
(horizontal speed, vertical speed and tilt from /vehicle/state, the quantities of the
check's limit rows, with each configured limit's line); ``summary.md`` and
``summary.json`` (per waypoint: planned and flown arrival after mission start, difference,
distance, how the arrival was found; per kinematic limit: the largest flown value and the
limit, null when not configured).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from qpsfly import figures
from qpsfly.errors import LogError
from qpsfly.figures import FigureError
from qpsfly.telemetry.check import (
    KINEMATIC_LIMIT_NAMES,
    CheckLimits,
    TerrainBoxes,
    WaypointArrival,
    flown_kinematics,
    planned_waypoints,
    waypoint_arrivals,
)
from qpsfly.telemetry.reader import FlightLogData
from qpsfly.telemetry.records import (
    RotorSpeedsRecord,
    SetpointStateRecord,
    TrackingErrorRecord,
    VehicleStateRecord,
    field_names,
)

__all__ = ["ReportResult", "write_report"]

_STATE = field_names(VehicleStateRecord)
_SETPOINT = field_names(SetpointStateRecord)
_ROTORS = field_names(RotorSpeedsRecord)
_TRACK = field_names(TrackingErrorRecord)


@dataclass(frozen=True)
class ReportResult:
    files: tuple[Path, ...]
    arrivals: tuple[WaypointArrival, ...]
    summary_markdown: str


def _summary_markdown(log: FlightLogData, arrivals: list[WaypointArrival]) -> str:
    lines = [f"# Flight summary: {log.path.name}", ""]
    if log.recovery is not None:
        lines += [f"Recovered log: {log.recovery.describe()}", ""]
    if not arrivals:
        lines.append("No plan in the log (and none given): no arrival table.")
        return "\n".join(lines) + "\n"
    lines += [
        "| waypoint | seq | planned t (s) | flown t (s) | difference (s) | distance (m) | from |",
        "|---:|---:|---:|---:|---:|---:|---|",
    ]
    for a in arrivals:
        flown = "-" if a.flown_t_s is None else f"{a.flown_t_s:.3f}"
        diff = "-" if a.time_error_s is None else f"{a.time_error_s:+.3f}"
        dist = "-" if not math.isfinite(a.distance_m) else f"{a.distance_m:.3f}"
        seq = "-" if a.waypoint.seq is None else str(a.waypoint.seq)
        lines.append(f"| {a.waypoint.index} | {seq} | {a.planned_t_s:.3f} | {flown} | {diff} "
                     f"| {dist} | {a.source} |")
    return "\n".join(lines) + "\n"


def write_report(
    log: FlightLogData,
    out_dir: str | Path,
    *,
    plan: Any | None = None,
    terrain: TerrainBoxes | None = None,
) -> ReportResult:
    """Write figures and the arrival summary for one log into ``out_dir``."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"{out}: cannot create report directory ({exc.strerror or exc})") \
            from None
    state = log.get(VehicleStateRecord.TOPIC)
    if state is None or not len(state):
        raise LogError(f"{log.path}: no /vehicle/state samples to report on")
    limits = CheckLimits.from_log(log, plan)  # as qpsfly check: the plan's, else the log's
    t = state.t_s
    pos = state.field(_STATE.position_m)
    files: list[Path] = []

    if terrain is None and log.has_topic("/terrain/grid") and len(log.topic("/terrain/grid")):
        terrain = TerrainBoxes.from_grid_message(log.topic("/terrain/grid").messages[-1])
    wps, start_ns, _ = planned_waypoints(log, plan)
    arrivals = waypoint_arrivals(log, wps, start_ns) if wps else []

    rotors = log.get(RotorSpeedsRecord.TOPIC)
    setpoint = log.get(SetpointStateRecord.TOPIC)
    track = log.get(TrackingErrorRecord.TOPIC)
    wp_pos = np.array([p.position_m for p in wps]) if wps else None
    # the 3D path is drawn in the map's frame: a map with another origin than the log's
    # gets the samples and waypoints re-expressed through WGS84, as qpsfly check does
    path_m, path_wps, path_title = pos, wp_pos, "Path over terrain"
    if terrain is not None:
        placed, how = terrain.points_from_log(log, pos)
        if placed is None:
            terrain, path_title = None, f"Path ({how})"
        elif how:
            path_m = placed
            path_title = (f"Path over terrain, in the map's frame (origin "
                          f"{terrain.origin.lat_deg:.6f}, {terrain.origin.lon_deg:.6f})")
            if wp_pos is not None:
                path_wps = terrain.points_from_log(log, wp_pos)[0]
    try:
        files.append(figures.path_over_terrain(path_m, out / "path3d.png",
                                               waypoints_m=path_wps, elevation_map=terrain,
                                               title=path_title))
        files.append(figures.rotor_speeds(
            rotors.t_s if rotors is not None else [], rotors.field(_ROTORS.speeds_rad_s)
            if rotors is not None and len(rotors) else np.empty((0, 4)),
            out / "rotor_speeds.png", rotor_speed_max_rad_s=limits.rotor_speed_max_rad_s))
        has_ref = setpoint is not None and len(setpoint)
        files.append(figures.position_vs_time(
            t, pos, out / "position.png",
            reference_t_s=setpoint.t_s if has_ref else None,
            reference_m=setpoint.field(_SETPOINT.position_m) if has_ref else None))
        files.append(figures.tracking_error(
            track.t_s if track is not None else [],
            track.field(_TRACK.norm_m) if track is not None and len(track) else [],
            out / "tracking_error.png", tracking_error_max_m=limits.tracking_error_max_m))
        kin = flown_kinematics(log)
        if kin is not None:
            values = kin[1]
            files.append(figures.kinematics_vs_limits(
                kin[0] / 1e9, values["horizontal_speed_max_m_s"],
                values["climb_rate_max_m_s"], values["tilt_max_deg"], out / "limits.png",
                **{k: getattr(limits, k) for k in KINEMATIC_LIMIT_NAMES}))
    except FigureError as exc:
        raise LogError(str(exc)) from None
    kinematics = {}
    if kin is not None:
        for k in KINEMATIC_LIMIT_NAMES:
            finite = kin[1][k][np.isfinite(kin[1][k])]
            kinematics[k] = {"max": max(0.0, float(finite.max())) if finite.size else None,
                             "limit": getattr(limits, k)}

    md = _summary_markdown(log, arrivals)
    (out / "summary.md").write_text(md)
    files.append(out / "summary.md")
    summary = {
        "file": str(log.path),
        "recovery": None if log.recovery is None else log.recovery.to_dict(),
        "duration_s": float(t[-1] - t[0]) if len(t) else 0.0,
        "waypoints": [a.to_dict() for a in arrivals],
        "kinematic_limits": kinematics,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    files.append(out / "summary.json")
    return ReportResult(tuple(files), tuple(arrivals), md)
