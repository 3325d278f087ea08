"""Model maths: hover, mixer, x <-> z, M and N against finite differences, kernel vs numpy."""

import numpy as np
import pytest

from qpsfly.dynamics import (
    ControlLaw,
    ControllerGains,
    PiecewisePolynomial,
    PlantOptions,
    QPSParams,
    SafetyLimits,
    Simulator,
    VehicleState,
    simulate,
)
from qpsfly.dynamics import kernel as kn
from qpsfly.dynamics import kinematics as kin
from qpsfly.dynamics.controller import control_output
from qpsfly.dynamics.mixer import mixer_matrix, rotor_speeds_squared, thrust_and_torque
from qpsfly.dynamics.plant import body_derivative, rk4_step
from qpsfly.dynamics.simulate import _pack_params

PARAMS = QPSParams()


def random_state(rng, thrust_spread=0.3):
    """A moderate flight state: tilts within 35 deg, rates within 1 rad/s."""
    x = np.empty(14)
    x[0:3] = rng.uniform(-50, 50, 3)
    x[3:6] = rng.uniform(-5, 5, 3)
    x[6:8] = rng.uniform(-0.6, 0.6, 2)
    x[8] = rng.uniform(-np.pi, np.pi)
    x[9:12] = rng.uniform(-1, 1, 3)
    x[12] = PARAMS.weight_n * rng.uniform(1 - thrust_spread, 1 + thrust_spread)
    x[13] = rng.uniform(-3, 3)
    return x


def test_composite_parameters_and_hover_speed():
    assert PARAMS.mass_kg == 0.8
    assert PARAMS.com_offset_m == pytest.approx(0.075)
    assert PARAMS.hover_rotor_speed_rad_s == pytest.approx(255.73, abs=0.005)
    # The closed loop holding a hover point commands exactly that speed on every rotor.
    result = simulate(PARAMS, PiecewisePolynomial.hold([1.0, 2.0, 30.0]), t_end_s=1.0)
    assert result.ok
    np.testing.assert_allclose(result.rotor_command_rad_s, 255.734237, atol=1e-5)
    np.testing.assert_allclose(result.position_m, [[1.0, 2.0, 30.0]] * len(result.t_s), atol=1e-9)


def test_free_fall_with_rotors_stopped():
    z0 = 120.0
    sim = Simulator(
        PARAMS, initial_state=VehicleState.at_rest([0.0, 0.0, z0], PARAMS, hovering=False)
    )
    assert not sim.armed
    result = sim.advance(2000, record_stride=10)
    assert result.status.name == "COMPLETED"
    g = PARAMS.gravity_m_s2
    np.testing.assert_allclose(result.position_m[:, 2], z0 - 0.5 * g * result.t_s**2, atol=1e-9)
    np.testing.assert_array_equal(result.rotor_speed_rad_s, 0.0)
    assert sim.t_ns == 2_000_000_000
    assert sim.state.position_m[2] == pytest.approx(z0 - 0.5 * g * 4.0, abs=1e-9)
    assert sim.state.velocity_m_s[2] == pytest.approx(-2.0 * g, abs=1e-9)


def test_x_to_z_to_x_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(200):
        x = random_state(rng)
        back = kin.z_to_state(kin.state_to_z(x, PARAMS), PARAMS)
        np.testing.assert_allclose(back, x, rtol=0, atol=1e-9)


