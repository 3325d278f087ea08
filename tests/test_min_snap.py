"""Minimum-snap reference: interpolation, rest ends, C4/C6 knots, optimality, sigma_3, determinism."""

import time

import numpy as np
import pytest
from numpy.polynomial import polynomial as P

from qpsfly.dynamics.min_snap import (
    min_snap_trajectory,
    normalised_coefficients,
    snap_cost,
    trajectory_from_knot_derivatives,
)
from qpsfly.dynamics.trajectory import PiecewisePolynomial
from qpsfly.errors import DynamicsError


def _random_path(n_segments: int, seed: int = 3):
    rng = np.random.default_rng(seed)
    waypoints = np.cumsum(rng.normal(scale=40.0, size=(n_segments + 1, 3)), axis=0)
    waypoints[:, 2] = 750.0 + 0.1 * waypoints[:, 2]
    durations = rng.uniform(0.5, 12.0, size=n_segments)
    return waypoints, durations


def _knot_jumps(pp: PiecewisePolynomial, order: int) -> tuple[float, float]:
    """(max |jump| of the order-th derivative at interior knots, max |value| there)."""
    durations = np.diff(pp.breaks_s)
    left = np.array([[P.polyval(durations[k], P.polyder(pp.coeffs[k, i], order))
                      for i in range(3)] for k in range(pp.n_pieces - 1)])
    right = np.array([[P.polyval(0.0, P.polyder(pp.coeffs[k, i], order))
                       for i in range(3)] for k in range(1, pp.n_pieces)])
    return float(np.max(np.abs(left - right))), float(np.max(np.abs(right)))


def test_passes_through_waypoints_and_rests_at_both_ends_only():
    waypoints, durations = _random_path(25)
    pp = min_snap_trajectory(waypoints, durations, t0_s=12.5)
    assert pp.n_pieces == 25 and pp.t_start_s == 12.5
    np.testing.assert_allclose(pp.breaks_s, 12.5 + np.concatenate([[0], np.cumsum(durations)]))
    samples = pp.sample(pp.breaks_s)
    np.testing.assert_allclose(samples[:, 0], waypoints, rtol=0, atol=1e-9)
    np.testing.assert_allclose(samples[[0, -1], 1:4], 0.0, atol=1e-9)
    # non-stop: the interior knots are passed at speed
    assert np.all(np.linalg.norm(samples[1:-1, 1], axis=1) > 1e-3)


@pytest.mark.parametrize("order", [1, 2, 3, 4, 5, 6])
def test_optimum_is_c6_at_the_interior_knots(order):
    waypoints, durations = _random_path(30, seed=11)
    jump, scale = _knot_jumps(min_snap_trajectory(waypoints, durations), order)
    assert jump <= 1e-7 * scale


def test_seventh_derivative_jumps():
    # C6, not C7: otherwise the pieces would be one polynomial; guards the C6 test's meaning.
    waypoints, durations = _random_path(30, seed=11)
    jump, scale = _knot_jumps(min_snap_trajectory(waypoints, durations), 7)
    assert jump > 1e-3 * scale


def test_perturbing_free_interior_derivatives_raises_the_snap_cost():
    waypoints, durations = _random_path(8, seed=5)
    pp = min_snap_trajectory(waypoints, durations)
    knots = pp.sample(pp.breaks_s)[:, 1:4]  # (N, 3, 3): v, a, j at each knot
    optimum = snap_cost(pp)
    same = trajectory_from_knot_derivatives(waypoints, knots, durations)
    assert snap_cost(same) == pytest.approx(optimum, rel=1e-9)
    rng = np.random.default_rng(0)
    for _ in range(20):
        direction = np.zeros_like(knots)
        direction[1:-1] = rng.normal(size=direction[1:-1].shape) * np.abs(knots[1:-1]).mean(0)
        for sign in (1.0, -1.0):
            moved = trajectory_from_knot_derivatives(
                waypoints, knots + sign * 1e-3 * direction, durations)
            assert snap_cost(moved) > optimum


def test_snap_cost_matches_quadrature():
    waypoints, durations = _random_path(4, seed=2)
    pp = min_snap_trajectory(waypoints, durations)
    nodes, weights = np.polynomial.legendre.leggauss(8)  # exact for degree 6 integrands
    total = 0.0
    for k in range(pp.n_pieces):
        t = pp.breaks_s[k] + 0.5 * durations[k] * (nodes + 1.0)
        snap = pp.sample(t)[:, 4]
        total += 0.5 * durations[k] * float(np.sum(weights * np.sum(snap**2, axis=1)))
    assert snap_cost(pp) == pytest.approx(total, rel=1e-10)


