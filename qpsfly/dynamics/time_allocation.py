"""Segment durations for the minimum-snap reference under kinematic limits.

:func:`allocate_durations` returns whole-millisecond segment durations, as short in total as
it can find, such that :func:`~qpsfly.dynamics.min_snap.min_snap_trajectory` through the
waypoints with those durations respects every configured limit of a
:class:`~qpsfly.dynamics.limits.KinematicLimits` (horizontal speed, climb rate, descent
rate, thrust tilt; optionally a jerk bound) on the dense samples of
:func:`~qpsfly.dynamics.limits.trajectory_extrema`. Every candidate of the final stage is
judged after rounding up to whole milliseconds, so the returned durations are exactly the
checked ones.

Time scaling is the key fact: with every duration times alpha the min-snap shape is the same
(J scales by alpha^-7), velocity scales by 1/alpha, acceleration by 1/alpha^2 and jerk by
1/alpha^3, so each sample needs ``alpha >= need``: speed / limit for the speeds,
``sqrt((|a_h| / tan(tilt_max) - a_U) / g)`` for the tilt (``|a_h| / (g alpha^2 + a_U)``
falls with alpha), ``(|j| / j_max)^(1/3)`` for jerk. ``need(T)`` is scale-invariant
(``need(c T) = need(T) / c``), so a shape T is worth ``max need(T) * sum(T)`` seconds.
In drag (``drag``) the tilt needs the thrust that also overcomes the drag, which does not
scale so: its need is found numerically per sample (:func:`_tilt_need_in_drag`), ``worth``
and the stage-3 starting estimate become approximations, and the checks stay exact.

Method, three stages:

1. **Start.** Each segment gets its own rest-to-rest time: the trapezoid (or triangle) of
   its horizontal chord under the speed limit and ``a_max``, or its climb / descent over
   the rate limit if longer (at least 1 ms).
2. **Per-segment refinement of the shape.** ``min sum(T)`` subject to the per-segment
   maxima of ``need`` <= 1 (segments sampled at ``SHAPE_SAMPLES`` points of normalised
   time), over log-durations, by SLSQP with finite-difference gradients, each log-duration
   bounded between its chord time under the speed / rate limits (no segment can be faster)
   and ``SHAPE_STRETCH_MAX`` times its start. Shortening one segment alone moves its
   neighbours' speed peaks (the spline couples them), which is why a joint method is used
   and not per-segment bisection (a coordinate descent stalled 6 % higher in our tests).
   The better of the start and the SLSQP shape, by ``max need * sum``, is kept, so a
   failed solve costs time, never feasibility.
3. **Global scale by bisection.** Durations ``alpha * T``, rounded up to whole ms, checked
   on the dense ``dt_s`` samples (which stage 2 did not see) and by the optional
   ``certify(durations_s)`` hook (e.g. the planner's simulation test): alpha starts at the
   closed-form estimate and is bisected until the bracket is 1 ms of total time. Bisection
   assumes ``certify`` is monotone in alpha (slower never fails where faster passed). Last,
   so that the returned durations are the ones the limits and ``certify`` accepted.

The result is a local optimum of a non-convex problem: deterministic, not proven minimal.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np
from scipy.optimize import minimize

from qpsfly.dynamics.limits import (
    GRAVITY_M_S2,
    AirDrag,
    KinematicLimits,
    LimitUsage,
    TrajectoryExtrema,
    limit_usage,
    sample_times,
    sampled_velocity_acceleration,
    trajectory_extrema,
)
from qpsfly.dynamics.lower_bound import LowerBound, lower_bound_time, rest_to_rest_time
from qpsfly.dynamics.min_snap import min_snap_trajectory, normalised_coefficients
from qpsfly.dynamics.trajectory import MAX_DEGREE
from qpsfly.errors import DynamicsError

__all__ = ["Allocation", "allocate_durations"]

#: Samples per segment (equal steps of normalised time) in the stage-2 shape search.
SHAPE_SAMPLES = 48
#: Stage-2 bound: no segment grows beyond this many times its (feasible) start.
SHAPE_STRETCH_MAX = 10.0
#: Stage-2 SLSQP iteration cap.
SHAPE_MAX_ITERATIONS = 100
#: Shortest segment considered, seconds (the wire carries whole milliseconds).
MIN_SEGMENT_S = 1e-3
#: Global-scale bisection stops when the bracket is this narrow in total time, seconds.
_GLOBAL_TOLERANCE_S = 1e-3
#: Doublings of the global scale tried before giving up on ``certify``.
_MAX_DOUBLINGS = 8


@dataclass(frozen=True)
class Allocation:
    """Segment durations for the min-snap reference and how they were found.

    Attributes
    ----------
    durations_s : ndarray, shape (N - 1,)
        Whole milliseconds, seconds (read-only).
    total_s : float
        Their sum, seconds.
    lower_bound : LowerBound
        T_lb of the same waypoints and limits.
    ratio : float
        ``total_s / lower_bound.T_lb`` (inf if T_lb is 0).
    initial_total_s : float
        Sum of the stage-1 per-segment rest-to-rest times, seconds.
    start_need : float
        Time scale the stage-1 durations need on the stage-2 grid: ``start_need *
        initial_total_s`` is what stage 1 alone, globally scaled, would take.
    global_scale : float
        Stage-3 alpha applied to the stage-2 shape.
    evaluations : int
        Min-snap solves with a limit check, all stages.
    extrema : TrajectoryExtrema
        Of the returned trajectory; with ``drag``, its tilt is that of the thrust that also
        overcomes the drag.
    usage : LimitUsage
        Of the returned trajectory (every configured ratio <= 1).
    jerk_max_m_s3 : float or None
        The jerk bound that was enforced, if any.
    certified : bool or None
        Whether ``certify`` accepted the returned durations (None without a hook).
    """

    durations_s: np.ndarray
    total_s: float
    lower_bound: LowerBound
    ratio: float
    initial_total_s: float
    start_need: float
    global_scale: float
    evaluations: int
    extrema: TrajectoryExtrema
    usage: LimitUsage
    jerk_max_m_s3: float | None
    certified: bool | None


#: Bisection steps of the tilt need in drag and wind (log scale over a bracket of 2^10:
#: 0.04 %).
_DRAG_NEED_STEPS = 14
#: Doublings of a sample's drag bracket before it counts as unflyable (need = inf); SLSQP
#: may try durations that put samples at 1e10 m/s.
_DRAG_NEED_DOUBLINGS = 64


def _tilt_need_in_drag(v: np.ndarray, a: np.ndarray, tan_max: float, gravity: float,
                       drag: AirDrag) -> np.ndarray:
    """Smallest time scale alpha (to 0.04 %, from above) at which the thrust of each sample
    slowed by alpha, ``a / alpha^2 + drag(v / alpha) + g e_U``, is within the tilt limit.

    Multiplied by alpha^2 the test is ``|f_h| <= tan_max (g alpha^2 + f_U)`` with ``f = a +
    alpha^2 drag(v / alpha)`` (:meth:`AirDrag.scaled_accel`), taken to be feasible from the
    answer up (slower flight needs less thrust, down to the hover in the wind; with a
    tailwind near the wind's speed a slower vehicle meets more air, so there the answer is
    only a shaping estimate: the dense check and the simulation stay exact). Drag breaks the time
    scaling's invariance. In calm air ``f = A + alpha B`` (``A = a + quadratic |v| v``,
    ``B = linear v``): the triangle inequality gives a feasible alpha in closed form, from
    which safeguarded Newton steps on ``tan_max (g alpha^2 + f_U) - |f_h|`` come down to
    the answer, never below it (compiled: it runs on every stage-2 evaluation). In wind
    alpha is bisected in log scale, from twice the drag-free need doubled until feasible.
    """
    if not any(drag.wind_m_s):
        return _tilt_need_calm(v, a, tan_max, gravity, drag)
    start = _tilt_need_drag_free(a, tan_max, gravity)

    def feasible(alpha):
        f = a + drag.scaled_accel(v, alpha)
        return np.hypot(f[..., 0], f[..., 1]) <= tan_max * (gravity * alpha * alpha + f[..., 2])

    hi = np.maximum(2.0 * start, 1e-2)
    for _ in range(_DRAG_NEED_DOUBLINGS):
        bad = ~feasible(hi)
        if not bad.any():
            break
        hi = np.where(bad, 2.0 * hi, hi)
    flyable = feasible(hi)  # else not even hovering in the wind holds the tilt
    hi = np.where(flyable, hi, 1.0)  # (a finite stand-in, never returned)
    lo = hi / 1024.0
    for _ in range(_DRAG_NEED_STEPS):
        mid = np.sqrt(lo * hi)
        ok = feasible(mid)
        hi = np.where(ok, mid, hi)
        lo = np.where(ok, lo, mid)
    return np.where(flyable, hi, np.inf)


def _tilt_need_drag_free(a: np.ndarray, tan_max: float, gravity: float) -> np.ndarray:
    """The tilt's time scale without drag: ``sqrt((|a_h| / tan_max - a_U) / g)``."""
    excess = np.hypot(a[..., 0], a[..., 1]) / tan_max - a[..., 2]
    return np.sqrt(np.clip(excess, 0.0, None) / gravity)


