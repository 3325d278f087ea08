"""Human-facing outputs of a plan: the paper's Table 3, and the Figure 3-5 plots.

The plots re-simulate the whole plan (all legs back to back, full stops between them) with
the control law the timing assumed; matplotlib runs on the Agg backend (no display).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from qpsfly.errors import PlanningError
from qpsfly.plan import Plan

__all__ = ["PlotFiles", "format_table3", "plot_plan", "simulate_plan"]


def format_table3(plan: Plan) -> str:
    """The plan as the paper's Table 3: Latitude, Longitude, AMSL, utm x, utm y, t_n (s).

    ``utm x`` / ``utm y`` are the local ENU coordinates (UTM minus the origin's UTM), as in
    the paper.
    """
    geo = plan.geodetic()
    header = ("Latitude", "Longitude", "AMSL", "utm x", "utm y", "t_n (s)")
    rows = [
        (
            f"{g[0]:.7f}°",
            f"{g[1]:.7f}°",
            f"{p[2]:.2f}",
            f"{p[0]:.2f}",
            f"{p[1]:.2f}",
            f"{t:.2f}",
        )
        for g, p, t in zip(geo, plan.positions_enu, plan.arrival_times_s)
    ]
    widths = [max(len(h), *(len(r[c]) for r in rows)) for c, h in enumerate(header)]

    def line(cells) -> str:
        return "| " + " | ".join(c.rjust(w) for c, w in zip(cells, widths)) + " |"

    rule = "+-" + "-+-".join("-" * w for w in widths) + "-+"
    return "\n".join([rule, line(header), rule, *(line(r) for r in rows), rule])


def simulate_plan(plan: Plan, params, *, rate_hz: float = 1000.0, record_stride: int = 10,
                  tracking_error_max_m: float | None = None):
    """Fly the whole plan once with the dynamics simulator (returns its SimResult)."""
    from qpsfly.dynamics import ControlLaw, PiecewisePolynomial, SafetyLimits, simulate

    traj = PiecewisePolynomial.from_waypoints(plan.positions_enu, plan.arrival_times_s)
    limits = SafetyLimits(params.rotor_speed_max_rad_s, tracking_error_max_m)
    return simulate(
        params,
        traj,
        law=ControlLaw(plan.control_law),
        rate_hz=rate_hz,
        limits=limits,
        record_stride=record_stride,
    )


@dataclass(frozen=True)
class PlotFiles:
    """Paths of the written PNGs."""

    path_3d: Path
    position: Path
    rotor_speeds: Path


def plot_plan(plan: Plan, out_dir, *, params, elevation_map=None, rate_hz: float = 1000.0,
              tracking_error_max_m: float | None = None) -> PlotFiles:
    """Write the paper's Figures 3-5 as PNGs into ``out_dir``.

    ``path_3d.png``: waypoints and the flown path over the terrain (M, downsampled);
    ``position.png``: x, y, z of reference and vehicle vs time;
    ``rotor_speeds.png``: s_1..s_4 vs time with s_max.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PlanningError(f"{out}: cannot create plot folder ({exc.strerror})") from None
    sim = simulate_plan(plan, params, rate_hz=rate_hz,
                        tracking_error_max_m=tracking_error_max_m)
    files = PlotFiles(out / "path_3d.png", out / "position.png", out / "rotor_speeds.png")
    wp = plan.positions_enu

    fig = plt.figure(figsize=(10, 8))
    ax = fig.add_subplot(projection="3d")
    if elevation_map is not None:
        m = np.asarray(elevation_map.elevation, dtype=float)
        D = elevation_map.resolution
        step = max(1, int(np.ceil(max(m.shape) / 200)))
        ny, nx = m.shape
        xs = (elevation_map.i0 + np.arange(0, nx, step)) * D
        ys = (elevation_map.j0 + np.arange(0, ny, step)) * D
        X, Y = np.meshgrid(xs, ys)
        ax.plot_surface(X, Y, m[::step, ::step], cmap="terrain", linewidth=0, alpha=0.6,
                        rstride=1, cstride=1, antialiased=False)
    ax.plot(sim.position_m[:, 0], sim.position_m[:, 1], sim.position_m[:, 2], color="red",
            lw=2, label="flown path")
    ax.scatter(wp[:, 0], wp[:, 1], wp[:, 2], color="black", s=12, label="waypoints")
    ax.set_xlabel("utm x [m]")
    ax.set_ylabel("utm y [m]")
    ax.set_zlabel("AMSL [m]")
    ax.set_title("Path over terrain")
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(files.path_3d, dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for c, (axis, name) in enumerate(zip(axes, ("x", "y", "z"))):
        axis.plot(sim.t_s, sim.reference[:, 0, c], "k--", lw=1, label="reference p")
        axis.plot(sim.t_s, sim.position_m[:, c], "r", lw=1, label="vehicle r")
        axis.plot(plan.arrival_times_s, wp[:, c], "ko", ms=3)
        axis.set_ylabel(f"{name} [m]")
        axis.grid(True, alpha=0.3)
    axes[0].legend(loc="best")
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("Position vs time")
    fig.tight_layout()
    fig.savefig(files.position, dpi=110)
    plt.close(fig)

    fig, axis = plt.subplots(figsize=(9, 4.5))
    for r in range(4):
        axis.plot(sim.t_s, sim.rotor_speed_rad_s[:, r], lw=1, label=f"s{r + 1}")
    axis.axhline(params.rotor_speed_max_rad_s, color="k", ls="--", lw=1, label="s_max")
    for t in plan.arrival_times_s:
        axis.axvline(t, color="grey", lw=0.5, alpha=0.5)
    axis.set_xlabel("t [s]")
    axis.set_ylabel("rotor speed [rad/s]")
    axis.set_title(f"Rotor speeds ({plan.control_law} law)")
    axis.legend(loc="best", ncol=5)
    axis.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(files.rotor_speeds, dpi=110)
    plt.close(fig)
    return files
