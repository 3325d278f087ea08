"""Reference trajectories the vehicle builds for itself: routes, transitions, brakes,
offboard stream pieces.

Everything is a :class:`qpsfly.dynamics.PiecewisePolynomial` in absolute sim time.

* A *full-stop leg* is the paper's sigma_3 blend ``p0 + sigma_3(tau / T) (p1 - p0)``.
* A *transition* starts from an arbitrary reference state (position, velocity,
  acceleration, jerk) and ends at rest at a target: the unique degree-7 polynomial with
  those 8 boundary conditions per axis. From rest it is exactly the sigma_3 leg, so a
  transition is what AUTO, LOITER, LAND, RTL and TAKEOFF all use for their first piece.
* An *offboard stream piece* (:func:`stream_piece`) is one SET_POSITION_TARGET sample held
  open-ended from its stamp: ``p + v tau + a tau^2/2`` plus jerk and snap terms that
  :func:`stream_feedforward` estimates from the last three samples' accelerations.
* A *catch-up* (:func:`catch_up`) joins the reference state to such a piece: the piece
  plus a correction that starts at the difference (position, velocity, acceleration, jerk)
  and dies out at rest in a given time, degree 7 -- or degree 6 with the position left
  free when the sample ignores position (a velocity command). :mod:`sim.offboard` times
  it within the shaping limits.

Default timing (legs without a DO_CHANGE_SPEED item, LAND, RTL, TAKEOFF, goto setpoints)
----------------------------------------------------------------------------------------
``T = max(2.1875 L / v_max, sqrt(7.5132 L / a_max), 1 s)``: the sigma_3 peak speed is
2.1875 L / T and its peak acceleration 7.5132 L / T^2, so the leg never exceeds the
conservative peak speed ``v_max`` (``SitlConfig.default_speed_m_s``, 2 m/s) nor a quarter of
the thrust margin, ``a_max = (4 b s_max^2 / m - g) / 4`` (3.6 m/s^2 for the paper's QPS).
"""

from __future__ import annotations

import math

import numpy as np

from qpsfly.dynamics.min_snap import min_snap_trajectory
from qpsfly.dynamics.params import QPSParams
from qpsfly.dynamics.trajectory import PiecewisePolynomial

__all__ = [
    "RouteReference",
    "brake",
    "brake_duration_s",
    "brake_target",
    "catch_up",
    "catch_up_correction",
    "default_leg_duration_s",
    "route_reference",
    "shift_coeffs",
    "stream_feedforward",
    "stream_piece",
    "transition",
    "transition_coeffs",
]

_SIGMA3_PEAK_SPEED = 2.1875
_SIGMA3_PEAK_ACCEL = 7.5132
_N_COEFFS = 8
#: A stream feed-forward estimate beyond these (a stream of jumps, not samples of a smooth
#: trajectory) is dropped.
STREAM_JERK_MAX_M_S3 = 100.0
STREAM_SNAP_MAX_M_S4 = 1000.0


def default_leg_duration_s(
    length_m: float, params: QPSParams, speed_m_s: float = 2.0, min_duration_s: float = 1.0
) -> float:
    """Conservative duration of a full-stop leg of ``length_m`` metres (module docstring)."""
    accel_max = max(0.25 * (params.max_thrust_n / params.mass_kg - params.gravity_m_s2), 0.2)
    length = max(float(length_m), 0.0)
    t_speed = _SIGMA3_PEAK_SPEED * length / speed_m_s
    t_accel = math.sqrt(_SIGMA3_PEAK_ACCEL * length / accel_max)
    return round(max(t_speed, t_accel, min_duration_s), 3)


