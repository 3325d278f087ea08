"""Non-stop timing: one minimum-snap curve through the waypoints, certified by simulation.

The waypoints are the wire-quantised simplified ones (what MISSION_ITEM_INT carries) and the
durations whole milliseconds (what DO_CHANGE_SPEED recovers), so the vehicle rebuilds the
identical polynomial with :func:`qpsfly.dynamics.min_snap.min_snap_trajectory`.

1. **Pieces.** Each straight segment longer than ``PIECE_M`` is cut into equal pieces of at
   most that length (collinear points: the polyline, its length and T_lb do not change).
   One polynomial piece per segment can only give a bell-shaped speed profile (peak ~1.9x
   its mean on a rest-to-rest segment); more pieces let the curve hold the speed limit
   along a long segment, which brought the campus curve from 1.60x to ~1.26x T_lb (20 m
   pieces). ``PIECE_M`` = 13 m comes from a scan of 10-30 m over the three benchmark
   missions (``tools/bench_trajectory.py --piece-m``; the campus 1.24x T_lb without drag);
   the optimiser's local optimum is not monotone in the piece length, so the scan, not a
   formula, sets it.
2. **Durations** from :func:`qpsfly.dynamics.time_allocation.allocate_durations` under the
   mission's limits (tilt also capped by the thrust margin; in the mission's drag and steady
   wind, the tilt of the thrust that overcomes them), whose final bisection honours
   ``certify``: the *same* simulation as the full-stop ``test(T)``, run over the whole curve
   from rest at the start to ``settle_s`` after the goal (rotor bound, tracking bound and
   every configured kinematic limit on the flown state, in the mission's drag and wind).
3. **Clearance of the curve.** The polynomial leaves the straight, ``connectable`` segments
   (it rounds corners and may overshoot), so it is checked against the planner's free band
   (M_E' and the ceiling, which contain M_E: ``(M_E' + 1/2) D >= M_E``), conservatively:
   dense samples at most ``CLEARANCE_DT_S`` apart; between two samples the curve stays within
   ``dev = h^2 / 8 * a_bound`` of their chord (linear interpolation error; ``a_bound`` the
   larger end acceleration plus ``h`` times the largest sampled jerk: a bound up to the
   sampling of the jerk, the deviations themselves being sub-millimetre), so the
   chord's bounding box grown by ``dev`` must lie in the band of every cell it touches
   (:func:`curve_clearance`). The box covers the chord's whole z range over every cell of
   its footprint, which is conservative for chords shorter than a cell.
4. **Repair.** Where the curve leaves the band on segment k, the midpoint of the straight
   segment k (free: it is on a connectable segment) becomes an extra waypoint, the durations
   are allocated again and re-certified. A violation is never accepted: after
   ``MAX_INSERTIONS`` the planner gives up with a PlanningError.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numba
import numpy as np

from qpsfly.dynamics.limits import (
    AirDrag,
    KinematicLimits,
    max_horizontal_accel,
    sample_times,
    thrust_margin_accel,
)
from qpsfly.dynamics.lower_bound import LowerBound, lower_bound_time
from qpsfly.dynamics.min_snap import min_snap_trajectory
from qpsfly.dynamics.time_allocation import Allocation, allocate_durations
from qpsfly.dynamics.trajectory import PiecewisePolynomial
from qpsfly.errors import DynamicsError, PlanningError
from qpsfly.frames import quantise_enu_for_wire
from qpsfly.planning.grid import SearchGrid
from qpsfly.planning.temporal import LegTest, TimingSettings, _check_hover, _fly

__all__ = [
    "CLEARANCE_DT_S",
    "MAX_INSERTIONS",
    "PIECE_M",
    "Clearance",
    "NonStopTiming",
    "allocation_limits",
    "certify_trajectory",
    "curve_clearance",
    "subdivide",
    "time_non_stop",
]

#: Largest time between clearance samples of the curve, seconds.
CLEARANCE_DT_S = 0.02
#: Longest straight piece of the curve's waypoint chain, metres (see step 1 for the scan
#: that chose it).
PIECE_M = 13.0
#: Midpoints inserted at most before the planner gives up on a curve that cuts into M_E.
MAX_INSERTIONS = 40


@dataclass(frozen=True)
class Clearance:
    """The conservative clearance check of a curve.

    Attributes
    ----------
    ok : bool
        Every grown chord box lies in the free band.
    failing_pieces : tuple of int
        Pieces (segments) with a failing chord, increasing.
    samples : int
        Sample points checked.
    max_deviation_m : float
        Largest chord-to-curve bound ``dev`` used, metres.
    """

    ok: bool
    failing_pieces: tuple[int, ...]
    samples: int
    max_deviation_m: float


@numba.njit(cache=True)
def _boxes_in_band(discrete, ceiling, i0, j0, lo, hi, bad):
    """bad[n] = the box [lo[n], hi[n]] (index units) leaves the band of a cell it touches."""
    ny, nx = discrete.shape
    for n in range(lo.shape[0]):
        ci_lo = math.ceil(lo[n, 0] - 0.5)
        ci_hi = math.floor(hi[n, 0] + 0.5)
        cj_lo = math.ceil(lo[n, 1] - 0.5)
        cj_hi = math.floor(hi[n, 1] + 0.5)
        # closed cells: a box touching a cell edge counts that cell too
        for ci in range(ci_lo, ci_hi + 1):
            for cj in range(cj_lo, cj_hi + 1):
                c, r = ci - i0, cj - j0
                if c < 0 or c >= nx or r < 0 or r >= ny:
                    bad[n] = True
                    continue
                if lo[n, 2] < discrete[r, c] + 0.5 or hi[n, 2] > ceiling[r, c] + 0.5:
                    bad[n] = True


def curve_clearance(grid: SearchGrid, trajectory: PiecewisePolynomial,
                    dt_s: float = CLEARANCE_DT_S) -> Clearance:
    """Whether the whole curve stays in the grid's free band (conservative, see module).

    Parameters
    ----------
    grid : SearchGrid
    trajectory : PiecewisePolynomial
        Finite end.
    dt_s : float
        Largest sample spacing, seconds.
    """
    if not np.isfinite(trajectory.t_end_s):
        raise PlanningError("the clearance check needs a trajectory with a finite end")
    piece, tau = sample_times(trajectory.breaks_s, float(dt_s))
    dc = trajectory.derivative_coeffs()[:, [0, 2, 3]][piece]  # p, a, j: (n, 3, 3, 8)
    vals = np.zeros((piece.size, 3, 3))
    for j in range(dc.shape[-1] - 1, -1, -1):
        vals = vals * tau[:, None, None] + dc[..., j]
    p, a, jerk = vals[:, 0], vals[:, 1], vals[:, 2]
    same = piece[1:] == piece[:-1]  # chords inside a piece (piece ends are shared samples)
    h = np.diff(tau)[same]
    a_norm = np.linalg.norm(a, axis=1)
    a_bound = np.maximum(a_norm[:-1], a_norm[1:])[same] + h * float(np.max(
        np.linalg.norm(jerk, axis=1)))
    dev = h * h / 8.0 * a_bound
    p0, p1 = p[:-1][same], p[1:][same]
    units = 1.0 / grid.resolution_m
    lo = (np.minimum(p0, p1) - dev[:, None]) * units
    hi = (np.maximum(p0, p1) + dev[:, None]) * units
    bad = np.zeros(lo.shape[0], dtype=np.bool_)
    _boxes_in_band(grid.discrete, grid.ceiling_k, grid.i0, grid.j0,
                   np.ascontiguousarray(lo), np.ascontiguousarray(hi), bad)
    failing = np.unique(piece[:-1][same][bad])
    return Clearance(ok=not bool(bad.any()), failing_pieces=tuple(int(k) for k in failing),
                     samples=int(piece.size), max_deviation_m=float(dev.max(initial=0.0)))


def subdivide(waypoints_m, piece_m: float = PIECE_M) -> np.ndarray:
    """Cut every straight segment into equal pieces of at most ``piece_m`` metres."""
    wp = np.asarray(waypoints_m, dtype=float)
    out = [wp[:1]]
    for p, q in itertools.pairwise(wp):
        n = max(1, math.ceil(float(np.linalg.norm(q - p)) / piece_m))
        out.append(p + (q - p) * (np.arange(1, n + 1)[:, None] / n))
    return np.concatenate(out)


def allocation_limits(settings: TimingSettings) -> tuple[KinematicLimits, float]:
    """The limits the durations are allocated against, and a_max (m/s^2).

    The mission's limits, with the tilt capped by what the thrust margin allows at hover
    lift (acos(1 / n), n = max thrust / weight), so that the allocation always has a tilt
    to work with; the rotor bound itself is the simulation's to enforce.
    """
    params = settings.params
    n = 4.0 * params.thrust_coeff_n_s2 * settings.rotor_speed_max_rad_s**2 / params.weight_n
    if n <= 1.0:
        raise PlanningError(f"the rotor bound gives {n:.3g} x the weight: the vehicle cannot fly")
    thrust_tilt = math.degrees(math.acos(1.0 / n))
    kin = settings.kinematic or KinematicLimits()
    tilt = thrust_tilt if kin.tilt_max_deg is None else min(kin.tilt_max_deg, thrust_tilt)
    limits = KinematicLimits(kin.horizontal_speed_max_m_s, kin.climb_rate_max_m_s,
                             kin.descent_rate_max_m_s, tilt)
    a_max = max_horizontal_accel(limits, thrust_margin_accel(n, params.gravity_m_s2),
                                 params.gravity_m_s2)
    return limits, a_max


def allocation_drag(settings: TimingSettings) -> AirDrag | None:
    """The mission's drag and steady wind for the allocation's tilt, or None without drag."""
    plant = settings.plant
    if plant is None or (plant.linear_drag_n_s_m == 0.0 and plant.quadratic_drag_n_s2_m2 == 0.0):
        return None
    return AirDrag.of_plant(plant.linear_drag_n_s_m, plant.quadratic_drag_n_s2_m2,
                            settings.params.mass_kg, plant.wind_m_s)


def certify_trajectory(settings: TimingSettings, trajectory: PiecewisePolynomial,
                       *, record_stride: int | None = None):
    """test(T) of a whole curve: fly it from rest at its start to ``settle_s`` past its end.

    Returns the SimResult (``.ok``: no rotor, tracking or kinematic-limit violation).
    """
    if record_stride is None:
        return _fly(settings, trajectory, trajectory.t_end_s + settings.settle_s,
                    stop_on_violation=True)
    from qpsfly.dynamics import simulate
    from qpsfly.planning.temporal import safety_limits

    return simulate(settings.params, trajectory, t_end_s=trajectory.t_end_s + settings.settle_s,
                    law=settings.control_law, rate_hz=settings.rate_hz,
                    limits=safety_limits(settings), stop_on_violation=True,
                    record_stride=int(record_stride),
                    disturbance_observer_rad_s=settings.disturbance_observer_rad_s,
                    plant=settings.plant)


@dataclass(frozen=True)
class NonStopTiming:
    """The certified non-stop timing.

    Attributes
    ----------
    waypoints_m : ndarray (M, 3)
        Wire-quantised waypoints, the inserted midpoints included, metres ENU.
    durations_ms : ndarray of int64 (M - 1,)
        Whole milliseconds.
    allocation : Allocation
        The final allocation (its ``lower_bound``: T_lb of these waypoints).
    accepted : LegTest
        The simulation test of the whole accepted curve.
    clearance : Clearance
        Of the accepted curve.
    inserted : int
        Midpoints inserted for clearance.
    certifications : int
        Whole-curve simulations run, all rounds.
    lower_bound : LowerBound
        T_lb of the input (spatial) waypoints under the mission's limits, no drag.
    per_leg_max_rotor_speed_rad_s, per_leg_max_tracking_error_m : ndarray (M - 1,)
        From the accepted run's 1 kHz samples, per segment (commanded rotor speed max over
        the segment's steps, tracking error max).
    """

    waypoints_m: np.ndarray
    durations_ms: np.ndarray
    allocation: Allocation
    accepted: LegTest
    clearance: Clearance
    inserted: int
    certifications: int
    lower_bound: LowerBound
    per_leg_max_rotor_speed_rad_s: np.ndarray
    per_leg_max_tracking_error_m: np.ndarray
    per_leg_min_rotor_speed_rad_s: np.ndarray

    @property
    def durations_s(self) -> np.ndarray:
        return self.durations_ms / 1000.0

    @property
    def trajectory(self) -> PiecewisePolynomial:
        """The certified reference, from t = 0."""
        return min_snap_trajectory(self.waypoints_m, self.durations_s)


def time_non_stop(settings: TimingSettings, grid: SearchGrid, waypoints_m, frame,
                  *, progress=None, piece_m: float = PIECE_M) -> NonStopTiming:
    """Durations, certification and clearance repair of the non-stop curve (see module).

    Parameters
    ----------
    settings : TimingSettings
        The mission's vehicle, law, observer, bounds, kinematic limits and air.
    grid : SearchGrid
        The free band the curve must stay in.
    waypoints_m : array_like (N, 3)
        The spatial plan's waypoints (already wire-quantised; quantised again, idempotently).
    frame : qpsfly.frames.LocalFrame
        For the wire quantisation of inserted midpoints.
    progress : callable(stage, fraction), optional
    piece_m : float
        Longest straight piece (step 1), metres; ``inf``: the waypoints as given.

    Raises
    ------
    PlanningError
        No certified duration scale, or the curve still cuts into M_E after
        ``MAX_INSERTIONS`` midpoints.
    """
    given = np.asarray(waypoints_m, dtype=float)
    limits, a_max = allocation_limits(settings)
    bound = lower_bound_time(given, settings.kinematic or KinematicLimits(), a_max)
    wp = quantise_enu_for_wire(frame, subdivide(given, piece_m) if math.isfinite(piece_m)
                               else given)
    if settings.plant is not None:
        _check_hover(settings, wp[0])
    runs = [0]

    def certify(durations_s: np.ndarray) -> bool:
        runs[0] += 1
        return bool(certify_trajectory(settings, min_snap_trajectory(wp, durations_s)).ok)

    inserted = 0
    while True:
        if progress is not None:
            progress(f"non-stop: {len(wp) - 1} segments, {inserted} midpoints inserted", 0.0)
        try:
            alloc = allocate_durations(wp, limits, a_max, certify=certify,
                                       drag=allocation_drag(settings))
        except DynamicsError as exc:
            raise PlanningError(f"non-stop timing: {exc}") from None
        traj = min_snap_trajectory(wp, alloc.durations_s)
        clear = curve_clearance(grid, traj)
        if clear.ok:
            break
        if inserted >= MAX_INSERTIONS:
            raise PlanningError(
                f"non-stop curve still leaves the free space near segment(s) "
                f"{list(clear.failing_pieces)} after {inserted} inserted midpoints; "
                "use [planner] trajectory = \"full_stop\"")
        # split every failing straight segment at its midpoint (free: it lies on it)
        for k in reversed(clear.failing_pieces):
            mid = quantise_enu_for_wire(frame, 0.5 * (wp[k] + wp[k + 1]))
            wp = np.insert(wp, k + 1, mid, axis=0)
            inserted += 1
    durations_ms = np.round(np.asarray(alloc.durations_s) * 1000.0).astype(np.int64)
    res = certify_trajectory(settings, traj, record_stride=1)
    if not res.ok:  # the allocation's last certified scale: cannot differ, but never accept
        raise PlanningError(f"non-stop curve failed its final simulation test: "
                            f"{res.violations[0] if res.violations else res.status.value}")
    rotor, rotor_min, track = _per_leg_maxima(res, traj.breaks_s)
    return NonStopTiming(
        waypoints_m=wp, durations_ms=durations_ms, allocation=alloc,
        accepted=LegTest.of(float(np.sum(durations_ms)) / 1000.0, res), clearance=clear,
        inserted=inserted, certifications=runs[0], lower_bound=bound,
        per_leg_max_rotor_speed_rad_s=rotor, per_leg_max_tracking_error_m=track,
        per_leg_min_rotor_speed_rad_s=rotor_min)


def _per_leg_maxima(res, breaks_s: np.ndarray):
    """Per-segment (max commanded rotor speed, min, max tracking error) of a recorded run;
    the hold after the goal counts to the last segment."""
    seg = np.clip(np.searchsorted(breaks_s, res.t_s, side="right") - 1, 0, breaks_s.size - 2)
    k = breaks_s.size - 1
    cmd = res.rotor_command_rad_s
    rotor = np.full(k, np.nan)
    rotor_min = np.full(k, np.nan)
    track = np.full(k, np.nan)
    for n in range(k):
        sel = seg == n
        if sel.any():
            rotor[n] = float(cmd[sel].max())
            rotor_min[n] = float(cmd[sel].min())
            track[n] = float(res.tracking_error_m[sel].max())
    return rotor, rotor_min, track
