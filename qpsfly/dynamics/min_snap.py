"""The non-stop reference: the minimum-snap piecewise polynomial through timed waypoints.

Contract
--------
Non-stop flight is one fixed construction: the minimum-snap piecewise polynomial (degree 7,
continuous to snap) through the waypoints with given segment durations, at rest (velocity,
acceleration and jerk zero) only at the first and the last waypoint. It is a pure function
of the wire-quantised waypoints and the whole-millisecond durations; the planner and the
vehicle both call it, so it is deterministic: the same inputs give bit-identical
coefficients (no iterative solver, no random start, no threads in the solve).

Construction
------------
Among all piecewise polynomials of degree 7 with pieces on ``[t_k, t_k + T_k]`` that pass
through the waypoints, rest at both ends and are continuous in derivatives 1..4 at the
interior knots, :func:`min_snap_trajectory` returns the one minimising

    J = sum_k integral_0^{T_k} |p''''(tau)|^2 dtau.

The optimum is C6 at the interior knots (the natural conditions of the variational problem;
the seventh derivative jumps), which the tests check. With one segment (two waypoints) it
is the rest-to-rest degree-7 polynomial, i.e. exactly the sigma_3 blend.

Solver
------
The reduced, unconstrained form (Richter, Bry and Roy, "Polynomial trajectory planning for
aggressive quadrotor flight in dense indoor environments", ISRR 2013): each piece is the
degree-7 Hermite interpolant of its end states (position, velocity, acceleration, jerk) in
normalised time ``s = tau / T_k`` in [0, 1], so continuity of derivatives 0..3 holds by
construction and the only unknowns are the velocity, acceleration and jerk at the N - 2
interior knots. J is then a quadratic form in those unknowns whose Hessian is block
tridiagonal (3 x 3 blocks), i.e. banded with half bandwidth 5 and symmetric positive
definite. It is solved by a banded Cholesky factorisation (``scipy.linalg.solveh_banded``,
LAPACK ``pbsv``) after a symmetric diagonal (Jacobi) scaling, which removes the T_k^-7 ...
T_k^-1 spread of magnitudes between segments and derivative orders. Chosen over a sparse
KKT system because it has 3 (N - 2) unknowns instead of 8 (N - 1) coefficients plus
multipliers per axis, is positive definite (Cholesky, no pivoting, one fixed operation
order, hence bit-reproducible), costs O(N) time and memory, and solves all three axes with
one factorisation. About 10 ms for 2000 segments (``tools/bench_min_snap.py``).

Range: the pieces are stored in the kernel's monomial form, which loses accuracy when a long
piece follows much shorter ones: waypoints are met to ~1e-10 m with durations within a
factor ~100 of each other, ~1e-5 m at a factor 1000. A piece missing its end waypoint by
more than ``END_TOLERANCE_M`` raises DynamicsError instead of returning a wrong reference.
"""

from __future__ import annotations

from fractions import Fraction
from math import factorial

import numpy as np
from scipy.linalg import LinAlgError, solveh_banded

from qpsfly.dynamics.trajectory import MAX_DEGREE, PiecewisePolynomial
from qpsfly.errors import DynamicsError

__all__ = [
    "min_snap_trajectory",
    "normalised_coefficients",
    "snap_cost",
    "trajectory_from_knot_derivatives",
]

#: Largest floating-point miss of a waypoint accepted at the end of a piece, metres.
END_TOLERANCE_M = 1e-6

_N_COEFFS = MAX_DEGREE + 1  # 8
_N_END = 4  # end-state orders per knot: position, velocity, acceleration, jerk
#: Half bandwidth of the reduced Hessian: a knot's 3 unknowns couple to the next knot's 3.
_HALF_BANDWIDTH = 5


def _exact_inverse(matrix: list[list[Fraction]]) -> list[list[Fraction]]:
    """Gauss-Jordan inverse in exact rational arithmetic (8 x 8, at import)."""
    n = len(matrix)
    aug = [row[:] + [Fraction(int(i == j)) for j in range(n)] for i, row in enumerate(matrix)]
    for col in range(n):
        pivot = next(r for r in range(col, n) if aug[r][col] != 0)
        aug[col], aug[pivot] = aug[pivot], aug[col]
        inv_p = 1 / aug[col][col]
        aug[col] = [v * inv_p for v in aug[col]]
        for r in range(n):
            if r != col and aug[r][col] != 0:
                f = aug[r][col]
                aug[r] = [a - f * b for a, b in zip(aug[r], aug[col])]
    return [row[n:] for row in aug]


