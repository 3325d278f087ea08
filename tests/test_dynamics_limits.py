"""Kinematic limits, trajectory extrema and the mission-time lower bound T_lb."""

import math

import numpy as np
import pytest

from qpsfly.dynamics.limits import (
    DEFAULT_TILT_MAX_DEG,
    KinematicLimits,
    limit_usage,
    max_horizontal_accel,
    thrust_margin_accel,
    trajectory_extrema,
)
from qpsfly.dynamics.lower_bound import lower_bound_time, rest_to_rest_time
from qpsfly.dynamics.trajectory import PiecewisePolynomial
from qpsfly.errors import DynamicsError

A_DEFAULT = 9.81 * math.tan(math.radians(35.0))


def test_defaults_and_unconfigured():
    d = KinematicLimits.defaults()
    assert (d.horizontal_speed_max_m_s, d.climb_rate_max_m_s, d.descent_rate_max_m_s,
            d.tilt_max_deg) == (15.0, 3.0, 1.5, 35.0)
    none = KinematicLimits()
    assert none.horizontal_speed_max_m_s is None and none.tilt_max_deg is None
    assert KinematicLimits(climb_rate_max_m_s=2).climb_rate_max_m_s == 2.0
    scaled = d.scaled(2.0)
    assert scaled.horizontal_speed_max_m_s == 30.0 and scaled.tilt_max_deg == 35.0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"horizontal_speed_max_m_s": 0.0},
        {"horizontal_speed_max_m_s": -1.0},
        {"climb_rate_max_m_s": 0.0},
        {"descent_rate_max_m_s": -0.5},
        {"descent_rate_max_m_s": math.nan},
        {"horizontal_speed_max_m_s": math.inf},
        {"tilt_max_deg": 0.0},
        {"tilt_max_deg": 90.0},
        {"tilt_max_deg": 120.0},
        {"tilt_max_deg": True},
        {"climb_rate_max_m_s": "3"},
    ],
)
def test_bad_limits_are_one_line_errors(kwargs):
    with pytest.raises(DynamicsError) as info:
        KinematicLimits(**kwargs)
    assert "\n" not in str(info.value) and next(iter(kwargs)) in str(info.value)


def test_extrema_of_sigma3_legs_match_closed_form():
    # horizontal 120 m in 10 s, then 20 m up in 8 s, then 12 m down in 6 s (full stops)
    wp = np.array([[0, 0, 750.0], [120 * 0.6, 120 * 0.8, 750.0], [72, 96, 770.0], [72, 96, 758]])
    pp = PiecewisePolynomial.from_waypoints(wp, [0.0, 10.0, 18.0, 24.0])
    ex = trajectory_extrema(pp, dt_s=0.001)
    assert ex.horizontal_speed_m_s == pytest.approx(2.1875 * 12.0, rel=1e-9)
    assert ex.t_horizontal_speed_s == pytest.approx(5.0, abs=1e-9)
    assert ex.climb_rate_m_s == pytest.approx(2.1875 * 20 / 8, rel=1e-9)
    assert ex.t_climb_rate_s == pytest.approx(14.0, abs=1e-9)
    assert ex.descent_rate_m_s == pytest.approx(2.1875 * 2.0, rel=1e-9)
    assert ex.t_descent_rate_s == pytest.approx(21.0, abs=1e-9)
    # peak horizontal acceleration 7.5132 L / T^2 at hover lift; vertical legs tilt nothing
    a_h = 7.5132 * 120 / 100
    assert ex.tilt_deg == pytest.approx(math.degrees(math.atan(a_h / 9.81)), rel=1e-4)
    assert ex.t_tilt_s < 10.0
    usage = limit_usage(ex, KinematicLimits.defaults())
    assert usage.horizontal_speed == pytest.approx(ex.horizontal_speed_m_s / 15.0)
    assert usage.tilt == pytest.approx(
        math.tan(math.radians(ex.tilt_deg)) / math.tan(math.radians(35.0)))
    assert usage.worst == max(usage.horizontal_speed, usage.climb_rate, usage.descent_rate,
                              usage.tilt)
    assert limit_usage(ex, KinematicLimits()).worst == 0.0


def test_extrema_include_vertical_acceleration_in_the_tilt():
    # a climb while accelerating sideways tilts less than at hover lift: atan2(|a_h|, g + a_z)
    pp = PiecewisePolynomial.from_setpoint(0.0, [0, 0, 0], [0, 0, 0], [3.0, 4.0, 2.0])
    finite = PiecewisePolynomial(np.array([0.0, 1.0]), pp.coeffs)
    ex = trajectory_extrema(finite, dt_s=0.1)
    assert ex.tilt_deg == pytest.approx(math.degrees(math.atan2(5.0, 11.81)), rel=1e-12)


