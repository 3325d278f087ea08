"""Flight report: the paper's figures plus tracking error, and planned vs flown arrivals.

PNG files (matplotlib, Agg backend): ``path3d.png`` (3D path over the DSM, from ``--map`` or
/terrain/grid), ``rotor_speeds.png`` (with the s_max line), ``position.png`` (flown and
reference x, y, z), ``tracking_error.png`` (with the delta line); ``summary.md`` and
``summary.json`` (per waypoint: planned and flown arrival after mission start, difference,
distance, how the arrival was found).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from qpsfly.errors import LogError
from qpsfly.telemetry.check import (
    CheckLimits,
    TerrainBoxes,
    WaypointArrival,
    planned_waypoints,
    waypoint_arrivals,
)
from qpsfly.telemetry.reader import FlightLogData

__all__ = ["ReportResult", "write_report"]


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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"{out}: cannot create report directory ({exc.strerror or exc})") \
            from None
    state = log.get("/vehicle/state")
    if state is None or not len(state):
        raise LogError(f"{log.path}: no /vehicle/state samples to report on")
    limits = CheckLimits.from_log(log)
    t = state.t_s
    pos = state.field("position_m")
    files: list[Path] = []

    if terrain is None and log.has_topic("/terrain/grid") and len(log.topic("/terrain/grid")):
        terrain = TerrainBoxes.from_grid_message(log.topic("/terrain/grid").messages[-1])
    wps, start_ns, _ = planned_waypoints(log, plan)
    arrivals = waypoint_arrivals(log, wps, start_ns) if wps else []

    # 3D path over terrain
    fig = plt.figure(figsize=(9, 7))
    ax = fig.add_subplot(projection="3d")
    if terrain is not None:
        elev = terrain.elevation
        D = terrain.resolution_m
        ny, nx = elev.shape
        # crop to the flown area (+30 m) and cap the mesh at ~150 x 150
        good = np.isfinite(pos).all(axis=1)
        i_lo, i_hi = 0, nx
        j_lo, j_hi = 0, ny
        if good.any():
            margin = 30.0
            i_lo = max(0, int((pos[good, 0].min() - margin) / D) - terrain.i0)
            i_hi = min(nx, int((pos[good, 0].max() + margin) / D) - terrain.i0 + 1)
            j_lo = max(0, int((pos[good, 1].min() - margin) / D) - terrain.j0)
            j_hi = min(ny, int((pos[good, 1].max() + margin) / D) - terrain.j0 + 1)
        if i_hi > i_lo + 1 and j_hi > j_lo + 1:
            step = max(1, int(max(i_hi - i_lo, j_hi - j_lo) / 150))
            sub = elev[j_lo:j_hi:step, i_lo:i_hi:step]
            xs = (np.arange(i_lo, i_hi, step) + terrain.i0) * D
            ys = (np.arange(j_lo, j_hi, step) + terrain.j0) * D
            X, Y = np.meshgrid(xs, ys)
            ax.plot_surface(X, Y, sub, cmap="terrain", linewidth=0, alpha=0.6,
                            antialiased=False)
    ax.plot(pos[:, 0], pos[:, 1], pos[:, 2], color="crimson", lw=1.5, label="flown path")
    if wps:
        w = np.array([p.position_m for p in wps])
        ax.scatter(w[:, 0], w[:, 1], w[:, 2], color="k", s=20, label="planned waypoints")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_zlabel("z AMSL (m)")
    ax.set_title("Path over terrain" if terrain is not None else "Path (no terrain)")
    ax.legend(loc="upper left")
    files.append(_save(fig, out / "path3d.png"))
    plt.close(fig)

    # rotor speeds
    rotors = log.get("/actuators/rotor_speeds")
    fig, ax = plt.subplots(figsize=(9, 4.5))
    if rotors is not None and len(rotors):
        speeds = rotors.field("speeds_rad_s")
        for k in range(speeds.shape[1]):
            ax.plot(rotors.t_s, speeds[:, k], lw=1, label=f"s{k + 1}")
    if limits.rotor_speed_max_rad_s is not None:
        ax.axhline(limits.rotor_speed_max_rad_s, color="r", ls="--",
                   label=f"s_max = {limits.rotor_speed_max_rad_s:g} rad/s")
    ax.set_xlabel("sim time (s)")
    ax.set_ylabel("rotor speed (rad/s)")
    ax.set_title("Rotor speeds")
    ax.legend(loc="best", fontsize="small")
    ax.grid(alpha=0.3)
    files.append(_save(fig, out / "rotor_speeds.png"))
    plt.close(fig)

    # position vs time
    setpoint = log.get("/setpoint/state")
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    ref = setpoint.field("position_m") if setpoint is not None and len(setpoint) else None
    for k, (ax, name) in enumerate(zip(axes, ("x (m)", "y (m)", "z AMSL (m)"))):
        ax.plot(t, pos[:, k], lw=1.2, label="flown")
        if ref is not None:
            ax.plot(setpoint.t_s, ref[:, k], lw=1, ls="--", label="reference")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize="small")
    axes[0].set_title("Position")
    axes[-1].set_xlabel("sim time (s)")
    files.append(_save(fig, out / "position.png"))
    plt.close(fig)

    # tracking error
    track = log.get("/control/tracking_error")
    fig, ax = plt.subplots(figsize=(9, 4))
    if track is not None and len(track):
        ax.plot(track.t_s, track.field("norm_m"), lw=1, label="|r - p|")
    if limits.tracking_error_max_m is not None:
        ax.axhline(limits.tracking_error_max_m, color="r", ls="--",
                   label=f"delta = {limits.tracking_error_max_m:g} m")
    ax.set_xlabel("sim time (s)")
    ax.set_ylabel("tracking error (m)")
    ax.set_title("Tracking error")
    ax.legend(loc="best", fontsize="small")
    ax.grid(alpha=0.3)
    files.append(_save(fig, out / "tracking_error.png"))
    plt.close(fig)

    md = _summary_markdown(log, arrivals)
    (out / "summary.md").write_text(md)
    files.append(out / "summary.md")
    summary = {
        "file": str(log.path),
        "recovery": None if log.recovery is None else log.recovery.to_dict(),
        "duration_s": float(t[-1] - t[0]) if len(t) else 0.0,
        "waypoints": [a.to_dict() for a in arrivals],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    files.append(out / "summary.json")
    return ReportResult(tuple(files), tuple(arrivals), md)


def _save(fig: Any, path: Path) -> Path:
    try:
        fig.savefig(path, dpi=110, bbox_inches="tight")
    except OSError as exc:
        raise LogError(f"{path}: cannot write figure ({exc.strerror or exc})") from None
    return path
