"""Closed-loop behaviour: tracking with both laws, gains, rotor-bound and singular cases."""

import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from qpsfly.dynamics import (
    ControlLaw,
    ControllerGains,
    ExitStatus,
    PiecewisePolynomial,
    QPSParams,
    SafetyLimits,
    Simulator,
    VehicleState,
    ViolationKind,
    simulate,
)
from qpsfly.dynamics.controller import chain_gains_from_poles, chain_gains_lqr
from qpsfly.errors import DynamicsError

PARAMS = QPSParams()
START = np.array([0.0, 0.0, 10.0])


def leg(length_m, duration_s, direction=(1.0, 0.0, 0.0)):
    end = START + length_m * np.asarray(direction, dtype=float)
    return PiecewisePolynomial.from_waypoints([START, end], [0.0, duration_s])


def chain_gains(gains):
    """(k0, k1, k2, k3) of the x chain."""
    return gains.K[0, [0, 3, 6, 9]]


def test_default_gains_are_hurwitz_with_the_documented_poles():
    gains = ControllerGains.default()
    assert gains.method == "poles"
    eig = np.sort(gains.closed_loop_eigenvalues.real)
    expected = np.sort([-3, -4, -5, -6] * 3 + [-4, -5])
    np.testing.assert_allclose(eig, expected, atol=1e-6)
    np.testing.assert_allclose(chain_gains(gains), [360.0, 342.0, 119.0, 18.0], rtol=1e-9)
    # Block structure: the x row only sees x-chain errors.
    mask = np.zeros((4, 14), dtype=bool)
    for axis in range(3):
        mask[axis, [axis, 3 + axis, 6 + axis, 9 + axis]] = True
    mask[3, 12:14] = True
    assert np.all(gains.K[~mask] == 0.0)


def test_pole_placement_with_complex_poles_and_lqr():
    gains = ControllerGains.from_poles((-2 + 1j, -2 - 1j, -3, -4), (-2, -3))
    eig = gains.closed_loop_eigenvalues
    assert np.all(eig.real < 0)
    assert np.any(np.isclose(eig, -2 + 1j))
    lqr = ControllerGains.lqr(q_translation=(100, 10, 1, 0.1), r_translation=1.0)
    assert lqr.method == "lqr" and np.all(lqr.closed_loop_eigenvalues.real < 0)
    # LQR gain of a chain with R = 1: k0 = sqrt(q0).
    assert chain_gains(lqr)[0] == pytest.approx(10.0, rel=1e-8)


def _chain(order):
    return np.eye(order, k=1), np.eye(order)[:, -1:]


@pytest.mark.parametrize("poles", [
    (-3.0, -4.0, -5.0, -6.0),
    (-4.0, -5.0),
    (-2 + 1j, -2 - 1j, -3.0, -4.0),
    (-1 + 2j, -1 - 2j, -0.5 + 0.1j, -0.5 - 0.1j),
    (-0.7,),
])
def test_closed_form_pole_placement_equals_scipy_place_poles(poles):
    ours = chain_gains_from_poles(poles)
    theirs = scipy.signal.place_poles(*_chain(len(poles)), np.array(poles)).gain_matrix[0]
    np.testing.assert_allclose(ours, theirs, rtol=1e-9, atol=1e-9)
    assert ours.dtype == float


@pytest.mark.parametrize(("q", "r"), [
    ((1.0, 1.0, 1.0, 1.0), 1.0),
    ((100.0, 10.0, 1.0, 0.1), 1.0),
    ((3.0, 0.0, 0.0, 0.0), 0.01),
    ((1.0, 2.0), 5.0),
])
def test_closed_form_lqr_equals_scipy_care(q, r):
    a, b = _chain(len(q))
    x = scipy.linalg.solve_continuous_are(a, b, np.diag(q), np.array([[r]]))
    np.testing.assert_allclose(chain_gains_lqr(q, r), (b.T @ x / r)[0], rtol=1e-9)


def test_closed_form_gains_refuse_what_has_no_real_solution():
    with pytest.raises(DynamicsError, match="conjugate"):
        chain_gains_from_poles((-2 + 1j, -3.0))
    with pytest.raises(DynamicsError, match="finite"):
        chain_gains_from_poles((float("nan"), -1.0))
    with pytest.raises(DynamicsError, match="stabilising"):
        chain_gains_lqr((0.0, 1.0), 1.0)  # position unweighted: not detectable
    with pytest.raises(DynamicsError, match="r <= 0"):
        chain_gains_lqr((1.0, 1.0), 0.0)
    with pytest.raises(DynamicsError):
        ControllerGains.lqr(q_translation=(1.0, 1.0))


def test_non_hurwitz_gains_are_rejected():
    with pytest.raises(DynamicsError, match="Hurwitz"):
        ControllerGains(np.zeros((4, 14)))
    with pytest.raises(DynamicsError):
        ControllerGains.from_poles((1.0, -2.0, -3.0, -4.0), (-1.0, -2.0)).K  # noqa: B018
    with pytest.raises(DynamicsError):
        ControllerGains(np.zeros((3, 14)))