def test_extrema_bad_input():
    hold = PiecewisePolynomial.hold([0, 0, 0])
    with pytest.raises(DynamicsError, match="finite end"):
        trajectory_extrema(hold)
    finite = PiecewisePolynomial.from_waypoints([[0, 0, 0], [1, 0, 0]], [0, 1])
    for dt in (0.0, -1.0, math.nan):
        with pytest.raises(DynamicsError, match="sample spacing"):
            trajectory_extrema(finite, dt_s=dt)


def test_max_horizontal_accel_and_thrust_margin():
    d = KinematicLimits.defaults()
    assert max_horizontal_accel(d, None) == pytest.approx(6.869, abs=1e-3)
    assert max_horizontal_accel(d, 5.0) == 5.0
    margin = thrust_margin_accel(2.45)
    assert margin == pytest.approx(21.9, abs=0.05)  # DESIGN.md: 2.45 g -> 21.9 m/s^2
    assert max_horizontal_accel(KinematicLimits(), margin) == margin
    assert max_horizontal_accel(d, margin) == pytest.approx(
        9.81 * math.tan(math.radians(DEFAULT_TILT_MAX_DEG)))
    with pytest.raises(DynamicsError, match="unbounded"):
        max_horizontal_accel(KinematicLimits(), None)
    with pytest.raises(DynamicsError, match="thrust margin"):
        max_horizontal_accel(d, -1.0)
    with pytest.raises(DynamicsError, match="thrust-to-weight"):
        thrust_margin_accel(1.0)


def _design_path():
    """885 m horizontal, climbs 30 m in total, descents 25 m (DESIGN.md's campus figures)."""
    legs = [(200.0, 10.0), (150.0, 20.0), (235.0, -15.0), (100.0, 0.0), (200.0, -10.0)]
    heading = [0.2, 1.1, 0.4, -0.9, 0.0]
    p = [np.array([0.0, 0.0, 753.0])]
    for (length, dz), h in zip(legs, heading):
        p.append(p[-1] + [length * math.cos(h), length * math.sin(h), dz])
    return np.array(p)


def test_lower_bound_design_numbers():
    lb = lower_bound_time(_design_path(), KinematicLimits.defaults(), A_DEFAULT)
    assert lb.horizontal_length_m == pytest.approx(885.0, abs=1e-9)
    assert lb.climb_m == pytest.approx(30.0) and lb.descent_m == pytest.approx(25.0)
    assert lb.T_h == pytest.approx(885 / 15 + 15 / A_DEFAULT, rel=1e-12)
    assert lb.T_h == pytest.approx(61.2, abs=0.05)
    assert lb.T_up == pytest.approx(10.0) and lb.T_down == pytest.approx(16.7, abs=0.05)
    assert lb.T_lb == lb.T_h
    assert lb.path_length_m > lb.horizontal_length_m


def test_lower_bound_triangle_no_limits_and_vertical_dominance():
    short = np.array([[0, 0, 0], [10.0, 0, 0]])
    lb = lower_bound_time(short, KinematicLimits.defaults(), A_DEFAULT)
    assert lb.T_h == pytest.approx(2 * math.sqrt(10 / A_DEFAULT))  # 10 m < v^2/a = 32.7 m
    no_speed = lower_bound_time(_design_path(), KinematicLimits(), 21.9)
    assert no_speed.T_h == pytest.approx(2 * math.sqrt(885 / 21.9))
    assert no_speed.T_up == 0.0 and no_speed.T_down == 0.0
    tower = np.array([[0, 0, 0], [3.0, 4.0, 0], [3.0, 4.0, 60.0]])
    lb = lower_bound_time(tower, KinematicLimits.defaults(), A_DEFAULT)
    assert lb.T_lb == lb.T_up == pytest.approx(20.0)
    assert rest_to_rest_time(0.0, 15.0, 1.0) == 0.0


def test_lower_bound_bad_input():
    with pytest.raises(DynamicsError, match="at least 2"):
        lower_bound_time(np.zeros((1, 3)), KinematicLimits.defaults(), 5.0)
    with pytest.raises(DynamicsError, match="a_max"):
        lower_bound_time(np.zeros((2, 3)), KinematicLimits.defaults(), 0.0)
    with pytest.raises(DynamicsError, match="finite"):
        lower_bound_time(np.array([[0, 0, 0], [np.inf, 0, 0]]), KinematicLimits(), 5.0)
