"""Time allocation: limits honoured on dense samples, whole ms, monotone, certify hook."""

import itertools
import math
import warnings

import numpy as np
import pytest

from qpsfly.dynamics.limits import (
    AirDrag,
    KinematicLimits,
    max_horizontal_accel,
    trajectory_extrema,
)
from qpsfly.dynamics.min_snap import min_snap_trajectory
from qpsfly.dynamics.time_allocation import _tilt_need_in_drag, allocate_durations
from qpsfly.errors import DynamicsError
from qpsfly.planning.nonstop import subdivide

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


# the shipped missions' drag on the paper's 0.8 kg vehicle: c1 0.08 N s/m, c2 0.018 N s^2/m^2
DRAG = AirDrag.of_plant(0.08, 0.018, 0.8)


def _tilt_holds(a, v, need, drag, tan_max, g=9.81):
    f = a + drag.scaled_accel(v, need)
    return np.hypot(f[..., 0], f[..., 1]) <= tan_max * (g * need**2 + f[..., 2]) + 1e-12


def test_tilt_need_in_drag_is_the_smallest_feasible_scale_in_calm_air_and_in_wind():
    rng = np.random.default_rng(7)
    v = rng.normal(size=(400, 3)) * [8.0, 8.0, 2.0]
    a = rng.normal(size=(400, 3)) * 3.0
    tan_max = math.tan(math.radians(35.0))
    calm = _tilt_need_in_drag(v, a, tan_max, 9.81, DRAG)
    assert np.all(_tilt_holds(a, v, calm, DRAG, tan_max))
    moving = calm > 1e-3
    assert moving.sum() > 300
    # 1e-6 faster and the tilt breaks: the scale is the smallest (to float noise)
    assert np.all(~_tilt_holds(a, v, calm * (1.0 - 1e-6), DRAG, tan_max)[moving])
    # the bisection (the path taken in wind) agrees from above to its 0.04 %
    barely = AirDrag(DRAG.linear_per_s, DRAG.quadratic_per_m, (1e-300, 0.0, 0.0))
    bisected = _tilt_need_in_drag(v, a, tan_max, 9.81, barely)
    np.testing.assert_allclose(bisected[moving], calm[moving], rtol=5e-4)
    assert np.all(bisected[moving] >= calm[moving] * (1.0 - 1e-9))
    windy = AirDrag(DRAG.linear_per_s, DRAG.quadratic_per_m, (4.0, -2.0, 0.0))
    need = _tilt_need_in_drag(v, a, tan_max, 9.81, windy)
    assert np.all(_tilt_holds(a, v, need, windy, tan_max))
    assert np.all(~_tilt_holds(a, v, need * (1.0 - 1e-3), windy, tan_max)[need > 1e-2])
    # feasible however fast (alpha -> 0) but not at every scale: the answer is the largest
    # root of the margin. Climbing hard at 15 m/s east, the margin is the quadratic
    # 0.7 g alpha^2 - c1/m 15 alpha + (0.7 a_U - c2/m 15^2) (drag and thrust in one line)
    t07 = 0.7
    a_up = (DRAG.quadratic_per_m * 225.0 + 0.01) / t07
    dip = _tilt_need_in_drag(np.array([[15.0, 0.0, 0.0]]), np.array([[0.0, 0.0, a_up]]), t07,
                             9.81, DRAG)
    q, lin = t07 * 9.81, -DRAG.linear_per_s * 15.0
    root = (-lin + math.sqrt(lin * lin - 4.0 * q * 0.01)) / (2.0 * q)
    assert dip[0] == pytest.approx(root, rel=1e-9) and root > 0.2
    # hovering in a wind it cannot hover in at this tilt: no scale is enough
    gale = AirDrag(DRAG.linear_per_s, DRAG.quadratic_per_m, (30.0, 0.0, 0.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        hover = np.zeros((4, 3))
        assert np.all(np.isinf(_tilt_need_in_drag(hover, hover, tan_max, 9.81, gale)))
        # and a duration SLSQP may try, a sample at 1e10 m/s, gets its (finite) scale
        fast = _tilt_need_in_drag(v * 1e9, a * 1e9, tan_max, 9.81, windy)
    assert np.all(np.isfinite(fast)) and np.all(_tilt_holds(a * 1e9, v * 1e9, fast, windy,
                                                             tan_max))
    # without drag it is the drag-free closed form
    still = AirDrag(0.0, 0.0)
    free = np.sqrt(np.clip(np.hypot(a[:, 0], a[:, 1]) / tan_max - a[:, 2], 0.0, None) / 9.81)
    np.testing.assert_allclose(_tilt_need_in_drag(v, a, tan_max, 9.81, still), free,
                               rtol=1e-9, atol=1e-12)


def _uniform_scale_in_drag(waypoints, durations_s, drag, tilt_max_deg):
    """Smallest uniform stretch (to 1e-4) of ``durations_s`` whose drag tilt holds."""
    lo, hi = 1.0, 4.0
    while hi - lo > 1e-4:
        mid = 0.5 * (lo + hi)
        pp = min_snap_trajectory(waypoints, durations_s * mid)
        if trajectory_extrema(pp, 0.01, drag=drag).tilt_deg <= tilt_max_deg:
            hi = mid
        else:
            lo = mid
    return hi


def test_in_drag_the_tilt_holds_for_the_thrust_that_overcomes_it_and_beats_slowing_down():
    # two 150 m legs at a right angle, in pieces of at most 13 m as the non-stop planner
    # cuts them: the curve holds the speed limit along each leg
    wp = subdivide(np.array([[0.0, 0.0, 750.0], [150.0, 0.0, 750.0], [150.0, 150.0, 750.0]]),
                   13.0)
    still = allocate_durations(wp, LIMITS, A_MAX)
    pp = min_snap_trajectory(wp, still.durations_s)
    # the drag-free allocation cannot be flown in this drag at 35 deg...
    assert trajectory_extrema(pp, 0.01, drag=DRAG).tilt_deg > LIMITS.tilt_max_deg + 1.0
    alloc = allocate_durations(wp, LIMITS, A_MAX, drag=DRAG)
    # ... the drag-aware one can: its extrema are measured with the drag
    ex = trajectory_extrema(min_snap_trajectory(wp, alloc.durations_s), 0.01, drag=DRAG)
    assert ex == alloc.extrema
    _assert_within(ex, LIMITS)
    assert alloc.usage.tilt > 0.99
    # and it is faster than the drag-free shape slowed down uniformly until it can
    slowed = _uniform_scale_in_drag(wp, still.durations_s, DRAG, LIMITS.tilt_max_deg)
    assert alloc.total_s < 0.97 * slowed * still.total_s