def _tilt_need_calm(v: np.ndarray, a: np.ndarray, tan_max: float, gravity: float,
                    drag: AirDrag) -> np.ndarray:
    """:func:`_tilt_need_in_drag` in calm air (see there), by :func:`_tilt_need_calm_kernel`."""
    shape = v.shape[:-1]
    out = np.empty(int(np.prod(shape)))
    _tilt_need_calm_kernel(np.ascontiguousarray(v, dtype=float).reshape(-1, 3),
                           np.ascontiguousarray(a, dtype=float).reshape(-1, 3),
                           float(tan_max), float(gravity), float(drag.linear_per_s),
                           float(drag.quadratic_per_m), out)
    return out.reshape(shape)


@numba.njit(cache=True)
def _tilt_need_calm_kernel(v, a, tan_max, gravity, linear, quadratic, out):
    """Per sample (rows of ``v``, ``a``): alpha from the closed-form feasible bound, then
    Newton steps on the margin ``m(alpha) = tan_max (g alpha^2 + f_U) - |f_h|`` (``f = A +
    alpha B``) from above, each kept only if feasible, else the bracket [infeasible,
    feasible] is halved; until a step or the bracket is below 1e-10 of alpha (at most 60
    steps)."""
    quad = tan_max * gravity
    for i in range(v.shape[0]):
        vx, vy, vz = v[i, 0], v[i, 1], v[i, 2]
        v_h = math.sqrt(vx * vx + vy * vy)
        q = quadratic * math.sqrt(vx * vx + vy * vy + vz * vz)
        ax, ay, az = a[i, 0] + q * vx, a[i, 1] + q * vy, a[i, 2] + q * vz
        bx, by, bz = linear * vx, linear * vy, linear * vz
        # |A_h + alpha B_h| <= |A_h| + alpha |B_h|: feasible from the larger root of
        # tan g alpha^2 + (tan B_U - |B_h|) alpha + (tan A_U - |A_h|) (anywhere without one);
        # right of the margin's largest root it is convex wherever |f_h| > |B_h|^2 / (2 tan
        # g) (a few cm/s^2), so Newton from there does not step over that root
        lin = tan_max * bz - linear * v_h
        const = tan_max * az - math.sqrt(ax * ax + ay * ay)
        disc = max(lin * lin - 4.0 * quad * const, 0.0)
        alpha = max((math.sqrt(disc) - lin) / (2.0 * quad), 0.0)
        below = 0.0
        for _ in range(60):
            if alpha <= 0.0:
                break
            fx, fy = ax + alpha * bx, ay + alpha * by
            f_h = math.sqrt(fx * fx + fy * fy)
            value = tan_max * (gravity * alpha * alpha + az + alpha * bz) - f_h
            slope = tan_max * (2.0 * gravity * alpha + bz)
            if f_h > 0.0:
                slope -= (fx * bx + fy * by) / f_h
            step = value / slope if slope > 0.0 else alpha
            if step <= 1e-10 * alpha or alpha - below <= 1e-10 * alpha:
                break  # at the root (value >= 0: alpha is feasible) or bracketed to it
            trial = alpha - step
            if not below < trial:
                trial = 0.5 * (below + alpha)
            fx, fy = ax + trial * bx, ay + trial * by
            if tan_max * (gravity * trial * trial + az + trial * bz) >= math.sqrt(
                    fx * fx + fy * fy):
                alpha = trial  # never below the answer
            else:
                below = trial
        out[i] = alpha