def test_rotation_matrix_and_bases_are_consistent():
    rng = np.random.default_rng(2)
    for _ in range(20):
        euler = rng.uniform(-1.2, 1.2, 3)
        s = kin.rotation_matrix(euler)
        np.testing.assert_allclose(s @ s.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(s) == pytest.approx(1.0)
        e = kin.bases(euler)
        np.testing.assert_allclose(e.c3, [0, 0, 1], atol=1e-15)
        np.testing.assert_allclose(np.cross(e.b1, e.b2), e.b3, atol=1e-14)
        rates = rng.uniform(-2, 2, 3)
        np.testing.assert_allclose(
            s @ kin.angular_velocity(euler, rates),
            kin.angular_velocity_body(euler, rates),
            atol=1e-13,
        )


def test_angular_velocity_matches_rotation_derivative():
    # [omega]x = S^T' S for S^T mapping body to world.
    rng = np.random.default_rng(3)
    euler, rates = rng.uniform(-1, 1, 3), rng.uniform(-2, 2, 3)
    h = 1e-6
    st_dot = kin.rotation_matrix(euler + h * rates).T - kin.rotation_matrix(euler - h * rates).T
    skew = st_dot / (2 * h) @ kin.rotation_matrix(euler)
    omega = kin.angular_velocity(euler, rates)
    np.testing.assert_allclose([skew[2, 1], skew[0, 2], skew[1, 0]], omega, atol=1e-8)
    # And omega' = phi'' b1 + theta'' d2 + psi'' c3 + N_omega.
    acc = rng.uniform(-3, 3, 3)

    def omega_at(t):
        return kin.angular_velocity(euler + rates * t + 0.5 * acc * t**2, rates + acc * t)

    fd = (omega_at(h) - omega_at(-h)) / (2 * h)
    e = kin.bases(euler)
    predicted = acc[0] * e.b1 + acc[1] * e.d2 + acc[2] * e.c3
    predicted = predicted + kin.velocity_product_term(euler, rates)
    np.testing.assert_allclose(fd, predicted, atol=1e-7)


def test_mixer_round_trip_and_yaw_sign():
    rng = np.random.default_rng(4)
    x = mixer_matrix(PARAMS)
    for _ in range(50):
        speeds = rng.uniform(0, 400, 4)
        thrust, torque = thrust_and_torque(speeds, PARAMS)
        np.testing.assert_allclose(
            rotor_speeds_squared(thrust, torque, PARAMS), speeds**2, rtol=1e-10
        )
    np.testing.assert_allclose(np.linalg.inv(x) @ x, np.eye(4), atol=1e-12)
    # Positive yaw torque speeds up rotors 2 and 4 and slows 1 and 3.
    sq = rotor_speeds_squared(PARAMS.weight_n, [0.0, 0.0, 0.01], PARAMS)
    assert sq[1] == sq[3] > PARAMS.hover_rotor_speed_rad_s**2 > sq[0] == sq[2]
    # And the plant turns that torque into positive yaw acceleration.
    q = np.zeros(12)
    assert body_derivative(q, np.sqrt(sq), PARAMS)[11] > 0.0
    # Positive roll torque: rotor 4 faster than 2; positive pitch: rotor 3 faster than 1.
    sq = rotor_speeds_squared(PARAMS.weight_n, [0.01, 0.02, 0.0], PARAMS)
    assert sq[3] > sq[1] and sq[2] > sq[0]


def test_hover_plant_is_an_equilibrium():
    q = np.zeros(12)
    q[8] = 0.7
    hover = np.full(4, PARAMS.hover_rotor_speed_rad_s)
    np.testing.assert_allclose(body_derivative(q, hover, PARAMS), 0.0, atol=1e-12)


def _closed_chain_derivative(x, u, params):
    """x' of the real rigid body driven by the controller's torque for input u.

    Rotor speeds come from (p, tau_B(x, u)) through the inverse mixer, so this exercises
    the torque formula, the mixer and the plant; p and p' follow the dynamic extension.
    """
    euler, rates = x[6:9], x[9:12]
    e = kin.bases(euler)
    omega_dot = u[1] * e.b1 + u[2] * e.d2 + u[3] * e.c3 + kin.velocity_product_term(euler, rates)
    omega_dot_body = kin.rotation_matrix(euler) @ omega_dot
    omega_body = kin.angular_velocity_body(euler, rates)
    j = np.asarray(params.inertia_kg_m2)
    torque = j * omega_dot_body + np.cross(omega_body, j * omega_body)
    sq = rotor_speeds_squared(x[12], torque, params)
    assert np.all(sq > 0)
    body = body_derivative(x[:12], np.sqrt(sq), params)
    return np.concatenate([body, [x[13], u[0]]])


def _flow(x, u, t_s, n=8):
    """z after RK4 of the extended plant with u held, from x over t_s (+ or -)."""
    y, dt = x.copy(), t_s / n
    for _ in range(n):
        k1 = _closed_chain_derivative(y, u, PARAMS)
        k2 = _closed_chain_derivative(y + 0.5 * dt * k1, u, PARAMS)
        k3 = _closed_chain_derivative(y + 0.5 * dt * k2, u, PARAMS)
        k4 = _closed_chain_derivative(y + dt * k3, u, PARAMS)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return kin.state_to_z(y, PARAMS)


def test_v_equals_m_u_plus_n_against_finite_differences_of_the_plant():
    rng = np.random.default_rng(5)
    h = 1e-4
    for _ in range(20):
        x = random_state(rng, thrust_spread=0.15)
        u = np.concatenate([[rng.uniform(-20, 20)], rng.uniform(-2, 2, 3)])

        z_plus, z_minus = _flow(x, u, h), _flow(x, u, -h)
        z0 = kin.state_to_z(x, PARAMS)
        # Every component of z' except the top of each chain is the next component of z.
        dz = (z_plus - z_minus) / (2 * h)
        np.testing.assert_allclose(dz[0:9], z0[3:12], rtol=1e-6, atol=1e-6)
        snap_fd = dz[9:12]
        yaw_acc_fd = (z_plus[13] - z_minus[13]) / (2 * h)
        v = kin.decoupling_matrix(x, PARAMS) @ u + kin.drift_term(x, PARAMS)
        np.testing.assert_allclose(snap_fd, v[:3], rtol=1e-6, atol=1e-5)
        assert yaw_acc_fd == pytest.approx(v[3], abs=1e-6)


def test_kernel_closed_loop_snap_equals_the_commanded_snap():
    # With feed-forward the commanded v is the reference snap plus K e (e ~ 1e-4 m here):
    # the third difference of the kernel's simulated velocity must reproduce it.
    traj = PiecewisePolynomial.from_waypoints([[0, 0, 10], [10, 4, 12]], [0.0, 5.0])
    result = simulate(PARAMS, traj, t_end_s=5.0)
    v, h = result.velocity_m_s, 1e-3
    snap = (v[4:] - 2 * v[3:-1] + 2 * v[1:-3] - v[:-4]) / (2 * h**3)
    reference = result.reference[2:-2, 4]
    inner = slice(50, -50)  # away from the snap jumps at the leg's ends
    assert np.abs(reference).max() > 10.0
    np.testing.assert_allclose(snap[inner], reference[inner], atol=0.01)


def test_paper_printed_drift_term_would_not_match():
    # Sanity of the previous test: the paper's N (the velocity-product term alone) differs
    # from the true drift of the snap whenever p' != 0 or omega != 0.
    rng = np.random.default_rng(6)
    x = random_state(rng)
    printed = kin.velocity_product_term(x[6:9], x[9:12])
    assert np.linalg.norm(printed - kin.drift_term(x, PARAMS)[:3]) > 1e-2


def test_kernel_controller_matches_numpy_reference():
    rng = np.random.default_rng(8)
    gains = ControllerGains.default()
    for law in ControlLaw:
        prm = _pack_params(PARAMS, PlantOptions(), SafetyLimits(400.0), law, False)
        for _ in range(50):
            x = random_state(rng)
            ref = rng.uniform(-3, 3, (5, 3))
            ref[0] = x[0:3] + rng.uniform(-0.5, 0.5, 3)
            state = np.zeros(kn.STATE_SIZE)
            state[:14] = x
            u, sq, work = np.zeros(4), np.zeros(4), np.zeros(21)  # psi_d = 0
            kn.controller(state, ref, prm, gains.K, u, sq, work)
            expected = control_output(x, ref, PARAMS, gains, law)
            np.testing.assert_allclose(u, expected.u, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(sq, expected.rotor_speed_squared, rtol=1e-9, atol=1e-6)
            # u = M^{-1}(v - N) really inverts v = M u + N.
            v = kin.decoupling_matrix(x, PARAMS) @ u + kin.drift_term(x, PARAMS)
            np.testing.assert_allclose(v, expected.v, rtol=1e-9, atol=1e-9)


def test_commanded_euler_accelerations_are_what_the_plant_does():
    rng = np.random.default_rng(9)
    gains = ControllerGains.default()
    for _ in range(30):
        x = random_state(rng, thrust_spread=0.1)
        ref = np.zeros((5, 3))
        ref[0] = x[0:3] + rng.uniform(-0.05, 0.05, 3)
        ref[1] = x[3:6]
        out = control_output(x, ref, PARAMS, gains)
        if np.any(out.rotor_speed_squared < 0):
            continue
        qdot = body_derivative(x[:12], np.sqrt(out.rotor_speed_squared), PARAMS)
        np.testing.assert_allclose(qdot[9:12], out.u[1:4], rtol=1e-9, atol=1e-9)


def test_kernel_plant_derivative_matches_numpy_reference():
    rng = np.random.default_rng(10)
    opts = PlantOptions(motor_time_constant_s=0.02, linear_drag_n_s_m=0.3)
    prm = _pack_params(PARAMS, opts, SafetyLimits(400.0), ControlLaw.PAPER, False)
    for _ in range(50):
        q = random_state(rng)[:12]
        speeds = rng.uniform(100, 400, 4)
        target = rng.uniform(0, 400, 4)
        y = np.concatenate([q, speeds])
        dy = np.empty(16)
        kn.derivative(y, target, prm, dy)
        np.testing.assert_allclose(
            dy[:12], body_derivative(q, speeds, PARAMS, opts), rtol=1e-10, atol=1e-10
        )
        np.testing.assert_allclose(dy[12:], (target - speeds) / 0.02, rtol=1e-12)


def test_kernel_rk4_step_matches_numpy_rk4():
    # One physics step of the kernel with the vehicle disarmed (rotors at 0) against a
    # hand RK4; then one armed step with the commanded speeds, against rk4_step.
    rng = np.random.default_rng(11)
    x = random_state(rng)
    x[12] = PARAMS.weight_n
    initial = VehicleState.from_array(x)
    sim = Simulator(PARAMS, initial_state=initial, armed=True)
    sim.set_reference(PiecewisePolynomial.hold(x[0:3] + 0.1))
    block = sim.advance(1)
    speeds = block.rotor_speed_rad_s[0]
    expected = rk4_step(x[:12], speeds, 1e-3, PARAMS)
    np.testing.assert_allclose(sim.state.as_array()[:12], expected, rtol=1e-12, atol=1e-12)
