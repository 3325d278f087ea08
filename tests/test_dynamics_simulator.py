"""The stateful Simulator: chunked stepping, arming, ground contact, plant options."""

import numpy as np
import pytest

from qpsfly.dynamics import (
    ExitStatus,
    PiecewisePolynomial,
    PlantOptions,
    QPSParams,
    SafetyLimits,
    Simulator,
    VehicleState,
    simulate,
)
from qpsfly.dynamics.simulate import ARM_IDLE_THRUST_FRACTION
from qpsfly.errors import DynamicsError

PARAMS = QPSParams()
START = np.array([5.0, -3.0, 20.0])
LEG = PiecewisePolynomial.from_waypoints([START, START + [8.0, 4.0, 2.0]], [0.0, 4.0])


def test_chunked_advance_equals_one_simulate_call():
    whole = simulate(PARAMS, LEG, t_end_s=5.0, limits=SafetyLimits(400.0, 0.35))
    sim = Simulator(
        PARAMS,
        initial_state=VehicleState.at_rest(START, PARAMS),
        armed=True,
        limits=SafetyLimits(400.0, 0.35),
    )
    sim.set_reference(LEG)
    blocks = [sim.advance(n) for n in (1, 7, 992, 1500, 2500)]
    assert sim.t_ns == 5_000_000_000
    assert sum(b.n_steps for b in blocks) == 5000 == whole.n_steps
    for name in (
        "t_s",
        "position_m",
        "velocity_m_s",
        "euler_rad",
        "omega_body_rad_s",
        "thrust_n",
        "rotor_speed_rad_s",
        "rotor_command_rad_s",
        "reference",
        "tracking_error_m",
    ):
        chunked = np.concatenate([getattr(b, name) for b in blocks])
        # simulate() also records the end point, which the next block would start with.
        np.testing.assert_array_equal(chunked, getattr(whole, name)[:-1], err_msg=name)
    np.testing.assert_array_equal(sim.state.as_array(), whole.final_state.as_array())
    assert max(b.max_rotor_speed_rad_s for b in blocks) <= whole.max_rotor_speed_rad_s
    assert whole.t_s[-1] == pytest.approx(5.0)


def test_block_times_are_absolute_and_strided():
    sim = Simulator(
        PARAMS,
        initial_state=VehicleState.at_rest(START, PARAMS),
        armed=True,
        rate_hz=500.0,
        t_start_s=100.0,
    )
    assert sim.dt_ns == 2_000_000 and sim.t_ns == 100_000_000_000
    block = sim.advance(100, record_stride=10)
    np.testing.assert_allclose(block.t_s, 100.0 + 0.02 * np.arange(10))
    assert sim.t_s == pytest.approx(100.2)
    assert isinstance(sim.t_ns, int)


def test_ground_contact_holds_the_vehicle_while_disarmed():
    ground = 700.0
    opts = PlantOptions(ground_altitude_m=ground, motor_time_constant_s=0.05)
    here = np.array([1.0, 2.0, ground])
    sim = Simulator(
        PARAMS, initial_state=VehicleState.at_rest(here, PARAMS, hovering=False), plant=opts
    )
    assert sim.on_ground and not sim.armed
    block = sim.advance(3000, record_stride=100)
    assert block.status is ExitStatus.COMPLETED
    np.testing.assert_array_equal(block.position_m, [here] * len(block.t_s))
    np.testing.assert_array_equal(block.velocity_m_s, 0.0)
    np.testing.assert_array_equal(block.rotor_speed_rad_s, 0.0)
    assert sim.on_ground
    # Without the ground the same vehicle falls.
    falling = Simulator(PARAMS, initial_state=VehicleState.at_rest(here, PARAMS, hovering=False))
    falling.advance(1000)
    assert falling.state.position_m[2] == pytest.approx(ground - 0.5 * 9.81, abs=1e-9)


