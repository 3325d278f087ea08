"""The mission-time lower bound T_lb that non-stop trajectories are measured against.

For the waypoint polyline and the mission's limits no trajectory along it can beat
``T_lb = max(T_h, T_up, T_down)``:

* ``T_h`` -- rest-to-rest time of a point mass over the horizontal length L of the polyline
  with speed limit v and acceleration a (``a_max``: the horizontal acceleration tilt and
  thrust allow at hover lift, :func:`~qpsfly.dynamics.limits.max_horizontal_accel`):
  the trapezoid ``L / v + v / a`` when ``L >= v^2 / a``, else the triangle ``2 sqrt(L / a)``
  (also the triangle when no speed limit is configured);
* ``T_up`` / ``T_down`` -- the summed climbs / descents over the climb / descent rate limit
  (0 when that limit is not configured).

Corners are ignored (a smooth trajectory rounds them), there is no drag, speeds are ground
speeds. The horizontal length, not the 3D length, enters T_h because the speed limit and
a_max are horizontal: a vertical leg costs no horizontal time, so the bound stays a bound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from qpsfly.dynamics.limits import KinematicLimits
from qpsfly.errors import DynamicsError

__all__ = ["LowerBound", "lower_bound_time", "rest_to_rest_time"]


@dataclass(frozen=True)
class LowerBound:
    """The mission-time lower bound and its parts.

    Attributes
    ----------
    T_h : float
        Horizontal rest-to-rest time over ``horizontal_length_m``, seconds.
    T_up, T_down : float
        Summed climbs / descents over the climb / descent rate limit, seconds.
    T_lb : float
        ``max(T_h, T_up, T_down)``, seconds.
    path_length_m : float
        3D length of the waypoint polyline, metres.
    horizontal_length_m : float
        Its horizontal (east-north) length, metres.
    climb_m, descent_m : float
        Summed rises / drops of the polyline, metres (>= 0).
    """

    T_h: float
    T_up: float
    T_down: float
    T_lb: float
    path_length_m: float
    horizontal_length_m: float
    climb_m: float
    descent_m: float


def rest_to_rest_time(length_m: float, speed_max_m_s: float | None, accel_max_m_s2: float) -> float:
    """Fastest rest-to-rest time of a point mass over ``length_m``, seconds.

    Trapezoid ``L / v + v / a`` when ``L >= v^2 / a``, else (or with ``speed_max_m_s`` None)
    the triangle ``2 sqrt(L / a)``.
    """
    if length_m <= 0.0:
        return 0.0
    if speed_max_m_s is not None and length_m >= speed_max_m_s**2 / accel_max_m_s2:
        return length_m / speed_max_m_s + speed_max_m_s / accel_max_m_s2
    return 2.0 * math.sqrt(length_m / accel_max_m_s2)


def _check_waypoints(waypoints_m) -> np.ndarray:
    wp = np.asarray(waypoints_m, dtype=float)
    if wp.ndim != 2 or wp.shape[1] != 3:
        raise DynamicsError(f"waypoints must have shape (N, 3), got {wp.shape}")
    if wp.shape[0] < 2:
        raise DynamicsError(f"a path needs at least 2 waypoints, got {wp.shape[0]}")
    if not np.all(np.isfinite(wp)):
        raise DynamicsError("waypoints must be finite")
    return wp


def _check_accel(a_max_m_s2: float) -> float:
    a = float(a_max_m_s2)
    if not math.isfinite(a) or a <= 0.0:
        raise DynamicsError(f"a_max must be finite and > 0 m/s^2, got {a_max_m_s2!r}")
    return a


def lower_bound_time(waypoints_m, limits: KinematicLimits, a_max_m_s2: float) -> LowerBound:
    """T_lb of the waypoint polyline under ``limits`` (see the module docstring).

    Parameters
    ----------
    waypoints_m : array_like, shape (N, 3)
        ENU metres, N >= 2.
    limits : KinematicLimits
        Speed and rate limits (the tilt enters only through ``a_max_m_s2``).
    a_max_m_s2 : float
        Horizontal acceleration limit, m/s^2, > 0.

    Returns
    -------
    LowerBound
        With the defaults and an 885 m path: T_h = 885/15 + 15/6.87 = 61.2 s.
    """
    wp = _check_waypoints(waypoints_m)
    a = _check_accel(a_max_m_s2)
    delta = np.diff(wp, axis=0)
    horizontal = float(np.sum(np.hypot(delta[:, 0], delta[:, 1])))
    length = float(np.sum(np.linalg.norm(delta, axis=1)))
    climb = float(np.sum(np.clip(delta[:, 2], 0.0, None)))
    descent = float(np.sum(np.clip(-delta[:, 2], 0.0, None)))
    t_h = rest_to_rest_time(horizontal, limits.horizontal_speed_max_m_s, a)
    t_up = 0.0 if limits.climb_rate_max_m_s is None else climb / limits.climb_rate_max_m_s
    t_down = 0.0 if limits.descent_rate_max_m_s is None else descent / limits.descent_rate_max_m_s
    return LowerBound(
        T_h=t_h,
        T_up=t_up,
        T_down=t_down,
        T_lb=max(t_h, t_up, t_down),
        path_length_m=length,
        horizontal_length_m=horizontal,
        climb_m=climb,
        descent_m=descent,
    )
