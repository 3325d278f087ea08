"""sigma_3 and PiecewisePolynomial: values, analytic derivatives, holds, bad input."""

import numpy as np
import pytest

from qpsfly.dynamics import PiecewisePolynomial, sigma3
from qpsfly.errors import DynamicsError


def test_sigma3_boundary_values_and_full_stops():
    assert sigma3(0.0) == 0.0
    assert sigma3(1.0) == pytest.approx(1.0, abs=1e-14)
    for order in (1, 2, 3):
        assert sigma3(0.0, order) == 0.0
        assert sigma3(1.0, order) == pytest.approx(0.0, abs=1e-11)


def test_sigma3_derivative_maxima():
    s = np.linspace(0.0, 1.0, 200001)
    expected = {1: 2.1875, 2: 7.5132, 3: 52.5, 4: 840.0}
    for order, peak in expected.items():
        assert np.abs(sigma3(s, order)).max() == pytest.approx(peak, rel=2e-5)
    assert sigma3(0.0, 4) == 840.0
    assert sigma3(1.0, 4) == pytest.approx(-840.0, rel=1e-12)


def test_sigma3_derivatives_match_finite_differences():
    s = np.linspace(0.05, 0.95, 19)
    h = 1e-5
    for order in range(4):
        fd = (sigma3(s + h, order) - sigma3(s - h, order)) / (2 * h)
        np.testing.assert_allclose(fd, sigma3(s, order + 1), rtol=1e-6, atol=1e-6)


def test_sigma3_rejects_bad_order():
    with pytest.raises(DynamicsError):
        sigma3(0.5, 5)


def test_from_waypoints_passes_through_waypoints_with_full_stops():
    wp = np.array([[0.0, 0.0, 10.0], [10.0, -5.0, 12.0], [12.0, 0.0, 11.0]])
    times = np.array([1.0, 6.0, 8.5])
    traj = PiecewisePolynomial.from_waypoints(wp, times)
    assert traj.t_start_s == 1.0 and traj.t_end_s == 8.5 and traj.n_pieces == 2
    samples = traj.sample(times)
    np.testing.assert_allclose(samples[:, 0], wp, atol=1e-12)
    np.testing.assert_allclose(samples[:, 1:4], 0.0, atol=1e-9)
    # Snap at a leg start is 840 d / T^4 along the leg.
    snap0 = traj.evaluate(1.0)[4]
    np.testing.assert_allclose(snap0, 840.0 * (wp[1] - wp[0]) / 5.0**4, rtol=1e-12)
    # Mid-leg value: sigma_3(0.5) = 0.5.
    np.testing.assert_allclose(traj.evaluate(3.5)[0], 0.5 * (wp[0] + wp[1]), atol=1e-12)


def test_sample_derivatives_match_finite_differences():
    rng = np.random.default_rng(7)
    wp = rng.uniform(-20, 20, size=(4, 3))
    traj = PiecewisePolynomial.from_waypoints(wp, [0.0, 3.0, 4.5, 9.0])
    t = rng.uniform(0.1, 8.9, size=50)
    t = t[np.min(np.abs(t[:, None] - np.array([3.0, 4.5])[None, :]), axis=1) > 1e-3]
    h = 1e-6
    fd = (traj.sample(t + h) - traj.sample(t - h)) / (2 * h)
    np.testing.assert_allclose(fd[:, :4], traj.sample(t)[:, 1:], rtol=1e-5, atol=1e-4)


def test_outside_the_breaks_the_reference_holds():
    wp = np.array([[0.0, 0.0, 0.0], [3.0, 4.0, 0.0]])
    traj = PiecewisePolynomial.from_waypoints(wp, [0.0, 2.0])
    before, after = traj.evaluate(-5.0), traj.evaluate(100.0)
    np.testing.assert_array_equal(before[0], wp[0])
    np.testing.assert_allclose(after[0], wp[1], atol=1e-12)
    np.testing.assert_array_equal(before[1:], 0.0)
    np.testing.assert_array_equal(after[1:], 0.0)


def test_hold_and_setpoint_pieces():
    hold = PiecewisePolynomial.hold([1.0, 2.0, 3.0], t_start_s=4.0)
    assert hold.t_end_s == np.inf
    np.testing.assert_array_equal(hold.evaluate(1e6)[0], [1.0, 2.0, 3.0])
    sp = PiecewisePolynomial.from_setpoint(2.0, [0, 0, 5], [1, 0, 0], [0, 2, 0])
    out = sp.evaluate(4.0)
    np.testing.assert_allclose(out[0], [2.0, 4.0, 5.0])
    np.testing.assert_allclose(out[1], [1.0, 4.0, 0.0])
    np.testing.assert_allclose(out[2], [0.0, 2.0, 0.0])
    np.testing.assert_array_equal(out[3:], 0.0)


def test_then_switches_reference_at_the_next_start():
    first = PiecewisePolynomial.from_waypoints([[0, 0, 0], [1, 0, 0]], [0.0, 1.0])
    second = PiecewisePolynomial.hold([5.0, 5.0, 5.0], t_start_s=3.0)
    joined = first.then(second)
    np.testing.assert_allclose(joined.evaluate(0.5)[0], first.evaluate(0.5)[0])
    np.testing.assert_allclose(joined.evaluate(2.0)[0], [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(joined.evaluate(3.5)[0], [5.0, 5.0, 5.0])


def test_trajectory_is_frozen():
    traj = PiecewisePolynomial.hold([0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        traj.coeffs[0, 0, 0] = 1.0


@pytest.mark.parametrize(
    "positions, times, message",
    [
        ([[0, 0, 0], [1, 1, 1]], [0.0, 0.0], "increasing"),
        ([[0, 0, 0], [1, 1, 1]], [0.0], "one arrival time"),
        ([[0, 0], [1, 1]], [0.0, 1.0], "shape"),
        ([[0, 0, np.nan], [1, 1, 1]], [0.0, 1.0], "finite"),
    ],
)
def test_from_waypoints_rejects_bad_input(positions, times, message):
    with pytest.raises(DynamicsError, match=message):
        PiecewisePolynomial.from_waypoints(positions, times)


def test_constructor_rejects_bad_breaks():
    with pytest.raises(DynamicsError):
        PiecewisePolynomial(np.array([1.0, 0.0]), np.zeros((1, 3, 8)))
    with pytest.raises(DynamicsError):
        PiecewisePolynomial(np.array([0.0, 1.0]), np.zeros((1, 3, 9)))