def test_arm_take_off_climb_and_disarm_spin_down():
    ground = 0.0
    opts = PlantOptions(ground_altitude_m=ground, motor_time_constant_s=0.03)
    sim = Simulator(
        PARAMS,
        initial_state=VehicleState.at_rest([0, 0, ground], PARAMS, hovering=False),
        plant=opts,
    )
    sim.advance(500)
    sim.armed = True
    assert sim.armed and sim.state.thrust_n == pytest.approx(ARM_IDLE_THRUST_FRACTION * PARAMS.weight_n)
    # Spin up on the ground holding the ground point, then climb 5 m in 4 s.
    sim.set_reference(PiecewisePolynomial.hold([0, 0, ground], sim.t_s))
    sitting = sim.advance(1500, record_stride=50)
    # The thrust rises to the weight; through the motor lag it overshoots a little and
    # the vehicle hops by millimetres at most.
    assert sitting.thrust_n[-1] == pytest.approx(PARAMS.weight_n, rel=0.01)
    assert np.all(sitting.position_m[:, 2] >= ground)
    assert sitting.position_m[:, 2].max() < 0.01
    t0 = sim.t_s
    climb = PiecewisePolynomial.from_waypoints([[0, 0, ground], [0, 0, ground + 5]], [t0, t0 + 4.0])
    sim.set_reference(climb)
    np.testing.assert_allclose(sim.reference_at(t0 + 2.0)[0], [0, 0, ground + 2.5], atol=1e-12)
    flight = sim.advance(6000, record_stride=100)
    assert flight.status is ExitStatus.COMPLETED
    assert not sim.on_ground
    assert sim.state.position_m[2] == pytest.approx(ground + 5.0, abs=0.01)
    assert flight.max_tracking_error_m < 0.1
    # Disarm in the air: rotors spin down through the motor lag and the vehicle falls.
    sim.armed = False
    fall = sim.advance(300, record_stride=1)
    s0 = fall.rotor_speed_rad_s[0]
    decay = np.exp(-np.arange(300) * 1e-3 / 0.03)
    np.testing.assert_allclose(fall.rotor_speed_rad_s, decay[:, None] * s0[None, :], rtol=1e-6)
    assert sim.state.velocity_m_s[2] < -1.0
    assert np.all(fall.rotor_command_rad_s == 0.0)


def test_motor_lag_delays_thrust_and_drag_slows_a_coast():
    lagged = simulate(PARAMS, LEG, t_end_s=5.0, plant=PlantOptions(motor_time_constant_s=0.02))
    ideal = simulate(PARAMS, LEG, t_end_s=5.0)
    assert lagged.status is ExitStatus.COMPLETED
    assert lagged.max_tracking_error_m > 10 * ideal.max_tracking_error_m
    assert lagged.max_tracking_error_m < 0.35
    assert not np.array_equal(lagged.rotor_speed_rad_s, np.clip(lagged.rotor_command_rad_s, 0, 400))
    # A disarmed vehicle thrown sideways with drag c: v_x(t) = v0 exp(-c t / m).
    c = 0.4
    initial = VehicleState(START, [3.0, 0, 0], [0, 0, 0], [0, 0, 0], 0.0, 0.0)
    sim = Simulator(PARAMS, initial_state=initial, plant=PlantOptions(linear_drag_n_s_m=c))
    sim.advance(1000)
    assert sim.state.velocity_m_s[0] == pytest.approx(3.0 * np.exp(-c / PARAMS.mass_kg), rel=1e-9)


def test_vehicle_state_round_trip_and_validation():
    x = np.arange(14, dtype=float)
    state = VehicleState.from_array(x)
    np.testing.assert_array_equal(state.as_array(), x)
    with pytest.raises(DynamicsError):
        VehicleState.from_array(np.zeros(13))
    with pytest.raises(DynamicsError):
        VehicleState([0, 0, np.nan], [0, 0, 0], [0, 0, 0], [0, 0, 0], 1.0, 0.0)
    with pytest.raises(DynamicsError):
        PlantOptions(motor_time_constant_s=-1.0)
    sim = Simulator(PARAMS, initial_state=state)
    with pytest.raises(DynamicsError):
        sim.advance(-1)


def test_reference_at_equals_the_trajectory_in_any_query_order():
    sim = Simulator(PARAMS, initial_state=VehicleState.at_rest(START, PARAMS))
    route = PiecewisePolynomial.from_waypoints(
        [START, START + [8.0, 4.0, 2.0], START + [3.0, 9.0, 1.0]], [1.0, 5.0, 8.0])
    sim.set_reference(route)
    times = np.concatenate([np.linspace(-1.0, 10.0, 221), [1.0, 5.0, 8.0, 4.999999]])
    np.random.default_rng(3).shuffle(times)  # the piece cursor must search both ways
    for t in times:
        np.testing.assert_array_equal(sim.reference_at(t), route.evaluate(t))
    with pytest.raises(DynamicsError):
        sim.reference_at(float("nan"))