def _need(v: np.ndarray, a: np.ndarray, j: np.ndarray | None, limits: KinematicLimits,
          jerk_max: float | None, gravity: float, drag: AirDrag | None = None) -> np.ndarray:
    """Time scale each sample needs, ``(...,)`` from velocity / accel. / jerk ``(..., 3)``.

    Without drag each need is exact and scale-invariant; the tilt need in ``drag`` is found
    by :func:`_tilt_need_in_drag`.
    """
    need = np.zeros(v.shape[:-1])
    if limits.horizontal_speed_max_m_s is not None:
        need = np.maximum(need, np.hypot(v[..., 0], v[..., 1]) / limits.horizontal_speed_max_m_s)
    if limits.climb_rate_max_m_s is not None:
        need = np.maximum(need, v[..., 2] / limits.climb_rate_max_m_s)
    if limits.descent_rate_max_m_s is not None:
        need = np.maximum(need, -v[..., 2] / limits.descent_rate_max_m_s)
    if limits.tilt_max_deg is not None:
        tan_max = math.tan(math.radians(limits.tilt_max_deg))
        need = np.maximum(need, _tilt_need_drag_free(a, tan_max, gravity) if drag is None
                          else _tilt_need_in_drag(v, a, tan_max, gravity, drag))
    if jerk_max is not None and j is not None:
        need = np.maximum(need, np.cbrt(np.linalg.norm(j, axis=-1) / jerk_max))
    return need


