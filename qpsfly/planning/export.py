"""Human-facing outputs of a plan: the paper's Table 3, and the Figure 3-5 plots.

The plots re-simulate the whole plan (all legs back to back, full stops between them) with
the control law the timing assumed; matplotlib runs on the Agg backend (no display).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from qpsfly import figures
from qpsfly.dynamics import PlantOptions, SafetyLimits, simulate
from qpsfly.errors import PlanningError
from qpsfly.figures import FigureError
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
    """Fly the whole plan once with the dynamics simulator (returns its SimResult).

    The reference is the plan's own (:meth:`Plan.reference`: sigma_3 full stops or the
    non-stop min-snap curve), in the air its timing was tested in.
    """
    traj = plan.reference()
    limits = SafetyLimits(params.rotor_speed_max_rad_s, tracking_error_max_m)
    temporal = (plan.parameters or {}).get("temporal", {})
    air = temporal.get("plant") or {}
    plant = PlantOptions(linear_drag_n_s_m=float(air.get("drag_n_s_m", 0.0)),
                         quadratic_drag_n_s2_m2=float(air.get("drag_quadratic_n_s2_m2", 0.0)),
                         wind_m_s=tuple(air.get("wind_m_s", (0.0, 0.0, 0.0))))
    return simulate(
        params,
        traj,
        law=plan.control_law,
        rate_hz=rate_hz,
        limits=limits,
        record_stride=record_stride,
        disturbance_observer_rad_s=float(temporal.get("disturbance_observer_rad_s", 0.0)),
        plant=plant,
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
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PlanningError(f"{out}: cannot create plot folder ({exc.strerror})") from None
    sim = simulate_plan(plan, params, rate_hz=rate_hz,
                        tracking_error_max_m=tracking_error_max_m)
    files = PlotFiles(out / "path_3d.png", out / "position.png", out / "rotor_speeds.png")
    wp = plan.positions_enu
    try:
        figures.path_over_terrain(sim.position_m, files.path_3d, waypoints_m=wp,
                                  elevation_map=elevation_map)
        figures.position_vs_time(sim.t_s, sim.position_m, files.position,
                                 reference_t_s=sim.t_s, reference_m=sim.reference[:, 0, :],
                                 waypoint_times_s=plan.arrival_times_s, waypoints_m=wp)
        figures.rotor_speeds(sim.t_s, sim.rotor_speed_rad_s, files.rotor_speeds,
                             rotor_speed_max_rad_s=params.rotor_speed_max_rad_s,
                             marks_s=plan.arrival_times_s,
                             title=f"Rotor speeds ({plan.control_law.value} law)")
    except FigureError as exc:
        raise PlanningError(str(exc)) from None
    return files
