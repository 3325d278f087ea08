"""The SITL vehicle's safety monitor gets the mission's kinematic limits, its plant the
mission's whole drag law (linear and quadratic)."""

from __future__ import annotations

import numpy as np
from test_sim_support import make_vehicle

from qpsfly.dynamics import PiecewisePolynomial
from qpsfly.dynamics.limits import KinematicLimits
from qpsfly.mission import EnvironmentSpec


def _fly_fast_line(v) -> tuple[list, float]:
    """Armed at home, 5 m up, then a 20 m east, 4 m up sigma_3 leg in 4 s (peak
    2.1875 * 20 / 4 = 10.9 m/s east): the violation events and the fastest flown speed."""
    v.sim.armed = True
    p0 = v.position_m + [0.0, 0.0, 5.0]
    v.sim.set_reference(PiecewisePolynomial.from_waypoints(
        np.array([v.position_m, p0, p0 + [20.0, 0.0, 4.0]]), [v.t_s, v.t_s + 5.0, v.t_s + 9.0]))
    events, fastest = [], 0.0
    for _ in range(500):  # 10 s of 20 ms chunks
        fastest = max(fastest, v.step(20, 0.0).max_horizontal_speed_m_s)
        events += v.drain()[1]
    return [e for e in events if e.name == "violation"], fastest


def test_the_monitor_reports_each_configured_limit_and_does_not_clamp():
    limits = KinematicLimits(horizontal_speed_max_m_s=5.0, tilt_max_deg=60.0)
    v = make_vehicle(kinematic_limits=limits)
    assert v.sim.limits.kinematic is limits
    violations, fastest = _fly_fast_line(v)
    kinds = {e.text for e in violations}
    assert kinds == {"horizontal_speed"}, kinds  # the tilt limit held, the others unset
    first = violations[0]
    value, limit = first.data
    assert limit == 5.0 and 5.0 < value < 5.1  # reported as it crossed
    # the reference was flown as given, not clamped to the limit
    assert 10.5 < fastest < 11.5 and v.position_m[0] - v.home_m[0] > 19.5
    # a vehicle without limits flies the same leg without a report
    assert _fly_fast_line(make_vehicle())[0] == []


def test_a_fault_rebuilds_the_simulator_with_the_same_limits_and_drag():
    env = EnvironmentSpec(drag_n_s_m=0.08, drag_quadratic_n_s2_m2=0.018)
    limits = KinematicLimits(climb_rate_max_m_s=3.0)
    v = make_vehicle(kinematic_limits=limits, environment=env,
                     rng=np.random.default_rng(1))
    for sim in (v.sim, None):
        if sim is None:
            v._on_fault("NONFINITE")  # the vehicle resets its simulator after a fault
            sim = v.sim
        assert sim.plant.linear_drag_n_s_m == 0.08
        assert sim.plant.quadratic_drag_n_s2_m2 == 0.018
        assert sim.limits.kinematic is limits