def transition_coeffs(state: np.ndarray, target_m: np.ndarray, duration_s: float) -> np.ndarray:
    """Coefficients (3, 8) of the degree-7 rest-to-rest-style transition.

    Parameters
    ----------
    state : ndarray, shape (>=4, 3)
        Start position, velocity, acceleration, jerk (rows; snap ignored).
    target_m : ndarray, shape (3,)
        End position, reached at rest (velocity, acceleration, jerk zero).
    duration_s : float
        T > 0.

    Returns
    -------
    ndarray, shape (3, 8)
        Ascending powers of ``tau = t - t_start``.
    """
    s = np.asarray(state, dtype=float)
    p0, v0, a0, j0 = s[0], s[1], s[2], s[3]
    T = float(duration_s)
    c = np.zeros((3, _N_COEFFS))
    c[:, 0], c[:, 1], c[:, 2], c[:, 3] = p0, v0, a0 / 2.0, j0 / 6.0
    # rows: position, velocity, acceleration, jerk at tau = T for c4..c7
    k = np.arange(4, 8, dtype=float)
    A = np.stack([
        T**k,
        k * T ** (k - 1),
        k * (k - 1) * T ** (k - 2),
        k * (k - 1) * (k - 2) * T ** (k - 3),
    ])
    rhs = np.stack([
        np.asarray(target_m, float) - (p0 + v0 * T + a0 * T**2 / 2 + j0 * T**3 / 6),
        -(v0 + a0 * T + j0 * T**2 / 2),
        -(a0 + j0 * T),
        -j0,
    ])  # (4, 3)
    c[:, 4:] = np.linalg.solve(A, rhs).T
    return c


def _hold_coeffs(position_m: np.ndarray) -> np.ndarray:
    c = np.zeros((3, _N_COEFFS))
    c[:, 0] = position_m
    return c


def _sigma3_coeffs(p0: np.ndarray, p1: np.ndarray, duration_s: float) -> np.ndarray:
    return transition_coeffs(np.stack([p0, np.zeros(3), np.zeros(3), np.zeros(3)]), p1,
                             duration_s)


def transition(t0_s: float, state: np.ndarray, target_m, duration_s: float) -> PiecewisePolynomial:
    """From reference ``state`` (5, 3) at ``t0_s`` to rest at ``target_m`` in ``duration_s``,
    then hold there.

    From rest: the sigma_3 leg. From a moving state the motion (velocity, acceleration,
    jerk) is brought to rest in :func:`brake`'s time (when shorter than ``duration_s``) on
    top of the sigma_3 leg from the position: one degree-7 polynomial over a long
    duration would carry the initial acceleration far out before it turns (a goto sent
    while a climb is still settling swung metres down).
    """
    target = np.asarray(target_m, dtype=float)
    s = np.asarray(state, dtype=float)
    T = float(duration_s)
    t_stop = _brake_duration_s(s, 2.0)
    if float(np.linalg.norm(s[1:4])) < 1e-12 or t_stop >= T:
        coeffs = np.stack([transition_coeffs(s, target, T), _hold_coeffs(target)])
        return PiecewisePolynomial(np.array([t0_s, t0_s + T, np.inf]), coeffs)
    line = _sigma3_coeffs(s[0], target, T)
    motion = s[:4].copy()
    motion[0] = 0.0
    stop = transition_coeffs(motion, np.zeros(3), t_stop)
    coeffs = np.stack([line + stop, shift_coeffs(line, t_stop), _hold_coeffs(target)])
    return PiecewisePolynomial(np.array([t0_s, t0_s + t_stop, t0_s + T, np.inf]), coeffs)


def brake_duration_s(state: np.ndarray, decel_m_s2: float = 2.0) -> float:
    """How long :func:`brake` takes from the reference ``state``: max(1 s, 3 |v| / decel)."""
    return _brake_duration_s(np.asarray(state, dtype=float), decel_m_s2)


def _brake_duration_s(state: np.ndarray, decel_m_s2: float) -> float:
    return max(1.0, 3.0 * float(np.linalg.norm(state[1])) / decel_m_s2)


def brake_target(state: np.ndarray, decel_m_s2: float = 2.0) -> np.ndarray:
    """Where :func:`brake` comes to rest, (3,)."""
    s = np.asarray(state, dtype=float)
    return s[0] + s[1] * _brake_duration_s(s, decel_m_s2) / 2.0


def brake(t0_s: float, state: np.ndarray, decel_m_s2: float = 2.0) -> PiecewisePolynomial:
    """Stop smoothly from the reference ``state`` (5, 3): LOITER entry.

    The stop point is ``p + v T / 2`` with ``T = max(1 s, 3 |v| / decel)``.
    """
    s = np.asarray(state, dtype=float)
    speed = float(np.linalg.norm(s[1]))
    if speed < 1e-3 and float(np.linalg.norm(s[2])) < 1e-3:
        return PiecewisePolynomial.hold(s[0], t0_s)
    return transition(t0_s, s, brake_target(s, decel_m_s2), _brake_duration_s(s, decel_m_s2))


