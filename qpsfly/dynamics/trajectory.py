"""Reference trajectories: the sigma_3 full-stop blend and 3D piecewise polynomials.

A :class:`PiecewisePolynomial` is the one reference type of the dynamics core. The planner
builds it from timed waypoints (sigma_3 full stops, paper "Temporal planning"), the SITL
from a hold point or an offboard setpoint. The kernel evaluates it from flat arrays
(:meth:`PiecewisePolynomial.derivative_coeffs`), so any degree <= 7 piece works there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from qpsfly.errors import DynamicsError

__all__ = ["MAX_DEGREE", "N_DERIVATIVES", "SIGMA3_COEFFS", "PiecewisePolynomial", "sigma3"]

#: sigma_3(s) = -20 s^7 + 70 s^6 - 84 s^5 + 35 s^4, ascending powers s^0..s^7.
SIGMA3_COEFFS = np.array([0.0, 0.0, 0.0, 0.0, 35.0, -84.0, 70.0, -20.0])
#: Highest polynomial degree a piece may have (8 coefficients).
MAX_DEGREE = 7
#: Derivative orders carried by a reference sample: position, velocity, acceleration,
#: jerk, snap.
N_DERIVATIVES = 5


def _derivative_operator(n: int = MAX_DEGREE + 1) -> np.ndarray:
    """D (5, n, n): ascending coefficients c -> those of the d-th derivative, c @ D[d]."""
    op = np.zeros((N_DERIVATIVES, n, n))
    for d in range(N_DERIVATIVES):
        for j in range(d, n):
            op[d, j, j - d] = math.factorial(j) / math.factorial(j - d)
    return op


_DERIVATIVE_OPERATOR = _derivative_operator()


def _derivative_coefficients(coeffs: np.ndarray, order: int) -> np.ndarray:
    """Ascending coefficients of the ``order``-th derivative, same length (zero padded).

    ``coeffs`` has the MAX_DEGREE + 1 powers on its last axis.
    """
    return np.asarray(coeffs, dtype=float) @ _DERIVATIVE_OPERATOR[order]


def sigma3(s, order: int = 0):
    """The sigma_3 activation or its derivative w.r.t. ``s``.

    Parameters
    ----------
    s : float or array_like
        Normalised time; the polynomial is evaluated as is (no clamping to [0, 1]).
    order : int
        Derivative order 0..4. Maxima over [0, 1]: |sigma'| = 2.1875, |sigma''| = 7.5132,
        |sigma'''| = 52.5, |sigma''''| = 840 (at s = 0 and 1).

    Returns
    -------
    float or ndarray
        Same shape as ``s``.
    """
    if order not in range(N_DERIVATIVES):
        raise DynamicsError(f"sigma3 derivative order must be 0..4, got {order!r}")
    c = _derivative_coefficients(SIGMA3_COEFFS, order)
    value = np.polynomial.polynomial.polyval(np.asarray(s, dtype=float), c)
    return float(value) if np.ndim(value) == 0 else value


@dataclass(frozen=True)
class PiecewisePolynomial:
    """A 3D piecewise polynomial reference p(t) of degree <= 7.

    Attributes
    ----------
    breaks_s : ndarray, shape (K + 1,)
        Strictly increasing piece boundaries, seconds; ``breaks_s[-1]`` may be ``inf``.
    coeffs : ndarray, shape (K, 3, 8)
        Piece k, axis i: ascending powers of ``tau = t - breaks_s[k]`` (metres, seconds).

    Notes
    -----
    Outside ``[breaks_s[0], breaks_s[-1]]`` the reference holds: position is the value at
    the nearest break and every derivative is zero (for sigma_3 legs this is exactly the
    polynomial's own value there, a full stop).
    """

    breaks_s: np.ndarray
    coeffs: np.ndarray

    def __post_init__(self) -> None:
        breaks = np.array(self.breaks_s, dtype=float).reshape(-1)
        coeffs = np.array(self.coeffs, dtype=float)
        if coeffs.ndim != 3 or coeffs.shape[1] != 3 or coeffs.shape[2] > MAX_DEGREE + 1:
            raise DynamicsError(
                f"trajectory coeffs must have shape (K, 3, <=8), got {coeffs.shape}"
            )
        if coeffs.shape[2] < MAX_DEGREE + 1:
            pad = np.zeros((coeffs.shape[0], 3, MAX_DEGREE + 1 - coeffs.shape[2]))
            coeffs = np.concatenate([coeffs, pad], axis=2)
        k = coeffs.shape[0]
        if k < 1 or breaks.shape != (k + 1,):
            raise DynamicsError(
                f"trajectory needs K >= 1 pieces and K + 1 breaks, got {k} pieces and "
                f"{breaks.size} breaks"
            )
        if not np.all(np.isfinite(breaks[:-1])) or np.isnan(breaks[-1]) or breaks[-1] == -np.inf:
            raise DynamicsError("trajectory breaks must be finite (the last may be +inf)")
        if not np.all(np.diff(breaks) > 0):
            raise DynamicsError("trajectory breaks must be strictly increasing")
        if not np.all(np.isfinite(coeffs)):
            raise DynamicsError("trajectory coefficients must be finite")
        breaks.setflags(write=False)
        coeffs.setflags(write=False)
        object.__setattr__(self, "breaks_s", breaks)
        object.__setattr__(self, "coeffs", coeffs)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_waypoints(cls, positions_m, arrival_times_s) -> PiecewisePolynomial:
        """sigma_3 full-stop legs through timed waypoints (paper eq. for p(t)).

        Parameters
        ----------
        positions_m : array_like, shape (N, 3)
            Waypoints p̄_n, metres.
        arrival_times_s : array_like, shape (N,)
            Arrival times t_n, seconds, strictly increasing.

        Returns
        -------
        PiecewisePolynomial
            N - 1 pieces ``p_n + sigma_3((t - t_n) / T_n) (p_{n+1} - p_n)``; with N = 1, a
            hold at the single waypoint starting at t_0.
        """
        positions = np.asarray(positions_m, dtype=float)
        times = np.asarray(arrival_times_s, dtype=float).reshape(-1)
        if positions.ndim != 2 or positions.shape[1] != 3:
            raise DynamicsError(f"waypoints must have shape (N, 3), got {positions.shape}")
        if positions.shape[0] != times.size or times.size < 1:
            raise DynamicsError(
                f"need one arrival time per waypoint, got {positions.shape[0]} waypoints and "
                f"{times.size} times"
            )
        if not (np.all(np.isfinite(positions)) and np.all(np.isfinite(times))):
            raise DynamicsError("waypoints and arrival times must be finite")
        if times.size == 1:
            return cls.hold(positions[0], float(times[0]))
        durations = np.diff(times)
        if not np.all(durations > 0):
            raise DynamicsError("arrival times must be strictly increasing")
        deltas = np.diff(positions, axis=0)  # (K, 3)
        powers = np.arange(MAX_DEGREE + 1)
        scaled = SIGMA3_COEFFS[None, :] / durations[:, None] ** powers[None, :]  # (K, 8)
        coeffs = deltas[:, :, None] * scaled[:, None, :]
        coeffs[:, :, 0] = positions[:-1]
        return cls(times, coeffs)

    @classmethod
    def hold(cls, position_m, t_start_s: float = 0.0) -> PiecewisePolynomial:
        """Hold ``position_m`` (3,) from ``t_start_s`` on: breaks ``[t_start_s, inf]``."""
        return cls.from_setpoint(t_start_s, position_m)

    @classmethod
    def from_setpoint(
        cls, t_s: float, position_m, velocity_m_s=None, acceleration_m_s2=None
    ) -> PiecewisePolynomial:
        """One piece on ``[t_s, inf)``: ``p + v tau + a tau^2 / 2`` (offboard setpoints).

        Parameters
        ----------
        t_s : float
            Time of the setpoint, seconds.
        position_m, velocity_m_s, acceleration_m_s2 : array_like, shape (3,)
            Setpoint and its feed-forward terms; None means zero.
        """
        coeffs = np.zeros((1, 3, MAX_DEGREE + 1))
        for power, vector, name in (
            (0, position_m, "position"),
            (1, velocity_m_s, "velocity"),
            (2, acceleration_m_s2, "acceleration"),
        ):
            if vector is None:
                continue
            v = np.asarray(vector, dtype=float).reshape(-1)
            if v.shape != (3,):
                raise DynamicsError(f"setpoint {name} must have 3 components, got {v.size}")
            coeffs[0, :, power] = v / (2.0 if power == 2 else 1.0)
        return cls(np.array([float(t_s), np.inf]), coeffs)

    @classmethod
    def concatenate(cls, parts: list[PiecewisePolynomial]) -> PiecewisePolynomial:
        """Join references end to end: each part is cut where the next one starts.

        The parts' start times must be strictly increasing.
        """
        if not parts:
            raise DynamicsError("concatenate needs at least one trajectory")
        breaks: list[float] = []
        coeffs: list[np.ndarray] = []
        for i, part in enumerate(parts):
            stop = parts[i + 1].t_start_s if i + 1 < len(parts) else np.inf
            if stop <= part.t_start_s:
                raise DynamicsError("concatenated trajectories must start in increasing order")
            for k in range(part.coeffs.shape[0]):
                if part.breaks_s[k] >= stop:
                    break
                breaks.append(float(part.breaks_s[k]))
                coeffs.append(part.coeffs[k])
            if i + 1 == len(parts):
                breaks.append(float(part.breaks_s[-1]))
            elif part.breaks_s[-1] < stop:
                # A gap: hold the end of this part until the next starts.
                end = part.evaluate(part.breaks_s[-1])[0]
                breaks.append(float(part.breaks_s[-1]))
                hold = np.zeros((3, MAX_DEGREE + 1))
                hold[:, 0] = end
                coeffs.append(hold)
        return cls(np.array(breaks), np.array(coeffs))

    def then(self, other: PiecewisePolynomial) -> PiecewisePolynomial:
        """This reference until ``other`` starts, then ``other``."""
        return PiecewisePolynomial.concatenate([self, other])

    # ------------------------------------------------------------------ queries
    @property
    def t_start_s(self) -> float:
        return float(self.breaks_s[0])

    @property
    def t_end_s(self) -> float:
        """Last break, seconds (``inf`` for an open-ended hold or setpoint)."""
        return float(self.breaks_s[-1])

    @property
    def n_pieces(self) -> int:
        return int(self.coeffs.shape[0])

    def derivative_coeffs(self) -> np.ndarray:
        """Coefficients of p, p', p'', p''', p'''' per piece: shape (K, 5, 3, 8), C-contiguous.

        Computed once per trajectory (a read-only array).
        """
        cached = self.__dict__.get("_derivative_coeffs")
        if cached is None:
            # (K, 3, 8) x (5, 8, 8) -> (K, 5, 3, 8)
            cached = np.ascontiguousarray(
                np.einsum("kij,djl->kdil", self.coeffs, _DERIVATIVE_OPERATOR)
            )
            cached.setflags(write=False)
            self.__dict__["_derivative_coeffs"] = cached
        return cached

    def sample(self, t_s) -> np.ndarray:
        """Reference and derivatives at times ``t_s``.

        Parameters
        ----------
        t_s : array_like, shape (n,)
            Seconds.

        Returns
        -------
        ndarray, shape (n, 5, 3)
            [position, velocity, acceleration, jerk, snap] in m, m/s, ..., m/s^4.
        """
        t = np.asarray(t_s, dtype=float).reshape(-1)
        if not np.all(np.isfinite(t)):
            raise DynamicsError("trajectory sample times must be finite")
        k = np.clip(np.searchsorted(self.breaks_s, t, side="right") - 1, 0, self.n_pieces - 1)
        t_clamped = np.clip(t, self.breaks_s[0], self.breaks_s[-1])
        tau = t_clamped - self.breaks_s[k]
        dc = self.derivative_coeffs()[k]  # (n, 5, 3, 8)
        out = np.zeros((t.size, N_DERIVATIVES, 3))
        for j in range(MAX_DEGREE, -1, -1):  # Horner over all orders and axes at once
            out = out * tau[:, None, None] + dc[..., j]
        outside = (t < self.breaks_s[0]) | (t > self.breaks_s[-1])
        out[outside, 1:] = 0.0
        return out

    def evaluate(self, t_s: float) -> np.ndarray:
        """Reference and derivatives at one time: shape (5, 3)."""
        return self.sample(np.array([float(t_s)]))[0]
