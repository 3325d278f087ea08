"""The paper's figures (3: path over terrain, 4: rotor speeds, 5: position vs time) plus
tracking error and the kinematic limits, drawn from plain arrays.

One implementation for both sources: ``qpsfly plan --plot`` draws a re-simulated plan,
``qpsfly report`` draws a flight log. Each function writes one PNG (matplotlib, Agg) and
returns its path; a file that cannot be written raises :class:`FigureError` (one line).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from qpsfly.errors import QpsflyError

__all__ = ["FigureError", "failure_rates", "kinematics_vs_limits", "path_over_terrain",
           "position_vs_time", "rotor_speeds", "tracking_error"]

#: Terrain mesh cells per side at most (matplotlib's 3D surfaces get slow beyond this).
MESH_CELLS = 150
#: Terrain kept around the path, metres.
TERRAIN_MARGIN_M = 30.0


class FigureError(QpsflyError):
    """A figure could not be written."""


def _pyplot():
    # Lazy: pyplot costs ~0.3 s to import (measured) and this module is loaded by every
    # `qpsfly plan` (Table 3 lives beside the plots in planning.export), which mostly draws
    # nothing; use("Agg") must also precede the pyplot import.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> Path:
    path = Path(path)
    try:
        fig.savefig(path, dpi=110, bbox_inches="tight")
    except OSError as exc:
        raise FigureError(f"{path}: cannot write figure ({exc.strerror or exc})") from None
    finally:
        _pyplot().close(fig)
    return path


def path_over_terrain(path_m, out, *, waypoints_m=None, elevation_map=None,
                      title: str = "Path over terrain") -> Path:
    """3D path (n, 3) ENU metres over the DSM, cropped to the path (+30 m).

    ``elevation_map`` is anything with ``elevation`` (ny, nx) metres AMSL, ``i0``, ``j0``
    and ``resolution`` or ``resolution_m`` (an ElevationMap, or the checker's TerrainBoxes).
    """
    plt = _pyplot()
    pos = np.asarray(path_m, dtype=float).reshape(-1, 3)
    fig = plt.figure(figsize=(9, 7))
    ax = fig.add_subplot(projection="3d")
    if elevation_map is not None:
        elev = np.asarray(elevation_map.elevation, dtype=float)
        D = float(getattr(elevation_map, "resolution", None)
                  or elevation_map.resolution_m)
        i0, j0 = int(elevation_map.i0), int(elevation_map.j0)
        ny, nx = elev.shape
        i_lo, i_hi, j_lo, j_hi = 0, nx, 0, ny
        good = np.isfinite(pos).all(axis=1)
        if good.any():
            i_lo = max(0, int((pos[good, 0].min() - TERRAIN_MARGIN_M) / D) - i0)
            i_hi = min(nx, int((pos[good, 0].max() + TERRAIN_MARGIN_M) / D) - i0 + 1)
            j_lo = max(0, int((pos[good, 1].min() - TERRAIN_MARGIN_M) / D) - j0)
            j_hi = min(ny, int((pos[good, 1].max() + TERRAIN_MARGIN_M) / D) - j0 + 1)
        if i_hi > i_lo + 1 and j_hi > j_lo + 1:
            step = max(1, int(np.ceil(max(i_hi - i_lo, j_hi - j_lo) / MESH_CELLS)))
            X, Y = np.meshgrid((np.arange(i_lo, i_hi, step) + i0) * D,
                               (np.arange(j_lo, j_hi, step) + j0) * D)
            ax.plot_surface(X, Y, elev[j_lo:j_hi:step, i_lo:i_hi:step], cmap="terrain",
                            linewidth=0, alpha=0.6, antialiased=False)
    else:
        title += " (no terrain)"
    ax.plot(pos[:, 0], pos[:, 1], pos[:, 2], color="crimson", lw=1.5, label="flown path")
    if waypoints_m is not None and len(waypoints_m):
        w = np.asarray(waypoints_m, dtype=float).reshape(-1, 3)
        ax.scatter(w[:, 0], w[:, 1], w[:, 2], color="k", s=20, label="planned waypoints")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_zlabel("z AMSL (m)")
    ax.set_title(title)
    ax.legend(loc="upper left")
    return _save(fig, out)


def position_vs_time(t_s, position_m, out, *, reference_t_s=None, reference_m=None,
                     waypoint_times_s=None, waypoints_m=None) -> Path:
    """x, y, z (n, 3) of the vehicle vs time, with the reference and the timed waypoints."""
    plt = _pyplot()
    pos = np.asarray(position_m, dtype=float).reshape(-1, 3)
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for k, (ax, name) in enumerate(zip(axes, ("x (m)", "y (m)", "z AMSL (m)"))):
        ax.plot(t_s, pos[:, k], lw=1.2, label="flown")
        if reference_m is not None:
            ax.plot(reference_t_s, np.asarray(reference_m)[:, k], lw=1, ls="--",
                    label="reference")
        if waypoint_times_s is not None and waypoints_m is not None:
            ax.plot(waypoint_times_s, np.asarray(waypoints_m)[:, k], "ko", ms=3)
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize="small")
    axes[0].set_title("Position")
    axes[-1].set_xlabel("time (s)")
    return _save(fig, out)


def rotor_speeds(t_s, speeds_rad_s, out, *, rotor_speed_max_rad_s=None, marks_s=(),
                 title: str = "Rotor speeds") -> Path:
    """s_1..s_4 (n, 4) vs time, with s_max and vertical marks (e.g. waypoint arrivals)."""
    plt = _pyplot()
    speeds = np.asarray(speeds_rad_s, dtype=float)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for k in range(speeds.shape[1] if speeds.ndim == 2 else 0):
        ax.plot(t_s, speeds[:, k], lw=1, label=f"s{k + 1}")
    if rotor_speed_max_rad_s is not None:
        ax.axhline(rotor_speed_max_rad_s, color="r", ls="--",
                   label=f"s_max = {rotor_speed_max_rad_s:g} rad/s")
    for t in marks_s:
        ax.axvline(t, color="grey", lw=0.5, alpha=0.5)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("rotor speed (rad/s)")
    ax.set_title(title)
    ax.legend(loc="best", fontsize="small")
    ax.grid(alpha=0.3)
    return _save(fig, out)


def tracking_error(t_s, error_m, out, *, tracking_error_max_m=None) -> Path:
    """|r - p| (n,) vs time with the bound delta."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(t_s, error_m, lw=1, label="|r - p|")
    if tracking_error_max_m is not None:
        ax.axhline(tracking_error_max_m, color="r", ls="--",
                   label=f"delta = {tracking_error_max_m:g} m")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("tracking error (m)")
    ax.set_title("Tracking error")
    ax.legend(loc="best", fontsize="small")
    ax.grid(alpha=0.3)
    return _save(fig, out)


def kinematics_vs_limits(t_s, horizontal_speed_m_s, vertical_speed_m_s, tilt_deg, out, *,
                         horizontal_speed_max_m_s=None, climb_rate_max_m_s=None,
                         descent_rate_max_m_s=None, tilt_max_deg=None) -> Path:
    """Horizontal ground speed (m/s), vertical speed v_U (m/s; climb up, descent down) and
    tilt (deg) vs time (s), each against its configured limit (None: no line drawn)."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    panels = (
        (horizontal_speed_m_s, "horizontal speed (m/s)",
         ((horizontal_speed_max_m_s, "horizontal_speed_max"),)),
        (vertical_speed_m_s, "vertical speed v_U (m/s)",
         ((climb_rate_max_m_s, "climb_rate_max"),
          (None if descent_rate_max_m_s is None else -descent_rate_max_m_s,
           "-descent_rate_max"))),
        (tilt_deg, "tilt (deg)", ((tilt_max_deg, "tilt_max"),)),
    )
    for ax, (values, label, lines) in zip(axes, panels):
        ax.plot(t_s, values, lw=1, label="flown")
        for value, name in lines:
            if value is not None:
                ax.axhline(value, color="r", ls="--", label=f"{name} = {abs(value):g}")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    axes[0].set_title("Kinematic limits")
    axes[-1].set_xlabel("time (s)")
    return _save(fig, out)


def failure_rates(names, fractions, lows, highs, worst_violation, out, *,
                  title: str = "Monte Carlo failure rates") -> Path:
    """Failure fraction per condition with its interval, and the runs' worst violations.

    Parameters
    ----------
    names : sequence of str, (k,)
        The measured conditions.
    fractions, lows, highs : sequence of float, (k,)
        Failure fraction and its interval bounds, in [0, 1].
    worst_violation : sequence of float, (n,)
        Each run's largest normalised violation (> 0: a condition broken), dimensionless.
    """
    plt = _pyplot()
    fig, (ax, hist) = plt.subplots(1, 2, figsize=(12, 4.5))
    f = np.asarray(fractions, dtype=float)
    lo = np.asarray(lows, dtype=float)
    hi = np.asarray(highs, dtype=float)
    y = np.arange(len(f))
    ax.barh(y, f, color="tab:red", alpha=0.6)
    ax.errorbar(f, y, xerr=np.clip(np.vstack([f - lo, hi - f]), 0.0, None), fmt="none",
                ecolor="k", capsize=4, label="95 % Wilson interval")
    ax.set_yticks(y, list(names))
    ax.invert_yaxis()
    ax.set_xlim(0.0, 1.0)
    ax.set_xlabel("fraction of runs that broke it")
    ax.set_title(title)
    ax.legend(loc="lower right", fontsize="small")
    ax.grid(alpha=0.3, axis="x")
    w = np.asarray(worst_violation, dtype=float)
    w = w[np.isfinite(w)]
    if w.size:
        hist.hist(w, bins=max(5, min(40, w.size // 2)), color="tab:blue", alpha=0.7)
    hist.axvline(0.0, color="r", ls="--", label="limit (0)")
    hist.set_xlabel("worst normalised violation per run (> 0: broken)")
    hist.set_ylabel("runs")
    hist.set_title(f"{int(np.asarray(worst_violation).size)} runs")
    hist.legend(loc="best", fontsize="small")
    hist.grid(alpha=0.3)
    return _save(fig, out)