def _normalised_matrices() -> tuple[np.ndarray, np.ndarray]:
    """(H, M) for a piece in normalised time s in [0, 1], computed exactly, then rounded.

    ``b = H e`` maps the end states ``e = [q(0), q'(0), q''(0), q'''(0), q(1), ..., q'''(1)]``
    to the ascending coefficients of ``q(s)``; ``e^T M e = integral_0^1 q''''(s)^2 ds``.
    """
    n = _N_COEFFS
    hermite = [[Fraction(0)] * n for _ in range(n)]
    for d in range(_N_END):
        hermite[d][d] = Fraction(factorial(d))
        for j in range(d, n):
            hermite[_N_END + d][j] = Fraction(factorial(j), factorial(j - d))
    h = _exact_inverse(hermite)
    q = [[Fraction(0)] * n for _ in range(n)]
    for i in range(4, n):
        for j in range(4, n):
            q[i][j] = Fraction(
                factorial(i) // factorial(i - 4) * (factorial(j) // factorial(j - 4)), i + j - 7
            )
    m = [
        [sum(h[a][i] * q[a][b] * h[b][j] for a in range(n) for b in range(n)) for j in range(n)]
        for i in range(n)
    ]
    return np.array(h, dtype=float), np.array(m, dtype=float)


_H, _M = _normalised_matrices()
#: Derivative order of each end-state entry of ``e``.
_ORDER = np.arange(2 * _N_END) % _N_END
#: Entries of ``e`` that are unknowns when the knot is interior (velocity, accel., jerk).
_FREE = np.array([1, 2, 3, 5, 6, 7])
#: The upper triangle (l1 <= l2) of a piece's 6 x 6 block of free end states.
_TRI_L1, _TRI_L2 = np.triu_indices(6)


def _check_inputs(waypoints_m, durations_s, t0_s) -> tuple[np.ndarray, np.ndarray, float]:
    waypoints = np.asarray(waypoints_m, dtype=float)
    durations = np.asarray(durations_s, dtype=float)
    if waypoints.ndim != 2 or waypoints.shape[1] != 3:
        raise DynamicsError(f"waypoints must have shape (N, 3), got {waypoints.shape}")
    if waypoints.shape[0] < 2:
        raise DynamicsError(f"a trajectory needs at least 2 waypoints, got {waypoints.shape[0]}")
    if durations.shape != (waypoints.shape[0] - 1,):
        raise DynamicsError(
            f"need one duration per segment: {waypoints.shape[0]} waypoints need "
            f"{waypoints.shape[0] - 1} durations, got shape {durations.shape}"
        )
    if not np.all(np.isfinite(waypoints)):
        raise DynamicsError("waypoints must be finite")
    if not np.all(np.isfinite(durations)) or not np.all(durations > 0):
        raise DynamicsError("segment durations must be finite and > 0 s")
    t0 = float(t0_s)
    if not np.isfinite(t0):
        raise DynamicsError(f"start time must be finite, got {t0_s!r}")
    return waypoints, durations, t0


def _end_states(states: np.ndarray, durations: np.ndarray) -> np.ndarray:
    """Normalised end states e (K, 8, 3) of every piece from the knot states (N, 4, 3)."""
    scale = durations[:, None] ** _ORDER[None, :]  # (K, 8): T^d for each entry of e
    e = np.empty((durations.size, 2 * _N_END, 3))
    e[:, :_N_END] = states[:-1]
    e[:, _N_END:] = states[1:]
    e *= scale[:, :, None]
    return e