class RouteReference:
    """A timed route: sigma_3 full stops and minimum-snap chains.

    A full-stop leg into waypoint n is the sigma_3 leg from waypoint n - 1 (the first leg: a
    transition from ``state``). A maximal run of spline legs (``spline``) without a hold
    inside is one chain: :func:`qpsfly.dynamics.min_snap.min_snap_trajectory` through the
    waypoint before the run and the run's waypoints with their durations, at rest at both
    ends -- the construction the planner certified. A chain that starts the route starts at
    ``chain_start_m`` (the mission's point before it): the reference ``state`` must be at rest
    there up to a small offset, which a degree-7 correction, zero from the end of the first
    segment on, removes (``state`` exactly at rest at ``chain_start_m``: none).

    Parameters
    ----------
    t0_s : float
        Start (sim seconds).
    state : ndarray, shape (5, 3)
        The reference state at ``t0_s`` (the first leg starts from it).
    waypoints_m : ndarray, shape (n, 3)
        Local ENU waypoints, metres.
    durations_s : sequence of float, length n
        Leg duration into each waypoint.
    holds_s : sequence of float, length n
        Hold at each waypoint before the next leg.
    spline : sequence of bool, length n, optional
        Which legs are non-stop (default: none).
    chain_start_m : array_like, shape (3,), optional
        Where a chain starting at leg 0 starts (default: ``state``'s position).

    Attributes
    ----------
    trajectory : PiecewisePolynomial
    arrival_times_s : ndarray, shape (n,)
        When the reference reaches each waypoint (absolute sim seconds; at rest there for
        full stops and chain ends, passing through inside a chain).
    departure_times_s : ndarray, shape (n,)
        Arrival plus hold.
    """

    def __init__(self, t0_s, state, waypoints_m, durations_s, holds_s, spline=None,
                 chain_start_m=None):
        wps = np.asarray(waypoints_m, dtype=float).reshape(-1, 3)
        n_wp = len(wps)
        durations = [float(d) for d in durations_s]
        holds = [max(float(h), 0.0) for h in holds_s]
        flags = [False] * n_wp if spline is None else [bool(f) for f in spline]
        breaks = [float(t0_s)]
        coeffs = []
        arrivals, departures = [], []
        t = float(t0_s)
        start = np.asarray(state, dtype=float)
        n = 0
        while n < n_wp:
            if flags[n]:
                last = n
                while last + 1 < n_wp and flags[last + 1] and holds[last] == 0.0:
                    last += 1
                first_point = (np.asarray(chain_start_m, float) if n == 0 and
                               chain_start_m is not None else start[0] if n == 0
                               else wps[n - 1])
                chain = min_snap_trajectory(np.vstack([first_point, wps[n:last + 1]]),
                                            durations[n:last + 1], t)
                pieces = np.array(chain.coeffs, dtype=float)
                if n == 0:
                    offset = start[:4].copy()
                    offset[0] = offset[0] - first_point
                    if np.any(offset != 0.0):
                        pieces[0] += transition_coeffs(offset, np.zeros(3), durations[0])
                coeffs.extend(pieces)
                for k in range(n, last + 1):
                    t = float(chain.breaks_s[k - n + 1])
                    breaks.append(t)
                    arrivals.append(t)
                    departures.append(t)
                n = last + 1
            else:
                if n == 0:
                    coeffs.append(transition_coeffs(start, wps[n], durations[0]))
                else:
                    coeffs.append(_sigma3_coeffs(wps[n - 1], wps[n], durations[n]))
                t += durations[n]
                breaks.append(t)
                arrivals.append(t)
                departures.append(t)
                n += 1
            if holds[n - 1] > 0:
                coeffs.append(_hold_coeffs(wps[n - 1]))
                t += holds[n - 1]
                breaks.append(t)
                departures[-1] = t
        coeffs.append(_hold_coeffs(wps[-1]))
        breaks.append(np.inf)
        self.trajectory = PiecewisePolynomial(np.array(breaks), np.stack(coeffs))
        self.arrival_times_s = np.array(arrivals)
        self.departure_times_s = np.array(departures)