def test_reference_at_is_the_kernels_evaluation_bit_for_bit_at_knots_and_beyond_the_ends():
    from qpsfly.dynamics import kernel as kn
    from qpsfly.dynamics.simulate import _Trajectory

    knots = np.array([0.3, 3.255, 5.2, 8.31])
    route = PiecewisePolynomial.from_waypoints(
        [START, START + [8.0, 4.0, 2.0], START + [3.0, 9.0, 1.0], START + [-4.0, 2.0, 6.0]],
        knots)
    sim = Simulator(PARAMS, initial_state=VehicleState.at_rest(START, PARAMS))
    sim.set_reference(route)
    kernel_traj, out = _Trajectory(route), np.empty((5, 3))
    ns_knots = np.rint(knots * 1e9) * 1e-9
    times = np.concatenate([np.random.default_rng(4).uniform(-1.0, 10.0, 300), knots,
                            ns_knots, np.nextafter(ns_knots, -np.inf),
                            np.nextafter(ns_knots, np.inf)])
    for t in times:
        kernel_traj.cursor = kn.eval_reference(float(t), kernel_traj.breaks,
                                               kernel_traj.hcoeffs, kernel_traj.cursor, out)
        np.testing.assert_array_equal(sim.reference_at(t), out, err_msg=f"t = {t!r}")


def test_state_follows_every_advance_and_arming():
    sim = Simulator(PARAMS, initial_state=VehicleState.at_rest(START, PARAMS, hovering=False),
                    plant=PlantOptions(ground_altitude_m=START[2]))
    sim.set_reference(PiecewisePolynomial.hold(START + [0.0, 0.0, 2.0], 0.0))
    landed = sim.state
    assert sim.state is landed  # unchanged state: the same object
    sim.armed = True
    assert sim.state.thrust_n == pytest.approx(PARAMS.weight_n)
    assert landed.thrust_n == 0.0
    sim.advance(2000)
    assert sim.state.position_m[2] > START[2] + 1.0
    np.testing.assert_array_equal(landed.position_m, START)


def test_extrema_per_stride_equal_stepping_stride_by_stride():
    def make():
        sim = Simulator(PARAMS, initial_state=VehicleState.at_rest(START, PARAMS),
                        armed=True, limits=SafetyLimits(262.0, 0.35))  # below hover: violations
        sim.set_reference(LEG)
        return sim

    one_by_one = make()
    chunks = [one_by_one.advance(20, record_stride=20) for _ in range(13)]
    tail = one_by_one.advance(7, record_stride=20)
    strided = make()
    strided.extrema_per_stride = True
    block = strided.advance(13 * 20 + 7, record_stride=20)
    assert block.n_steps == 267 and strided.t_ns == one_by_one.t_ns
    np.testing.assert_array_equal(block.position_m,
                                  np.concatenate([c.position_m for c in chunks + [tail]]))
    np.testing.assert_array_equal(strided.state.as_array(), one_by_one.state.as_array())
    expected = [(c.max_rotor_speed_rad_s, c.min_rotor_speed_rad_s, c.max_tracking_error_m)
                for c in chunks + [tail]]
    np.testing.assert_array_equal(block.stride_extrema, expected)
    assert block.max_rotor_speed_rad_s == max(e[0] for e in expected)
    parts = chunks + [tail]
    assert block.min_rotor_speed_rad_s == min(e[1] for e in expected)
    assert block.max_tracking_error_m == max(e[2] for e in expected)
    for name in ("max_horizontal_speed_m_s", "max_climb_rate_m_s", "max_descent_rate_m_s",
                 "max_tilt_deg"):
        assert getattr(block, name) == max(getattr(c, name) for c in parts), name
    assert block.violations == tuple(v for c in chunks + [tail] for v in c.violations)
    assert len(block.violations) > 1
    assert one_by_one.advance(20).stride_extrema is None


def test_extrema_per_stride_are_nan_while_disarmed():
    sim = Simulator(PARAMS, initial_state=VehicleState.at_rest(START, PARAMS, hovering=False),
                    plant=PlantOptions(ground_altitude_m=START[2]))
    sim.extrema_per_stride = True
    block = sim.advance(60, record_stride=20)
    assert block.stride_extrema.shape == (3, 3) and np.isnan(block.stride_extrema).all()
    assert np.isnan(block.max_rotor_speed_rad_s) and len(block.t_s) == 3