def test_one_segment_is_exactly_sigma3():
    waypoints = np.array([[10.0, -4.0, 752.0], [130.0, 60.0, 760.0]])
    pp = min_snap_trajectory(waypoints, [9.5], t0_s=3.0)
    ref = PiecewisePolynomial.from_waypoints(waypoints, [3.0, 12.5])
    np.testing.assert_allclose(pp.coeffs, ref.coeffs, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(pp.breaks_s, ref.breaks_s)


def test_uniform_time_scaling_keeps_the_shape():
    waypoints, durations = _random_path(6, seed=8)
    a = min_snap_trajectory(waypoints, durations)
    b = min_snap_trajectory(waypoints, 2.5 * durations)
    t = np.linspace(0.0, a.t_end_s, 101)
    sa, sb = a.sample(t), b.sample(2.5 * t)
    np.testing.assert_allclose(sb[:, 0], sa[:, 0], atol=1e-8)
    np.testing.assert_allclose(sb[:, 1], sa[:, 1] / 2.5, atol=1e-8)
    np.testing.assert_allclose(sb[:, 2], sa[:, 2] / 2.5**2, atol=1e-8)


def test_normalised_coefficients_are_the_pieces_in_unit_time():
    waypoints, durations = _random_path(5, seed=4)
    pp = min_snap_trajectory(waypoints, durations)
    b = normalised_coefficients(waypoints, durations)
    np.testing.assert_allclose(b / durations[:, None, None] ** np.arange(8), pp.coeffs,
                               rtol=1e-12, atol=1e-12)


def test_deterministic_bit_identical_and_independent_of_t0():
    waypoints, durations = _random_path(200, seed=9)
    durations = np.ceil(durations * 1000.0) / 1000.0  # whole milliseconds, as on the wire
    a = min_snap_trajectory(waypoints, durations)
    b = min_snap_trajectory(waypoints.copy(), durations.copy())
    c = min_snap_trajectory(waypoints, durations, t0_s=1234.5)
    assert a.coeffs.tobytes() == b.coeffs.tobytes()
    assert a.breaks_s.tobytes() == b.breaks_s.tobytes()
    assert a.coeffs.tobytes() == c.coeffs.tobytes()


def test_repeated_waypoint_and_widely_spread_durations():
    waypoints = np.array([[0, 0, 0], [5, 0, 0], [5, 0, 0], [5, 40, 3.0]])
    pp = min_snap_trajectory(waypoints, [0.05, 2.0, 5.0])
    np.testing.assert_allclose(pp.sample(pp.breaks_s)[:, 0], waypoints, atol=1e-9)
    # a factor 1e5 between neighbours: refused, never a reference that misses waypoints
    with pytest.raises(DynamicsError, match="too wide a range"):
        min_snap_trajectory(waypoints, [0.001, 2.0, 100.0])


def test_two_thousand_segments_solve_time_printed(capsys):
    waypoints, durations = _random_path(2000, seed=1)
    min_snap_trajectory(waypoints[:3], durations[:2])  # warm imports
    start = time.perf_counter()
    pp = min_snap_trajectory(waypoints, durations)
    elapsed = time.perf_counter() - start
    with capsys.disabled():
        print(f"\nmin_snap_trajectory, 2000 segments: {elapsed * 1e3:.1f} ms")
    np.testing.assert_allclose(pp.sample(pp.breaks_s)[:, 0], waypoints, atol=1e-9)


@pytest.mark.parametrize(
    "waypoints, durations, message",
    [
        (np.zeros((1, 3)), np.zeros(0), "at least 2 waypoints"),
        (np.zeros((3, 2)), np.ones(2), "shape (N, 3)"),
        (np.zeros((3, 3)), np.ones(3), "one duration per segment"),
        (np.array([[0, 0, 0], [1, np.nan, 0]]), np.ones(1), "finite"),
        (np.zeros((3, 3)), np.array([1.0, 0.0]), "> 0"),
        (np.zeros((3, 3)), np.array([1.0, -2.0]), "> 0"),
        (np.zeros((3, 3)), np.array([1.0, np.inf]), "finite"),
    ],
)
def test_bad_input_is_one_line_dynamics_error(waypoints, durations, message):
    with pytest.raises(DynamicsError) as info:
        min_snap_trajectory(waypoints, durations)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_bad_knot_derivatives_and_degenerate_durations():
    with pytest.raises(DynamicsError, match="knot derivatives must have shape"):
        trajectory_from_knot_derivatives(np.zeros((3, 3)), np.zeros((3, 3)), [1.0, 1.0])
    with pytest.raises(DynamicsError, match="too wide a range"):
        min_snap_trajectory(np.random.default_rng(0).normal(size=(5, 3)) * 50,
                            [1, 1e8, 1, 1e-8])