def test_snap_feedforward_tracks_10m_leg_in_5s_within_1cm():
    result = simulate(PARAMS, leg(10.0, 5.0), t_end_s=7.0)
    assert result.ok, result.violations
    assert result.max_tracking_error_m < 0.01
    assert result.tracking_error_m.max() <= result.max_tracking_error_m
    np.testing.assert_allclose(result.final_state.position_m, START + [10.0, 0, 0], atol=1e-3)
    # Real motion happened: the rotors left hover and the vehicle pitched.
    assert result.max_rotor_speed_rad_s > PARAMS.hover_rotor_speed_rad_s + 5
    assert np.abs(result.euler_rad[:, 1]).max() > 0.05


def test_paper_law_error_is_the_linear_response_to_the_reference_snap():
    gains = ControllerGains.default()
    k0, k1, k2, k3 = chain_gains(gains)
    error_filter = scipy.signal.lti([1.0], [1.0, k3, k2, k1, k0])
    for duration in (5.0, 10.0):
        result = simulate(PARAMS, leg(10.0, duration), t_end_s=duration + 3, law="paper")
        _, predicted, _ = scipy.signal.lsim(error_filter, result.reference[:, 4, 0], result.t_s)
        measured = result.reference[:, 0, 0] - result.position_m[:, 0]
        assert np.abs(measured - predicted).max() < 0.01 * np.abs(predicted).max()
        # And the feed-forward law removes that error almost entirely.
        ff = simulate(PARAMS, leg(10.0, duration), t_end_s=duration + 3)
        assert ff.max_tracking_error_m < 0.01 * result.max_tracking_error_m


def test_paper_law_error_scales_with_d_over_t4():
    gains = ControllerGains.default()
    k0, k1, k2, k3 = chain_gains(gains)
    error_filter = scipy.signal.lti([1.0], [1.0, k3, k2, k1, k0])
    durations = (10.0, 20.0, 40.0, 80.0)
    measured, theory = [], []
    for duration in durations:
        traj = leg(10.0, duration)
        result = simulate(PARAMS, traj, t_end_s=duration + 3, law="paper", record_stride=10)
        measured.append(result.max_tracking_error_m)
        t = np.linspace(0.0, duration + 3.0, 40001)
        _, predicted, _ = scipy.signal.lsim(error_filter, traj.sample(t)[:, 4, 0], t)
        theory.append(np.abs(predicted).max())
    doubling_ratios = np.array(measured[:-1]) / np.array(measured[1:])
    theory_ratios = np.array(theory[:-1]) / np.array(theory[1:])
    # Each doubling of T divides the peak by what the linear theory says (10.9, 12.6, 14.2
    # with these poles), rising towards 2^4 = 16 as the error becomes quasi-static:
    # e -> snap / k0 = 840 d / (T^4 k0).
    np.testing.assert_allclose(doubling_ratios, theory_ratios, rtol=0.01)
    assert np.all(np.diff(doubling_ratios) > 0) and doubling_ratios[-1] > 14.0
    assert np.all(doubling_ratios < 16.0)
    normalised = np.array(measured) * np.array(durations) ** 4 / 10.0
    assert np.all(np.diff(normalised) > 0) and 0.85 < normalised[-1] / (840.0 / k0) < 1.0
    # Linear in the distance.
    double = simulate(PARAMS, leg(20.0, 10.0), t_end_s=13.0, law="paper", record_stride=10)
    assert double.max_tracking_error_m / measured[0] == pytest.approx(2.0, rel=0.01)


def test_aggressive_leg_violates_the_rotor_bound_and_names_it():
    limits = SafetyLimits(rotor_speed_max_rad_s=400.0, tracking_error_max_m=0.35)
    result = simulate(PARAMS, leg(30.0, 2.5), t_end_s=4.0, limits=limits)
    assert not result.ok
    high = result.violation(ViolationKind.ROTOR_SPEED_HIGH)
    assert high is not None and high.kind == "rotor_speed_high"
    assert high.value > 400.0 and high.limit == 400.0
    assert 0.0 <= high.time_s < 2.5
    assert result.max_rotor_speed_rad_s >= high.value
    # The applied speeds never exceed s_max: the plant clips.
    assert result.rotor_speed_rad_s.max() <= 400.0
    assert result.rotor_command_rad_s.max() > 400.0
    # Stopping at the first violation ends the run there with status VIOLATION.
    stopped = simulate(PARAMS, leg(30.0, 2.5), t_end_s=4.0, limits=limits, stop_on_violation=True)
    assert stopped.status is ExitStatus.VIOLATION
    first = min(v.time_s for v in result.violations)
    assert stopped.t_s[-1] == pytest.approx(first, abs=1e-9)
    assert stopped.violations[0].time_s == pytest.approx(first, abs=1e-9)