def _wrap_deg(a):
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def test_a_new_heading_is_turned_to_at_the_slew_rate_the_short_way_round():
    from qpsfly.dynamics.simulate import YAW_SLEW_RATE_RAD_S

    sim = Simulator(PARAMS, initial_state=VehicleState.at_rest(START, PARAMS), armed=True,
                    limits=SafetyLimits(400.0, 0.35))
    sim.advance(500)
    sim.set_yaw(heading_rad=np.radians(-150.0))
    block = sim.advance(6000, record_stride=10)
    assert block.ok, block.violations
    yaw = np.degrees(block.euler_rad[:, 2])
    assert _wrap_deg(yaw[-1] + 150.0) == pytest.approx(0.0, abs=0.5)
    assert np.all(yaw <= 0.5)  # turned right (clockwise), the shorter way
    rate = np.degrees(np.abs(np.diff(block.euler_rad[:, 2]) / np.diff(block.t_s)))
    assert rate.max() <= np.degrees(YAW_SLEW_RATE_RAD_S) * 1.1  # ArduCopter's 60 deg/s
    assert rate.max() >= np.degrees(YAW_SLEW_RATE_RAD_S) * 0.8  # ...and not much slower
    assert block.max_tracking_error_m < 0.01  # yaw does not disturb the position
    with pytest.raises(DynamicsError, match="slew rate"):
        sim.set_yaw(heading_rad=0.0, slew_rate_rad_s=0.0)


def test_a_region_of_interest_is_kept_in_view_along_a_leg():
    roi = START[:2] + np.array([15.0, 15.0])  # passed 15 m abeam
    sim = Simulator(PARAMS, initial_state=VehicleState.at_rest(START, PARAMS), armed=True,
                    limits=SafetyLimits(400.0, 0.35))
    sim.set_yaw(roi_m=roi)
    sim.advance(3000)  # turned toward it while hovering
    sim.set_reference(PiecewisePolynomial.from_waypoints(
        [START, START + [30.0, 0.0, 0.0]], [sim.t_s, sim.t_s + 8.0]))
    block = sim.advance(9000, record_stride=50)
    assert block.ok, block.violations
    bearing = np.degrees(np.arctan2(roi[1] - block.position_m[:, 1],
                                    roi[0] - block.position_m[:, 0]))
    error = _wrap_deg(np.degrees(block.euler_rad[:, 2]) - bearing)
    assert np.abs(error).max() < 2.0
    assert np.ptp(bearing) > 85.0  # from 45 to 135 deg over the leg


@pytest.mark.parametrize("case", ["at rest", "spinning down in the wind", "dropped"])
def test_a_disarmed_vehicle_on_the_ground_steps_alike_in_one_call_and_step_by_step(case):
    # one call may skip the steps of a disarmed vehicle resting at a fixed point (the
    # kernel's shortcut); stepping one step per call never can: both must agree to the bit
    def make():
        plant = PlantOptions(motor_time_constant_s=0.03, linear_drag_n_s_m=0.3,
                             wind_m_s=(3.0, -2.0, 0.5)) if case != "at rest" else None
        start = START + ([0.0, 0.0, 1.5] if case == "dropped" else 0.0)
        sim = Simulator(PARAMS, plant=plant, initial_state=VehicleState.at_rest(
            start, PARAMS, hovering=case != "at rest"))
        sim.set_ground_altitude(float(START[2]))
        return sim

    # 30 s: the rotors, spun down by the motor lag, stop changing after about 22 s
    n_steps, stride = 30_000, 20
    whole, stepped = make(), make()
    block = whole.advance(n_steps, record_stride=stride)
    singles = [stepped.advance(1, record_stride=stride) for _ in range(n_steps)]
    assert block.n_steps == sum(r.n_steps for r in singles) == n_steps
    assert whole.t_ns == stepped.t_ns
    assert np.array_equal(whole.snapshot()[0], stepped.snapshot()[0])  # every state bit
    every_step = {name: np.concatenate([getattr(r, name) for r in singles])
                  for name in ("t_s", "position_m", "velocity_m_s", "euler_rad",
                               "rotor_speed_rad_s", "thrust_n", "reference")}
    sampled = slice(0, n_steps, stride)
    for name, values in every_step.items():
        np.testing.assert_array_equal(getattr(block, name), values[sampled], err_msg=name)
    # the rotors stopped (down to a subnormal speed the lag no longer changes): the state
    # reached a fixed point, where the shortcut skips
    assert whole.rotor_speed_rad_s.max() < 1e-300 and whole.on_ground