def _assemble(waypoints: np.ndarray, knot_derivatives: np.ndarray, durations: np.ndarray,
              t0: float) -> PiecewisePolynomial:
    """Hermite pieces from the end states at every knot (N, 4, 3): p, v, a, j."""
    e = _end_states(knot_derivatives, durations)
    b = (_H @ e).transpose(0, 2, 1)  # (K, 3, 8) normalised coefficients
    coeffs = b / (durations[:, None, None] ** np.arange(_N_COEFFS)[None, None, :])
    coeffs[:, :, 0] = waypoints[:-1]
    # The end of each piece is the next waypoint in exact arithmetic; in floats the
    # monomial form loses it when a long piece follows knot derivatives set by much shorter
    # neighbours (cancellation ~ (T_long / T_short)^3). Evaluate as the kernel does, refuse.
    end = coeffs[:, :, MAX_DEGREE]
    for j in range(MAX_DEGREE - 1, -1, -1):
        end = end * durations[:, None] + coeffs[:, :, j]
    miss = float(np.max(np.abs(end - waypoints[1:])))
    if not miss <= END_TOLERANCE_M:
        raise DynamicsError(
            f"minimum-snap pieces miss a waypoint by {miss:.3g} m in floating point: segment "
            f"durations span {durations.min():.3g} .. {durations.max():.3g} s, too wide a range"
        )
    breaks = np.concatenate([[t0], t0 + np.cumsum(durations)])
    return PiecewisePolynomial(breaks, coeffs)


def trajectory_from_knot_derivatives(
    waypoints_m, knot_derivatives, durations_s, t0_s: float = 0.0
) -> PiecewisePolynomial:
    """The degree-7 Hermite pieces through the waypoints with given knot derivatives.

    Parameters
    ----------
    waypoints_m : array_like, shape (N, 3)
        Knot positions, ENU metres.
    knot_derivatives : array_like, shape (N, 3, 3)
        Velocity (m/s), acceleration (m/s^2) and jerk (m/s^3) at each knot, ENU.
    durations_s : array_like, shape (N - 1,)
        Segment durations, seconds, > 0.
    t0_s : float
        Time of the first waypoint, seconds.

    Returns
    -------
    PiecewisePolynomial
        C3 everywhere; :func:`min_snap_trajectory` is this with the optimal interior
        derivatives and zeros at the ends.
    """
    waypoints, durations, t0 = _check_inputs(waypoints_m, durations_s, t0_s)
    derivs = np.asarray(knot_derivatives, dtype=float)
    if derivs.shape != (waypoints.shape[0], 3, 3):
        raise DynamicsError(
            f"knot derivatives must have shape ({waypoints.shape[0]}, 3, 3), got {derivs.shape}"
        )
    if not np.all(np.isfinite(derivs)):
        raise DynamicsError("knot derivatives must be finite")
    states = np.concatenate([waypoints[:, None, :], derivs], axis=1)
    return _assemble(waypoints, states, durations, t0)


def min_snap_trajectory(waypoints_m, durations_s, t0_s: float = 0.0) -> PiecewisePolynomial:
    """The minimum-snap reference through the waypoints, at rest only at both ends.

    Parameters
    ----------
    waypoints_m : array_like, shape (N, 3)
        Waypoints, ENU metres, N >= 2 (consecutive repeats are allowed).
    durations_s : array_like, shape (N - 1,)
        Segment durations, seconds, > 0 (the planner passes whole milliseconds).
    t0_s : float
        Time of the first waypoint, seconds; the coefficients do not depend on it.

    Returns
    -------
    PiecewisePolynomial
        N - 1 degree-7 pieces, breaks ``t0_s + cumsum(durations_s)``; velocity,
        acceleration and jerk zero at the first and last waypoint; C6 at interior knots.

    Raises
    ------
    DynamicsError
        Fewer than 2 waypoints, wrong shapes, non-finite values, durations <= 0, or
        durations so unequal that a piece misses its end waypoint in floating point by
        more than ``END_TOLERANCE_M`` (see "Range" in the module docstring).
    """
    waypoints, durations, t0 = _check_inputs(waypoints_m, durations_s, t0_s)
    return _assemble(waypoints, _optimal_states(waypoints, durations), durations, t0)


def normalised_coefficients(waypoints_m, durations_s) -> np.ndarray:
    """The min-snap pieces in normalised time: ascending coefficients of ``q_k(s)``.

    ``p(t_k + s T_k) = q_k(s)`` for s in [0, 1]; the k-th velocity is ``q_k'(s) / T_k``,
    the acceleration ``q_k''(s) / T_k^2``. Same inputs and input checks as
    :func:`min_snap_trajectory` (not its end-waypoint check), shape (N - 1, 3, 8); the time
    allocation's inner loop uses this to skip building a trajectory.
    """
    waypoints, durations, _ = _check_inputs(waypoints_m, durations_s, 0.0)
    e = _end_states(_optimal_states(waypoints, durations), durations)
    return (_H @ e).transpose(0, 2, 1)  # matmul, not einsum: 10x faster at these sizes