def test_gentle_leg_is_valid_under_the_same_limits():
    limits = SafetyLimits(rotor_speed_max_rad_s=400.0, tracking_error_max_m=0.35)
    result = simulate(PARAMS, leg(30.0, 8.0), t_end_s=10.0, limits=limits)
    assert result.ok and result.violations == ()
    assert 0.0 < result.min_rotor_speed_rad_s < result.max_rotor_speed_rad_s < 400.0


@pytest.mark.parametrize("law", list(ControlLaw))
def test_legs_timed_at_the_rotor_limit_stay_within_delta(law):
    # Bisection on T as the planner does, for a Table-3-like leg (-368,-162,753) ->
    # (-348,-143,756): at the fastest valid T the tracking error is inside delta.
    start, end = np.array([-368.0, -162.0, 753.0]), np.array([-348.0, -143.0, 756.0])
    limits = SafetyLimits(400.0)

    def run(duration):
        traj = PiecewisePolynomial.from_waypoints([start, end], [0.0, duration])
        return simulate(
            PARAMS,
            traj,
            t_end_s=duration + 2.0,
            law=law,
            limits=limits,
            stop_on_violation=True,
            record_stride=10**9,
        )

    lo, hi = 1.0, 8.0
    assert not run(lo).ok and run(hi).ok
    while (hi - lo) / hi > 0.01:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if run(mid).ok else (mid, hi)
    best = run(hi)
    assert best.max_rotor_speed_rad_s > 390.0
    assert best.max_tracking_error_m < 0.35


def test_initial_errors_of_decimetres_do_not_saturate_the_rotors():
    hold = PiecewisePolynomial.hold(START)
    initial = VehicleState.at_rest(START + [0.3, 0.3, 0.3], PARAMS)
    result = simulate(PARAMS, hold, t_end_s=6.0, initial_state=initial)
    assert result.ok
    assert 0.0 < result.min_rotor_speed_rad_s and result.max_rotor_speed_rad_s < 400.0
    np.testing.assert_allclose(result.final_state.position_m, START, atol=1e-4)


def test_thrust_singularity_ends_the_run_without_nan():
    # A reference falling faster than g needs p < 0.
    dive = PiecewisePolynomial.from_setpoint(0.0, START, acceleration_m_s2=[0.0, 0.0, -30.0])
    result = simulate(PARAMS, dive, t_end_s=3.0)
    assert result.status is ExitStatus.SINGULAR_THRUST
    assert 0 < result.n_steps < 3000
    for name in (
        "position_m",
        "velocity_m_s",
        "euler_rad",
        "rotor_command_rad_s",
        "reference",
        "tracking_error_m",
    ):
        assert np.all(np.isfinite(getattr(result, name))), name
    assert np.all(np.isfinite(result.final_state.as_array()))
    assert not result.ok


def test_attitude_singularity_ends_the_run_without_nan():
    # A sideways acceleration of 6 g tips the vehicle over 90 deg.
    swerve = PiecewisePolynomial.from_setpoint(0.0, START, acceleration_m_s2=[60.0, 0.0, 0.0])
    result = simulate(PARAMS, swerve, t_end_s=3.0)
    assert result.status is ExitStatus.SINGULAR_ATTITUDE
    assert np.all(np.isfinite(result.euler_rad))
    assert np.all(np.isfinite(result.final_state.as_array()))
    assert np.cos(result.final_state.euler_rad[:2]).min() < 1e-2


def test_overflowing_state_ends_nonfinite_and_keeps_the_last_finite_state():
    # Body rates of 1e160 rad/s overflow omega x J omega: the controller's commands (armed)
    # or the plant step (disarmed) become non-finite; the run stops with the last finite
    # state instead of handing NaN back.
    spinning = VehicleState(START, [0, 0, 0], [0, 0, 0], [1e160, 1e160, 0.0], PARAMS.weight_n, 0)
    armed = simulate(PARAMS, PiecewisePolynomial.hold(START), t_end_s=1.0, initial_state=spinning)
    assert armed.status is ExitStatus.NONFINITE and armed.n_steps == 0
    assert np.all(np.isfinite(armed.final_state.as_array()))
    sim = Simulator(PARAMS, initial_state=spinning)
    block = sim.advance(10)
    assert block.status is ExitStatus.NONFINITE
    assert np.all(np.isfinite(sim.state.as_array())) and sim.t_ns == block.n_steps * sim.dt_ns


def test_bad_simulate_arguments_raise_dynamics_error():
    with pytest.raises(DynamicsError, match="t_end_s"):
        simulate(PARAMS, PiecewisePolynomial.hold(START))
    with pytest.raises(DynamicsError, match="rate_hz"):
        simulate(PARAMS, leg(1.0, 1.0), rate_hz=0.0)
    with pytest.raises(DynamicsError, match="record_stride"):
        simulate(PARAMS, leg(1.0, 1.0), record_stride=0)
    with pytest.raises(DynamicsError, match="control law"):
        simulate(PARAMS, leg(1.0, 1.0), law="pid")
    with pytest.raises(DynamicsError):
        SafetyLimits(rotor_speed_max_rad_s=-1.0)