def _normalised_vandermonde(n_samples: int) -> np.ndarray:
    """(3, n + 1, 8): d/ds^d of s^0..s^7 at n + 1 equal steps of [0, 1], d = 1, 2, 3."""
    s = np.linspace(0.0, 1.0, n_samples + 1)
    powers = np.arange(MAX_DEGREE + 1)
    out = np.zeros((3, s.size, powers.size))
    for d in (1, 2, 3):
        factor = np.array([math.perm(int(p), d) for p in powers], dtype=float)
        out[d - 1] = factor * s[:, None] ** np.clip(powers - d, 0, None)
    return out


class _Problem:
    """The waypoints, limits and sampling of one allocation, and its evaluation counter."""

    def __init__(self, waypoints, limits, jerk_max, dt_s, gravity, drag=None):
        self.waypoints = waypoints
        self.limits = limits
        self.drag = drag
        self.jerk_max = jerk_max
        self.dt_s = dt_s
        self.gravity = gravity
        self.evaluations = 0
        # (3, 8, S): the derivative rows of _normalised_vandermonde, transposed for matmul
        self.vander_t = np.ascontiguousarray(
            _normalised_vandermonde(SHAPE_SAMPLES).transpose(0, 2, 1))

    def segment_need(self, durations_s: np.ndarray) -> np.ndarray:
        """Per-segment max of ``need`` on the normalised grid, shape (K,)."""
        self.evaluations += 1
        b = normalised_coefficients(self.waypoints, durations_s)  # (K, 3, 8)
        t = durations_s[:, None, None]
        # (K, 3, 8) @ (8, S) -> (K, S, 3); matmul, not einsum: 10x faster at these sizes
        v = (b @ self.vander_t[0]).transpose(0, 2, 1) / t
        a = (b @ self.vander_t[1]).transpose(0, 2, 1) / t**2
        j = None
        if self.jerk_max is not None:
            j = (b @ self.vander_t[2]).transpose(0, 2, 1) / t**3
        return _need(v, a, j, self.limits, self.jerk_max, self.gravity, self.drag).max(axis=1)

    def dense_need(self, durations_s: np.ndarray) -> float:
        """Max of ``need`` on the dense ``dt_s`` grid (the closed-form scale estimate)."""
        pp = min_snap_trajectory(self.waypoints, durations_s)
        _, v, a = sampled_velocity_acceleration(pp, self.dt_s)
        j = None if self.jerk_max is None else _jerk(pp, self.dt_s)
        return float(np.max(_need(v, a, j, self.limits, self.jerk_max, self.gravity,
                                  self.drag)))

    def holds(self, durations_ms: np.ndarray) -> bool:
        """Every configured limit holds on the dense samples (the official measure)."""
        self.evaluations += 1
        pp = min_snap_trajectory(self.waypoints, durations_ms / 1000.0)
        extrema = trajectory_extrema(pp, self.dt_s, self.gravity, self.drag)
        if limit_usage(extrema, self.limits).worst > 1.0:
            return False
        return self.jerk_max is None or float(
            np.max(np.linalg.norm(_jerk(pp, self.dt_s), axis=1))) <= self.jerk_max


def _jerk(pp, dt_s: float) -> np.ndarray:
    """Jerk (n, 3) on the dense grid of :func:`sample_times`."""
    piece, tau = sample_times(pp.breaks_s, dt_s)
    c = pp.derivative_coeffs()[:, 3][piece]  # (n, 3, 8)
    jerk = np.zeros((piece.size, 3))
    for k in range(c.shape[-1] - 1, -1, -1):
        jerk = jerk * tau[:, None] + c[..., k]
    return jerk