def _optimal_states(waypoints: np.ndarray, durations: np.ndarray) -> np.ndarray:
    """End states (N, 4, 3) at every knot: waypoints, optimal interior v, a, j, rest at ends."""
    n_knots = waypoints.shape[0]
    states = np.zeros((n_knots, _N_END, 3))
    states[:, 0] = waypoints
    if n_knots > 2:
        try:
            interior = _solve_interior(waypoints, durations)
        except LinAlgError:
            interior = None
        if interior is None or not np.all(np.isfinite(interior)):
            raise DynamicsError(
                "minimum-snap system is numerically singular: segment durations span "
                f"{durations.min():.3g} .. {durations.max():.3g} s, too wide a range"
            )
        states[1:-1, 1:] = interior.reshape(n_knots - 2, 3, 3)
    return states


def _solve_interior(waypoints: np.ndarray, durations: np.ndarray) -> np.ndarray:
    """Optimal (v, a, j) at the interior knots, shape (3 (N - 2), 3), knot-major."""
    k_seg = durations.size
    n = 3 * (k_seg - 1)
    # Piece k's cost in physical end states X: sum_mn M_mn T^(d_m + d_n - 7) X_m X_n.
    powers = _ORDER[:, None] + _ORDER[None, :] - 7
    w = _M[None, :, :] * durations[:, None, None] ** powers[None, :, :]  # (K, 8, 8)
    wf = w[:, _FREE[:, None], _FREE[None, :]]  # (K, 6, 6), rows/cols = global 3k-3 .. 3k+2
    # Banded upper storage over padded indices (global + 3) so that piece k's block starts
    # at 3k; the 3 padding unknowns at each end (the rest states) are cropped off below.
    u = _HALF_BANDWIDTH
    cols = 3 * np.arange(k_seg)
    # every piece's upper triangle at once: neighbouring pieces overlap in the band, so
    # their entries are summed (bincount over flat band indices)
    flat = ((u + _TRI_L1 - _TRI_L2)[None, :] * (n + 6) + cols[:, None] + _TRI_L2[None, :])
    ab = np.bincount(flat.ravel(), weights=wf[:, _TRI_L1, _TRI_L2].ravel(),
                     minlength=(u + 1) * (n + 6)).reshape(u + 1, n + 6)
    rhs = np.zeros((n + 6, 3))
    p0, p1 = waypoints[:-1], waypoints[1:]
    for l_idx, m in enumerate(_FREE):
        rhs[cols + l_idx] -= w[:, m, 0, None] * p0 + w[:, m, _N_END, None] * p1
    ab = ab[:, 3 : 3 + n].copy()
    rhs = rhs[3 : 3 + n]
    for j in range(min(u, n)):
        ab[: u - j, j] = 0.0  # the unused upper-left corner (couplings to the rest states)
    # Jacobi scaling: the diagonal spans T^-7 .. T^-1 between orders and segments.
    d = 1.0 / np.sqrt(ab[u])
    for r in range(u + 1):
        shift = u - r  # ab[r, j] holds A[j - shift, j]
        if shift < n:
            ab[r, shift:] *= d[: n - shift] * d[shift:]
    y = solveh_banded(ab, rhs * d[:, None], check_finite=False)
    return y * d[:, None]


def snap_cost(trajectory: PiecewisePolynomial) -> float:
    """Exact ``sum_k integral |p''''(tau)|^2 dtau`` over the finite pieces, m^2 / s^7."""
    if not np.isfinite(trajectory.t_end_s):
        raise DynamicsError("snap cost needs a trajectory with a finite end")
    snap = trajectory.derivative_coeffs()[:, 4, :, :4]  # (K, 3, 4): degree <= 3
    durations = np.diff(trajectory.breaks_s)
    i = np.arange(4)
    expo = i[:, None] + i[None, :] + 1
    gram = durations[:, None, None] ** expo[None] / expo[None]  # (K, 4, 4)
    return float(np.einsum("kxi,kij,kxj->", snap, gram, snap))