def route_reference(t0_s, state, waypoints_m, durations_s, holds_s, spline=None,
                    chain_start_m=None) -> RouteReference:
    """Functional alias of :class:`RouteReference`."""
    return RouteReference(t0_s, state, waypoints_m, durations_s, holds_s, spline,
                          chain_start_m)


def stream_feedforward(samples: list[tuple[float, np.ndarray]]
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Jerk and snap at the newest of up to three stream samples, from their accelerations.

    A SET_POSITION_TARGET carries position, velocity and acceleration only; the snap
    feed-forward controller also needs jerk and snap, or it lags a fast trajectory by
    tens of centimetres. The parabola through the last three (time, acceleration) samples
    gives both at the newest time (two samples: the difference quotient, zero snap).

    Parameters
    ----------
    samples : list of (t_s, acceleration (3,) m/s^2)
        Oldest first, honoured stamps, strictly increasing, spacing <= 0.1 s.

    Returns
    -------
    jerk_m_s3, snap_m_s4 : ndarray, shape (3,)
        Zeros when fewer than two samples, or when the estimate exceeds 100 m/s^3 or
        1000 m/s^4 (a stream of jumps, not samples of a smooth trajectory).
    """
    zero = np.zeros(3)
    if len(samples) < 2:
        return zero, zero
    (t1, a1), (t2, a2) = samples[-2], samples[-1]
    h1 = t2 - t1
    d1 = (a2 - a1) / h1
    jerk, snap = d1, zero
    if len(samples) >= 3:
        t0, a0 = samples[-3]
        h0 = t1 - t0
        snap = 2.0 * ((a2 - a1) / h1 - (a1 - a0) / h0) / (h0 + h1)
        jerk = d1 + 0.5 * snap * h1
    if (float(np.linalg.norm(jerk)) > STREAM_JERK_MAX_M_S3
            or float(np.linalg.norm(snap)) > STREAM_SNAP_MAX_M_S4):
        return zero, zero
    return jerk, snap


def stream_piece(t_now_s: float, t_sample_s: float, position_m, velocity_m_s, accel_m_s2,
                 jerk_m_s3=None, snap_m_s4=None) -> PiecewisePolynomial:
    """An offboard stream sample valid at ``t_sample_s`` as one open piece from ``t_now_s``.

    ``p + v tau + a tau^2/2 + j tau^3/6 + s tau^4/24`` with ``tau = t - t_sample_s``,
    re-expanded about ``t_now_s``: a sample stamped a little ahead of the clock is
    extrapolated backwards rather than clamped (a piece starting at its stamp would hold
    its position until then).

    Parameters
    ----------
    t_now_s, t_sample_s : float
        Seconds (absolute sim time).
    position_m, velocity_m_s, accel_m_s2 : array_like, shape (3,)
        The sample (ENU).
    jerk_m_s3, snap_m_s4 : array_like, shape (3,), optional
        Feed-forward estimates (default zero).
    """
    p, v, a = (np.asarray(x, dtype=float) for x in (position_m, velocity_m_s, accel_m_s2))
    j = np.zeros(3) if jerk_m_s3 is None else np.asarray(jerk_m_s3, dtype=float)
    s = np.zeros(3) if snap_m_s4 is None else np.asarray(snap_m_s4, dtype=float)
    tau = float(t_now_s) - float(t_sample_s)
    coeffs = np.zeros((1, 3, _N_COEFFS))
    coeffs[0, :, 0] = p + v * tau + a * tau**2 / 2 + j * tau**3 / 6 + s * tau**4 / 24
    coeffs[0, :, 1] = v + a * tau + j * tau**2 / 2 + s * tau**3 / 6
    coeffs[0, :, 2] = (a + j * tau + s * tau**2 / 2) / 2
    coeffs[0, :, 3] = (j + s * tau) / 6
    coeffs[0, :, 4] = s / 24
    return PiecewisePolynomial(np.array([float(t_now_s), np.inf]), coeffs)


def shift_coeffs(coeffs: np.ndarray, dt_s: float) -> np.ndarray:
    """Coefficients (3, 8) of the same polynomials re-expanded about ``tau = dt_s``.

    ``sum_i c_i (tau + dt)^i = sum_k c'_k tau^k`` with ``c'_k = sum_{i>=k} C(i, k) dt^(i-k) c_i``.
    """
    c = np.asarray(coeffs, dtype=float)
    n = c.shape[-1]
    out = np.zeros_like(c)
    for k in range(n):
        for i in range(k, n):
            out[..., k] += math.comb(i, k) * dt_s ** (i - k) * c[..., i]
    return out


def catch_up_correction(difference: np.ndarray, duration_s: float,
                        free_position: bool) -> np.ndarray:
    """Coefficients (3, 8) of a correction from ``difference`` to rest in ``duration_s``.

    Parameters
    ----------
    difference : ndarray, shape (>=4, 3)
        Reference minus command at the start: position (m), velocity (m/s), acceleration
        (m/s^2), jerk (m/s^3).
    duration_s : float
        T > 0.
    free_position : bool
        True: the position part starts at 0 and ends wherever it ends (velocity,
        acceleration and jerk zero at T; degree 6). False: everything zero at T (degree 7,
        :func:`transition_coeffs` to the origin).
    """
    d = np.asarray(difference, dtype=float)
    if not free_position:
        return transition_coeffs(d, np.zeros(3), duration_s)
    T = float(duration_s)
    v0, a0, j0 = d[1], d[2], d[3]
    c = np.zeros((3, _N_COEFFS))
    c[:, 1], c[:, 2], c[:, 3] = v0, a0 / 2.0, j0 / 6.0
    k = np.arange(4, 7, dtype=float)
    A = np.stack([k * T ** (k - 1), k * (k - 1) * T ** (k - 2),
                  k * (k - 1) * (k - 2) * T ** (k - 3)])
    rhs = np.stack([-(v0 + a0 * T + j0 * T**2 / 2), -(a0 + j0 * T), -j0])
    c[:, 4:7] = np.linalg.solve(A, rhs).T
    return c


def catch_up(t_now_s: float, state: np.ndarray, command: PiecewisePolynomial,
             durations_s, free_position: bool) -> PiecewisePolynomial:
    """From the reference ``state`` (5, 3) at ``t_now_s`` onto ``command``.

    ``command`` is one open piece starting at ``t_now_s`` (:func:`stream_piece`);
    ``durations_s`` is one duration (s) or one per axis (E, N, U): the horizontal and the
    vertical catch-up are timed apart, so a slow climb does not stretch a quick stop. Each
    axis is ``command + correction`` (:func:`catch_up_correction`) for its duration and then
    ``command`` (plus the correction's end position when ``free_position``, whose command
    position is taken as the reference's now): continuous in position, velocity,
    acceleration and jerk.
    """
    T = np.broadcast_to(np.asarray(durations_s, dtype=float), (3,)).copy()
    cmd = np.array(command.coeffs[0], dtype=float)
    start = np.asarray(command.evaluate(t_now_s), dtype=float)
    diff = np.asarray(state, dtype=float)[:4] - start[:4]
    if free_position:
        diff[0] = 0.0
        cmd[:, 0] = np.asarray(state, dtype=float)[0]
    heads, tails = np.zeros((3, _N_COEFFS)), np.zeros((3, _N_COEFFS))
    for axis in range(3):
        corr = catch_up_correction(diff, T[axis], free_position)[axis]
        heads[axis] = cmd[axis] + corr
        tails[axis] = shift_coeffs(cmd[axis], T[axis])
        tails[axis, 0] += np.polynomial.polynomial.polyval(T[axis], corr)
    offsets = [0.0, *sorted({float(x) for x in T})]
    coeffs = []
    for o in offsets:
        piece = np.zeros((3, _N_COEFFS))
        for axis in range(3):
            piece[axis] = (shift_coeffs(heads[axis], o) if o < T[axis]
                           else shift_coeffs(tails[axis], o - T[axis]))
        coeffs.append(piece)
    breaks = np.array([float(t_now_s) + o for o in offsets] + [np.inf])
    return PiecewisePolynomial(breaks, np.stack(coeffs))
