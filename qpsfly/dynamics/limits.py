"""Kinematic limits of a mission and the extrema a reference trajectory reaches.

:class:`KinematicLimits` holds the four limits a non-stop trajectory is timed against
(horizontal ground speed, climb rate, descent rate, tilt of the thrust direction); a limit
left ``None`` is not configured and nothing checks it. :func:`trajectory_extrema` measures
the same four quantities on a :class:`~qpsfly.dynamics.trajectory.PiecewisePolynomial` by
dense sampling, and :func:`max_horizontal_accel` is the horizontal acceleration the tilt
limit and the thrust margin allow at hover lift (the ``a_max`` of the mission-time lower
bound). With an :class:`AirDrag` the tilt is that of the thrust the vehicle needs in the air
(the reference's acceleration plus the drag it must overcome), as the plant flies it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from qpsfly.dynamics.trajectory import PiecewisePolynomial
from qpsfly.errors import DynamicsError

__all__ = [
    "DEFAULT_CLIMB_RATE_MAX_M_S",
    "DEFAULT_DESCENT_RATE_MAX_M_S",
    "DEFAULT_HORIZONTAL_SPEED_MAX_M_S",
    "DEFAULT_TILT_MAX_DEG",
    "GRAVITY_M_S2",
    "AirDrag",
    "KinematicLimits",
    "LimitUsage",
    "TrajectoryExtrema",
    "limit_usage",
    "max_horizontal_accel",
    "sample_times",
    "sampled_velocity_acceleration",
    "thrust_margin_accel",
    "trajectory_extrema",
]

#: Standard gravity used by the limits, m/s^2 (the dynamics core's value).
GRAVITY_M_S2 = 9.81
#: Horizontal ground speed, m/s: a conservative urban transport cruise (PX4's MPC_XY_VEL_MAX
#: default is 12 m/s, ArduCopter's WPNAV_SPEED tops out at 20 m/s).
DEFAULT_HORIZONTAL_SPEED_MAX_M_S = 15.0
#: Climb rate, m/s: PX4 MPC_Z_VEL_MAX_UP default.
DEFAULT_CLIMB_RATE_MAX_M_S = 3.0
#: Descent rate, m/s: PX4 MPC_Z_VEL_MAX_DN default.
DEFAULT_DESCENT_RATE_MAX_M_S = 1.5
#: Tilt of the thrust direction from vertical, degrees: between ArduCopter ANGLE_MAX (30 deg)
#: and PX4 MPC_TILTMAX_AIR (45 deg).
DEFAULT_TILT_MAX_DEG = 35.0


def _optional_positive(name: str, value, upper: float | None = None) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise DynamicsError(f"{name} must be a number or None, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v <= 0.0 or (upper is not None and v >= upper):
        bound = f" and < {upper:g}" if upper is not None else ""
        raise DynamicsError(f"{name} must be finite, > 0{bound}, got {value!r}")
    return v


@dataclass(frozen=True)
class KinematicLimits:
    """Limits a reference trajectory must respect; ``None`` = not configured.

    Attributes
    ----------
    horizontal_speed_max_m_s : float or None
        Horizontal ground speed |v_E, v_N|, m/s, > 0.
    climb_rate_max_m_s : float or None
        Upward speed v_U, m/s, > 0.
    descent_rate_max_m_s : float or None
        Downward speed -v_U, m/s, > 0.
    tilt_max_deg : float or None
        Tilt of the thrust direction from vertical, ``atan2(|a_h|, g + a_U)``, degrees,
        in (0, 90).
    """

    horizontal_speed_max_m_s: float | None = None
    climb_rate_max_m_s: float | None = None
    descent_rate_max_m_s: float | None = None
    tilt_max_deg: float | None = None

    def __post_init__(self) -> None:
        for name in ("horizontal_speed_max_m_s", "climb_rate_max_m_s", "descent_rate_max_m_s"):
            object.__setattr__(self, name, _optional_positive(name, getattr(self, name)))
        object.__setattr__(
            self, "tilt_max_deg", _optional_positive("tilt_max_deg", self.tilt_max_deg, 90.0)
        )

    @classmethod
    def defaults(cls) -> KinematicLimits:
        """15 m/s horizontal, 3 m/s up, 1.5 m/s down, 35 deg tilt (see the DEFAULT_* constants)."""
        return cls(
            horizontal_speed_max_m_s=DEFAULT_HORIZONTAL_SPEED_MAX_M_S,
            climb_rate_max_m_s=DEFAULT_CLIMB_RATE_MAX_M_S,
            descent_rate_max_m_s=DEFAULT_DESCENT_RATE_MAX_M_S,
            tilt_max_deg=DEFAULT_TILT_MAX_DEG,
        )

    def scaled(self, factor: float) -> KinematicLimits:
        """Every configured speed and rate times ``factor``, the tilt unchanged."""
        f = float(factor)

        def mul(v: float | None) -> float | None:
            return None if v is None else v * f

        return KinematicLimits(
            mul(self.horizontal_speed_max_m_s),
            mul(self.climb_rate_max_m_s),
            mul(self.descent_rate_max_m_s),
            self.tilt_max_deg,
        )


@dataclass(frozen=True)
class TrajectoryExtrema:
    """The largest values of the limited quantities on a trajectory, and when they occur.

    Attributes
    ----------
    horizontal_speed_m_s, climb_rate_m_s, descent_rate_m_s : float
        Maximum horizontal ground speed, upward speed and downward speed, m/s (>= 0).
    tilt_deg : float
        Maximum thrust-direction tilt ``atan2(|a_h|, g + a_U)``, degrees.
    t_horizontal_speed_s, t_climb_rate_s, t_descent_rate_s, t_tilt_s : float
        Sample times of those maxima, seconds (the first one on ties).
    """

    horizontal_speed_m_s: float
    t_horizontal_speed_s: float
    climb_rate_m_s: float
    t_climb_rate_s: float
    descent_rate_m_s: float
    t_descent_rate_s: float
    tilt_deg: float
    t_tilt_s: float


@dataclass(frozen=True)
class AirDrag:
    """Body drag per unit mass on the air-relative velocity ``u = v - wind``.

    The drag acceleration is ``-(linear + quadratic |u|) u``, as the plant applies it
    (:mod:`qpsfly.dynamics.kernel`), so the thrust per unit mass a trajectory needs is
    ``a + (linear + quadratic |u|) u + g e_U``.

    Attributes
    ----------
    linear_per_s : float
        c1 / m, 1/s, >= 0 (c1 in N s/m, m the total mass in kg).
    quadratic_per_m : float
        c2 / m, 1/m, >= 0 (c2 in N s^2/m^2).
    wind_m_s : tuple of 3 floats
        The air's ENU velocity, m/s.
    """

    linear_per_s: float
    quadratic_per_m: float
    wind_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        for name in ("linear_per_s", "quadratic_per_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v >= 0.0):
                raise DynamicsError(f"drag {name} must be finite and >= 0, got {v!r}")
        wind = tuple(float(w) for w in self.wind_m_s)
        if len(wind) != 3 or not all(math.isfinite(w) for w in wind):
            raise DynamicsError(f"wind must be 3 finite ENU components, got {self.wind_m_s!r}")
        object.__setattr__(self, "wind_m_s", wind)

    @classmethod
    def of_plant(cls, linear_n_s_m: float, quadratic_n_s2_m2: float, mass_kg: float,
                 wind_m_s=(0.0, 0.0, 0.0)) -> AirDrag:
        """From the plant's coefficients (N s/m, N s^2/m^2) and the total mass (kg)."""
        return cls(float(linear_n_s_m) / mass_kg, float(quadratic_n_s2_m2) / mass_kg,
                   tuple(wind_m_s))

    def scaled_accel(self, v: np.ndarray, alpha) -> np.ndarray:
        """``alpha^2`` times the drag the thrust must overcome on a trajectory slowed by
        ``alpha`` (velocity ``v / alpha``), ``(..., 3)`` from ``v`` ``(..., 3)`` m/s and
        ``alpha`` broadcastable to ``v.shape[:-1]``."""
        alpha = np.asarray(alpha, dtype=float)[..., None]
        u = v - alpha * np.asarray(self.wind_m_s)  # alpha * (air velocity of the slowed one)
        return (self.linear_per_s * alpha + self.quadratic_per_m
                * np.linalg.norm(u, axis=-1, keepdims=True)) * u