def _to_ms(durations_s: np.ndarray) -> np.ndarray:
    # round() first so that float noise (alpha * T = 1.0000000002 s) is not pushed to 1.001 s
    return np.maximum(np.ceil(np.round(durations_s * 1000.0, 6)), 1.0)


def _chord_times(delta: np.ndarray, limits: KinematicLimits) -> np.ndarray:
    """Per-segment time below which a speed or rate limit must break: chord / limit, s."""
    floor = np.zeros(delta.shape[0])
    for length, limit in (
        (np.hypot(delta[:, 0], delta[:, 1]), limits.horizontal_speed_max_m_s),
        (np.clip(delta[:, 2], 0.0, None), limits.climb_rate_max_m_s),
        (np.clip(-delta[:, 2], 0.0, None), limits.descent_rate_max_m_s),
    ):
        if limit is not None:
            floor = np.maximum(floor, length / limit)
    return floor


def _refine_shape(problem: _Problem, t0: np.ndarray, floor_s: np.ndarray) -> np.ndarray:
    """Stage 2: SLSQP on log-durations; returns the better shape by max need * sum."""

    def worth(t: np.ndarray) -> float:
        return float(np.max(problem.segment_need(t)) * np.sum(t))

    start_scale = float(np.max(problem.segment_need(t0)))
    if t0.size < 2 or start_scale <= 0.0:
        return t0
    x0 = np.log(t0 * start_scale)  # feasible start on the grid
    lower = np.log(np.maximum(floor_s, MIN_SEGMENT_S))
    upper = np.maximum(np.log(SHAPE_STRETCH_MAX * t0 * start_scale), lower + 1e-6)
    x0 = np.clip(x0, lower, upper)
    result = minimize(
        lambda x: float(np.sum(np.exp(x))),
        x0,
        jac=lambda x: np.exp(x),
        method="SLSQP",
        bounds=list(zip(lower, upper)),
        constraints=[{"type": "ineq", "fun": lambda x: 1.0 - problem.segment_need(np.exp(x))}],
        options={"maxiter": SHAPE_MAX_ITERATIONS, "ftol": 1e-6},
    )
    if not np.all(np.isfinite(result.x)):
        return t0
    refined = np.exp(result.x)
    return refined if worth(refined) < worth(t0) else t0


