"""Time allocation: limits honoured on dense samples, whole ms, monotone, certify hook."""

import itertools
import math

import numpy as np
import pytest

from qpsfly.dynamics.limits import KinematicLimits, max_horizontal_accel, trajectory_extrema
from qpsfly.dynamics.min_snap import min_snap_trajectory
from qpsfly.dynamics.time_allocation import allocate_durations
from qpsfly.errors import DynamicsError

LIMITS = KinematicLimits.defaults()
A_MAX = max_horizontal_accel(LIMITS, None)


def campus_like() -> np.ndarray:
    """900 m horizontal, 10 waypoints, corners 20..120 deg, 30 m of climbs, 25 m of descents."""
    lengths = [60.0, 140.0, 90.0, 45.0, 150.0, 80.0, 120.0, 70.0, 145.0]
    turns = np.radians([20.0, -45.0, 90.0, -120.0, 35.0, 60.0, -30.0, 100.0])
    dz = [10.0, 12.0, 8.0, 0.0, -10.0, 0.0, -15.0, 0.0, 0.0]
    heading = np.concatenate([[0.3], 0.3 + np.cumsum(turns)])
    p = [np.array([0.0, 0.0, 753.0])]
    for length, h, z in zip(lengths, heading, dz):
        p.append(p[-1] + [length * math.cos(h), length * math.sin(h), z])
    return np.array(p)


def _assert_within(extrema, limits):
    assert extrema.horizontal_speed_m_s <= limits.horizontal_speed_max_m_s
    assert extrema.climb_rate_m_s <= limits.climb_rate_max_m_s
    assert extrema.descent_rate_m_s <= limits.descent_rate_max_m_s
    assert extrema.tilt_deg <= limits.tilt_max_deg


@pytest.fixture(scope="module")
def campus_allocation():
    return allocate_durations(campus_like(), LIMITS, A_MAX)


def test_limits_hold_on_dense_samples_and_durations_are_whole_ms(campus_allocation, capsys):
    alloc = campus_allocation
    ms = alloc.durations_s * 1000.0
    np.testing.assert_array_equal(ms, np.round(ms))
    assert alloc.total_s == pytest.approx(float(np.sum(alloc.durations_s)), abs=1e-9)
    pp = min_snap_trajectory(campus_like(), alloc.durations_s)
    ex = trajectory_extrema(pp, dt_s=0.01)
    assert ex == alloc.extrema
    _assert_within(ex, LIMITS)
    assert alloc.usage.worst <= 1.0
    # a limit is active: the plan is not merely slow
    assert alloc.usage.worst > 0.99
    # finer than the allocation's own grid: the peaks it missed are < 0.1 %
    fine = trajectory_extrema(pp, dt_s=0.001)
    assert fine.horizontal_speed_m_s <= 15.0 * 1.001
    assert fine.descent_rate_m_s <= 1.5 * 1.001
    with capsys.disabled():
        print(f"\ncampus-like 900 m: T = {alloc.total_s:.3f} s, T_lb = "
              f"{alloc.lower_bound.T_lb:.2f} s, ratio {alloc.ratio:.3f}; stage-1 shape alone "
              f"{alloc.start_need * alloc.initial_total_s:.1f} s; {alloc.evaluations} evals")


def test_never_beats_the_lower_bound(campus_allocation):
    assert campus_allocation.total_s >= campus_allocation.lower_bound.T_lb
    assert campus_allocation.ratio == pytest.approx(
        campus_allocation.total_s / campus_allocation.lower_bound.T_lb)


def test_refinement_beats_the_globally_scaled_start(campus_allocation):
    plain = allocate_durations(campus_like(), LIMITS, A_MAX, refine=False)
    _assert_within(plain.extrema, LIMITS)
    assert campus_allocation.total_s < 0.95 * plain.total_s


def test_deterministic(campus_allocation):
    again = allocate_durations(campus_like(), LIMITS, A_MAX)
    assert again.durations_s.tobytes() == campus_allocation.durations_s.tobytes()