def _check_sampling(dt_s: float, gravity: float) -> tuple[float, float]:
    dt = float(dt_s)
    g = float(gravity)
    if not math.isfinite(dt) or dt <= 0.0:
        raise DynamicsError(f"sample spacing must be finite and > 0 s, got {dt_s!r}")
    if not math.isfinite(g) or g <= 0.0:
        raise DynamicsError(f"gravity must be finite and > 0 m/s^2, got {gravity!r}")
    return dt, g


#: Fewest samples per piece, so short pieces are still resolved.
MIN_SAMPLES_PER_PIECE = 16


def sample_times(breaks_s: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Dense sample grid: every break, and each piece cut into equal steps <= ``dt_s``.

    Returns
    -------
    piece : ndarray of int, shape (n,)
        Piece index of each sample.
    tau_s : ndarray, shape (n,)
        Time since the start of that piece, seconds (both piece ends included).
    """
    durations = np.diff(breaks_s)
    steps = np.maximum(np.ceil(durations / dt_s).astype(np.int64), MIN_SAMPLES_PER_PIECE)
    piece = np.repeat(np.arange(durations.size), steps + 1)
    starts = np.concatenate([[0], np.cumsum(steps + 1)[:-1]])
    index = np.arange(piece.size) - np.repeat(starts, steps + 1)
    tau = index / steps[piece] * durations[piece]
    return piece, tau


def sampled_velocity_acceleration(
    trajectory: PiecewisePolynomial, dt_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times (n,) s, velocity (n, 3) m/s, acceleration (n, 3) m/s^2) on the dense grid.

    The grid is :func:`sample_times` with spacing <= ``dt_s``.
    """
    piece, tau = sample_times(trajectory.breaks_s, dt_s)
    dc = trajectory.derivative_coeffs()[:, 1:3][piece]  # (n, 2, 3, 8): v, a only
    va = np.zeros((piece.size, 2, 3))
    for j in range(dc.shape[-1] - 1, -1, -1):
        va = va * tau[:, None, None] + dc[..., j]
    return trajectory.breaks_s[piece] + tau, va[:, 0], va[:, 1]


def trajectory_extrema(
    trajectory: PiecewisePolynomial, dt_s: float = 0.01, gravity: float = GRAVITY_M_S2,
    drag: AirDrag | None = None,
) -> TrajectoryExtrema:
    """Maximum horizontal speed, climb rate, descent rate and tilt, by dense sampling.

    Parameters
    ----------
    trajectory : PiecewisePolynomial
        A reference with a finite end.
    dt_s : float
        Largest sample spacing, seconds; every piece gets at least
        ``MIN_SAMPLES_PER_PIECE`` steps and both its ends.
    gravity : float
        m/s^2, for the thrust direction ``(a_E, a_N, g + a_U)``.
    drag : AirDrag or None
        With drag, the thrust direction is that of ``a + drag + g e_U``.

    Returns
    -------
    TrajectoryExtrema
    """
    dt, g = _check_sampling(dt_s, gravity)
    if not np.isfinite(trajectory.t_end_s):
        raise DynamicsError("trajectory extrema need a trajectory with a finite end")
    t, v, a = sampled_velocity_acceleration(trajectory, dt)
    if drag is not None:
        a = a + drag.scaled_accel(v, 1.0)
    speed = np.hypot(v[:, 0], v[:, 1])
    tilt = np.degrees(np.arctan2(np.hypot(a[:, 0], a[:, 1]), g + a[:, 2]))
    i_s, i_c, i_d, i_t = (int(np.argmax(x)) for x in (speed, v[:, 2], -v[:, 2], tilt))
    return TrajectoryExtrema(
        horizontal_speed_m_s=float(speed[i_s]),
        t_horizontal_speed_s=float(t[i_s]),
        climb_rate_m_s=max(0.0, float(v[i_c, 2])),  # 0.0 first: never -0.0
        t_climb_rate_s=float(t[i_c]),
        descent_rate_m_s=max(0.0, float(-v[i_d, 2])),
        t_descent_rate_s=float(t[i_d]),
        tilt_deg=float(tilt[i_t]),
        t_tilt_s=float(t[i_t]),
    )


@dataclass(frozen=True)
class LimitUsage:
    """Each configured limit's use by a trajectory: measured / limit (None = not configured).

    Attributes
    ----------
    horizontal_speed, climb_rate, descent_rate : float or None
        Extremum over its limit.
    tilt : float or None
        ``tan(tilt) / tan(tilt_max)``, so that 1 is the limit for every quantity.
    """

    horizontal_speed: float | None
    climb_rate: float | None
    descent_rate: float | None
    tilt: float | None

    @property
    def worst(self) -> float:
        """The largest ratio, 0 when nothing is configured; <= 1 means every limit holds."""
        used = [r for r in (self.horizontal_speed, self.climb_rate, self.descent_rate,
                            self.tilt) if r is not None]
        return max(used, default=0.0)


def limit_usage(extrema: TrajectoryExtrema, limits: KinematicLimits) -> LimitUsage:
    """How much of each configured limit ``extrema`` uses (see :class:`LimitUsage`)."""

    def ratio(value: float, limit: float | None) -> float | None:
        return None if limit is None else value / limit

    tilt = None
    if limits.tilt_max_deg is not None:
        # Beyond 90 deg (falling faster than g) the tilt is unbounded in tan terms.
        tilt = (math.inf if extrema.tilt_deg >= 90.0 else
                math.tan(math.radians(extrema.tilt_deg)) / math.tan(
                    math.radians(limits.tilt_max_deg)))
    return LimitUsage(
        horizontal_speed=ratio(extrema.horizontal_speed_m_s, limits.horizontal_speed_max_m_s),
        climb_rate=ratio(extrema.climb_rate_m_s, limits.climb_rate_max_m_s),
        descent_rate=ratio(extrema.descent_rate_m_s, limits.descent_rate_max_m_s),
        tilt=tilt,
    )


def thrust_margin_accel(thrust_to_weight: float, gravity: float = GRAVITY_M_S2) -> float:
    """Horizontal acceleration at hover lift and full thrust, ``g sqrt(n^2 - 1)``, m/s^2.

    Parameters
    ----------
    thrust_to_weight : float
        Maximum total thrust over weight, n > 1 (2.45 for the paper's vehicle: 21.9 m/s^2).
    """
    n = float(thrust_to_weight)
    g = float(gravity)
    if not math.isfinite(n) or n <= 1.0:
        raise DynamicsError(f"thrust-to-weight ratio must be finite and > 1, got {thrust_to_weight!r}")
    if not math.isfinite(g) or g <= 0.0:
        raise DynamicsError(f"gravity must be finite and > 0 m/s^2, got {gravity!r}")
    return g * math.sqrt(n * n - 1.0)


def max_horizontal_accel(
    limits: KinematicLimits, thrust_margin_accel_m_s2: float | None,
    gravity: float = GRAVITY_M_S2,
) -> float:
    """Horizontal acceleration allowed at hover lift: ``g tan(tilt_max)``, capped by thrust.

    Parameters
    ----------
    limits : KinematicLimits
        Its ``tilt_max_deg`` (None: no tilt cap).
    thrust_margin_accel_m_s2 : float or None
        Horizontal acceleration the thrust margin allows at hover lift, m/s^2 (see
        :func:`thrust_margin_accel`); None: no thrust cap.
    gravity : float
        m/s^2.

    Returns
    -------
    float
        m/s^2; with the defaults, 9.81 tan 35 deg = 6.87 m/s^2.
    """
    g = float(gravity)
    if not math.isfinite(g) or g <= 0.0:
        raise DynamicsError(f"gravity must be finite and > 0 m/s^2, got {gravity!r}")
    caps = []
    if limits.tilt_max_deg is not None:
        caps.append(g * math.tan(math.radians(limits.tilt_max_deg)))
    if thrust_margin_accel_m_s2 is not None:
        caps.append(_optional_positive("thrust margin acceleration", thrust_margin_accel_m_s2))
    if not caps:
        raise DynamicsError("horizontal acceleration is unbounded: set tilt_max_deg or a "
                            "thrust margin")
    return min(caps)