def allocate_durations(
    waypoints_m,
    limits: KinematicLimits,
    a_max_m_s2: float,
    *,
    jerk_max_m_s3: float | None = None,
    certify: Callable[[np.ndarray], bool] | None = None,
    dt_s: float = 0.01,
    gravity: float = GRAVITY_M_S2,
    refine: bool = True,
    drag: AirDrag | None = None,
) -> Allocation:
    """Whole-millisecond durations of the fastest limit-respecting min-snap trajectory found.

    Parameters
    ----------
    waypoints_m : array_like, shape (N, 3)
        ENU metres, N >= 2.
    limits : KinematicLimits
        At least one limit (or ``jerk_max_m_s3``) must be configured.
    a_max_m_s2 : float
        Horizontal acceleration for the stage-1 rest-to-rest times and the lower bound,
        m/s^2 (:func:`~qpsfly.dynamics.limits.max_horizontal_accel`).
    jerk_max_m_s3 : float or None
        Optional bound on |jerk|, m/s^3.
    certify : callable or None
        ``certify(durations_s) -> bool``, an extra test the global bisection honours (see
        the module docstring); called only on durations that already meet the limits.
    dt_s : float
        Largest sample spacing of the final limit check, seconds.
    gravity : float
        m/s^2.
    refine : bool
        Run stage 2 (False: the start shape, globally scaled).
    drag : AirDrag or None
        The air the vehicle flies in: the tilt limit then holds for the thrust that
        overcomes it (every stage, and the returned ``extrema``); None: the reference's
        own acceleration (the drag-free plant).

    Returns
    -------
    Allocation

    Raises
    ------
    DynamicsError
        Bad waypoints or parameters, nothing configured to allocate against, or a
        ``certify`` that refuses every scale tried.
    """
    wp = np.asarray(waypoints_m, dtype=float)
    bound = lower_bound_time(wp, limits, a_max_m_s2)  # validates waypoints and a_max
    a_max = float(a_max_m_s2)
    if jerk_max_m_s3 is not None:
        jerk_max_m_s3 = float(jerk_max_m_s3)
        if not math.isfinite(jerk_max_m_s3) or jerk_max_m_s3 <= 0.0:
            raise DynamicsError(f"jerk_max must be finite and > 0 m/s^3, got {jerk_max_m_s3!r}")
    configured = (limits.horizontal_speed_max_m_s, limits.climb_rate_max_m_s,
                  limits.descent_rate_max_m_s, limits.tilt_max_deg, jerk_max_m_s3)
    if all(v is None for v in configured):
        raise DynamicsError("time allocation needs at least one configured limit")
    dt = float(dt_s)
    g = float(gravity)
    if not math.isfinite(dt) or dt <= 0.0:
        raise DynamicsError(f"sample spacing must be finite and > 0 s, got {dt_s!r}")
    if not math.isfinite(g) or g <= 0.0:
        raise DynamicsError(f"gravity must be finite and > 0 m/s^2, got {gravity!r}")
    problem = _Problem(wp, limits, jerk_max_m_s3, dt, g, drag)

    # Stage 1: per-segment rest-to-rest times.
    delta = np.diff(wp, axis=0)
    chord_h = np.hypot(delta[:, 0], delta[:, 1])
    floor_s = _chord_times(delta, limits)
    t0 = np.array([rest_to_rest_time(float(c), limits.horizontal_speed_max_m_s, a_max)
                   for c in chord_h])
    t0 = np.maximum(np.maximum(t0, floor_s), MIN_SEGMENT_S)
    initial_total = float(np.sum(t0))

    # Stage 2: the shape.
    shape = _refine_shape(problem, t0, floor_s) if refine else t0
    # Stage 3: global scale by bisection on the rounded durations.
    alpha, ms = _global_scale(problem, shape, certify, skip_slack=True)
    if not problem.holds(ms):  # rounding defeated the slack shortcut: search checking all
        alpha, ms = _global_scale(problem, shape, certify, skip_slack=False)

    durations = ms / 1000.0
    durations.setflags(write=False)
    extrema = trajectory_extrema(min_snap_trajectory(wp, durations), dt, g, drag)
    total = float(np.sum(ms)) / 1000.0
    return Allocation(
        durations_s=durations,
        total_s=total,
        lower_bound=bound,
        ratio=total / bound.T_lb if bound.T_lb > 0 else math.inf,
        initial_total_s=initial_total,
        start_need=float(np.max(problem.segment_need(t0))),
        global_scale=alpha,
        evaluations=problem.evaluations,
        extrema=extrema,
        usage=limit_usage(extrema, limits),
        jerk_max_m_s3=jerk_max_m_s3,
        certified=None if certify is None else True,
    )


def _global_scale(problem: _Problem, shape: np.ndarray, certify, *, skip_slack: bool
                  ) -> tuple[float, np.ndarray]:
    """Stage 3: the smallest alpha (to 1 ms of total) whose rounded ``alpha * shape`` passes.

    With ``skip_slack`` the dense limit check is skipped at twice a scale where it passed
    (speeds at most half their limit there), so a ``certify`` that keeps refusing does not
    cost dense checks of ever longer trajectories; the caller re-checks the result.
    """
    limits_hold_from = math.inf

    def feasible(alpha: float) -> bool:
        nonlocal limits_hold_from
        ms = _to_ms(alpha * shape)
        if not (skip_slack and alpha >= 2.0 * limits_hold_from):
            if not problem.holds(ms):
                return False
            limits_hold_from = min(limits_hold_from, alpha)
        return certify is None or bool(certify(ms / 1000.0))

    estimate = problem.dense_need(shape)
    if not estimate > 0.0:
        estimate = 1.0  # nothing moves (all waypoints equal): any scale holds
    hi = estimate * 1.001
    for _ in range(_MAX_DOUBLINGS):
        if feasible(hi):
            break
        hi *= 2.0
    else:
        raise DynamicsError(
            f"no feasible time scale up to {hi:.3g} x the refined durations "
            "(certify keeps refusing)"
        )
    lo = estimate * 0.99
    while np.any(_to_ms(lo * shape) > 1.0) and feasible(lo):
        hi, lo = lo, lo * 0.5
    shape_total = float(np.sum(shape))
    while (hi - lo) * shape_total > _GLOBAL_TOLERANCE_S:
        mid = 0.5 * (lo + hi)
        if feasible(mid):
            hi = mid
        else:
            lo = mid
    return hi, _to_ms(hi * shape)