def test_looser_limits_never_give_a_longer_plan():
    wp = campus_like()
    totals = []
    for factor, tilt in [(1.0, 35.0), (1.2, 35.0), (1.2, 40.0), (1.5, 45.0)]:
        limits = KinematicLimits(15.0 * factor, 3.0 * factor, 1.5 * factor, tilt)
        alloc = allocate_durations(wp, limits, max_horizontal_accel(limits, None))
        _assert_within(alloc.extrema, limits)
        totals.append(alloc.total_s)
    # a local optimum of a non-convex problem: equal up to the 1 ms of the wire's rounding
    assert all(b <= a + 1e-3 for a, b in itertools.pairwise(totals)), totals
    assert totals[-1] < totals[0]


def test_straight_line_with_collinear_waypoints_is_near_the_bound():
    line = np.column_stack([np.linspace(0.0, 900.0, 10), np.zeros(10), np.full(10, 750.0)])
    alloc = allocate_durations(line, LIMITS, A_MAX)
    _assert_within(alloc.extrema, LIMITS)
    assert alloc.lower_bound.T_lb <= alloc.total_s <= 1.25 * alloc.lower_bound.T_lb


def test_tilt_binds_on_a_short_hop_and_jerk_bound_is_enforced():
    hop = np.array([[0, 0, 750.0], [20.0, 5.0, 750.0], [40.0, -5.0, 751.0]])
    limits = KinematicLimits(tilt_max_deg=20.0)
    alloc = allocate_durations(hop, limits, max_horizontal_accel(limits, None))
    assert alloc.extrema.tilt_deg <= 20.0
    assert alloc.usage.tilt > 0.99
    jerk = allocate_durations(hop, limits, max_horizontal_accel(limits, None), jerk_max_m_s3=2.0)
    pp = min_snap_trajectory(hop, jerk.durations_s)
    t = np.arange(0.0, pp.t_end_s, 0.01)
    assert np.max(np.linalg.norm(pp.sample(t)[:, 3], axis=1)) <= 2.0
    assert jerk.total_s > alloc.total_s


def test_certify_hook_is_honoured_by_the_global_bisection(campus_allocation):
    calls = []
    floor = 1.3 * campus_allocation.total_s

    def certify(durations_s):
        calls.append(np.array(durations_s))
        return float(np.sum(durations_s)) >= floor

    alloc = allocate_durations(campus_like(), LIMITS, A_MAX, certify=certify)
    assert alloc.certified is True
    assert floor <= alloc.total_s <= floor + 0.01
    assert any(float(np.sum(c)) < floor for c in calls)  # it was asked and refused faster
    _assert_within(alloc.extrema, LIMITS)
    with pytest.raises(DynamicsError, match="certify"):
        allocate_durations(campus_like()[:3], LIMITS, A_MAX, certify=lambda d: False)


def test_single_segment_and_repeated_waypoint():
    one = allocate_durations([[0, 0, 0], [100.0, 0, 0]], LIMITS, A_MAX)
    # rest to rest is sigma_3: peak speed 2.1875 L / T
    assert one.total_s == pytest.approx(2.1875 * 100.0 / 15.0, abs=2e-3)
    rep = allocate_durations([[0, 0, 0], [30.0, 0, 0], [30.0, 0, 0], [30, 30, 0]], LIMITS, A_MAX)
    _assert_within(rep.extrema, LIMITS)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"limits": KinematicLimits()}, "at least one configured limit"),
        ({"jerk_max_m_s3": 0.0}, "jerk_max"),
        ({"dt_s": 0.0}, "sample spacing"),
        ({"a_max_m_s2": -1.0}, "a_max"),
        ({"waypoints_m": np.zeros((1, 3))}, "at least 2"),
    ],
)
def test_bad_input(kwargs, message):
    args = {"waypoints_m": campus_like(), "limits": LIMITS, "a_max_m_s2": A_MAX} | kwargs
    with pytest.raises(DynamicsError, match=message):
        allocate_durations(**args)
