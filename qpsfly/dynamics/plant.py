"""The QPS rigid-body plant (paper "Dynamics"): options and a pure-numpy reference.

Body state q (12,) = [r, r', (phi, theta, psi), (phi', theta', psi')]; input: the four
applied rotor speeds. m r'' = b sum(s_i^2) b3 - m g e3 - (c1 + c2 |v_a|) v_a with
v_a = r' - w the air-relative velocity (w the wind, c1 linear and c2 quadratic drag);
J omega'_B = -omega_B x J omega_B + tau_B in body axes (J diagonal there), and the Euler
accelerations follow from omega_B = W(phi, theta) eta':
eta'' = W^{-1} (omega'_B - W' eta'). The numba kernel integrates the same equations with
fixed-step RK4; :func:`rk4_step` here is the readable reference the tests compare with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from qpsfly.dynamics.kinematics import E3, euler_rate_matrix, rotation_matrix
from qpsfly.dynamics.mixer import thrust_and_torque
from qpsfly.dynamics.params import QPSParams
from qpsfly.errors import DynamicsError

__all__ = [
    "ESTIMATED_LINEAR_DRAG_N_S_M",
    "ESTIMATED_QUADRATIC_DRAG_N_S2_M2",
    "PlantOptions",
    "body_derivative",
    "drag_force",
    "rk4_step",
]

#: Quadratic (pressure) drag of the paper's vehicle, c2 = C_d rho A / 2, N s^2/m^2. An
#: estimate, not a measurement: a bluff body (C_d = 1.0, between a cube's 1.05 and a
#: sphere's 0.5, below a flat plate's 1.17) of frontal area A = 0.03 m^2 (a 0.8 kg
#: quadcopter with its payload hanging below: a ~0.15 x 0.1 m body with arms and motors,
#: a ~0.1 x 0.1 m payload) in sea-level air (rho = 1.225 kg/m^3; Tucson's ~1.13 at 750 m
#: would give 8 % less): 1.0 * 1.225 * 0.03 / 2 = 0.018.
ESTIMATED_QUADRATIC_DRAG_N_S2_M2 = 0.018
#: Linear (rotor, "blade-flapping / induced") drag of the same vehicle, c1, N s/m. Rotor
#: drag is close to linear in the airspeed and proportional to the thrust; multicopters of
#: this size are typically identified at 0.05-0.2 N s/m per kg at hover (e.g. Faessler,
#: Franchi and Scaramuzza, "Differential flatness of quadrotor dynamics subject to rotor
#: drag", RA-L 2018, for a ~1 kg quadrotor). 0.1 /s x 0.8 kg = 0.08 N s/m. With both terms
#: the vehicle needs 5.2 N, a 34 deg tilt, to cruise at 15 m/s in still air.
ESTIMATED_LINEAR_DRAG_N_S_M = 0.08


@dataclass(frozen=True)
class PlantOptions:
    """Optional plant effects; all off by default (= the paper's model).

    Attributes
    ----------
    motor_time_constant_s : float
        First-order lag of each rotor speed towards its (clipped) command; 0 = none.
    linear_drag_n_s_m : float
        c1 of the translational drag force -(c1 + c2 |v_a|) v_a, v_a = r' - w (N s/m);
        0 = none.
    quadratic_drag_n_s2_m2 : float
        c2 of the same force (N s^2/m^2); 0 = none.
    wind_m_s : tuple of 3 floats
        w: velocity of the air, ENU m/s (the direction it blows *towards*); it acts only
        through the drag. The SITL varies it in time (:mod:`qpsfly.dynamics.wind`).
    ground_altitude_m : float or None
        World z of a flat ground. While z <= ground and the vertical thrust is below the
        weight the body rests there (zero velocity, level, zero rates); None = no ground.
    """

    motor_time_constant_s: float = 0.0
    linear_drag_n_s_m: float = 0.0
    ground_altitude_m: float | None = None
    wind_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quadratic_drag_n_s2_m2: float = 0.0

    def __post_init__(self) -> None:
        wind = tuple(float(w) for w in np.ravel(self.wind_m_s))
        if len(wind) != 3 or not all(math.isfinite(w) for w in wind):
            raise DynamicsError(f"plant option wind_m_s must be 3 finite numbers, got "
                                f"{self.wind_m_s!r}")
        object.__setattr__(self, "wind_m_s", wind)
        for name in ("motor_time_constant_s", "linear_drag_n_s_m", "quadratic_drag_n_s2_m2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise DynamicsError(f"plant option {name} must be finite and >= 0, got {value!r}")
        if self.ground_altitude_m is not None and not math.isfinite(self.ground_altitude_m):
            raise DynamicsError("plant option ground_altitude_m must be finite or None")


def drag_force(air_velocity_m_s, options: PlantOptions) -> np.ndarray:
    """The body drag -(c1 + c2 |v_a|) v_a, N (3,), for the air-relative velocity v_a (3,)."""
    va = np.asarray(air_velocity_m_s, dtype=float)
    return -(options.linear_drag_n_s_m
             + options.quadratic_drag_n_s2_m2 * float(np.linalg.norm(va))) * va


def body_derivative(
    body_state, rotor_speed_rad_s, params: QPSParams, options: PlantOptions | None = None
) -> np.ndarray:
    """q' (12,) of the rigid body for applied rotor speeds (4,) (no clipping here)."""
    options = options or PlantOptions()
    q = np.asarray(body_state, dtype=float)
    euler, rates = q[6:9], q[9:12]
    thrust, torque = thrust_and_torque(rotor_speed_rad_s, params)
    m = params.mass_kg
    b3 = rotation_matrix(euler)[2]
    air_velocity = q[3:6] - np.asarray(options.wind_m_s)
    acc = thrust * b3 / m - params.gravity_m_s2 * E3 + drag_force(air_velocity, options) / m
    j = np.asarray(params.inertia_kg_m2, dtype=float)
    w = euler_rate_matrix(euler)
    omega_body = w @ rates
    omega_dot_body = (torque - np.cross(omega_body, j * omega_body)) / j
    phi, theta = euler[0], euler[1]
    dphi, dtheta = rates[0], rates[1]
    cf, sf, ct, st = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta)
    w_dot = np.array(
        [
            [0.0, 0.0, -ct * dtheta],
            [0.0, -sf * dphi, cf * ct * dphi - sf * st * dtheta],
            [0.0, -cf * dphi, -sf * ct * dphi - cf * st * dtheta],
        ]
    )
    euler_acc = np.linalg.solve(w, omega_dot_body - w_dot @ rates)
    return np.concatenate([q[3:6], acc, rates, euler_acc])


def rk4_step(
    body_state,
    rotor_speed_rad_s,
    dt_s: float,
    params: QPSParams,
    options: PlantOptions | None = None,
) -> np.ndarray:
    """One classical RK4 step of the body with rotor speeds held constant (no lag)."""
    q = np.asarray(body_state, dtype=float)
    k1 = body_derivative(q, rotor_speed_rad_s, params, options)
    k2 = body_derivative(q + 0.5 * dt_s * k1, rotor_speed_rad_s, params, options)
    k3 = body_derivative(q + 0.5 * dt_s * k2, rotor_speed_rad_s, params, options)
    k4 = body_derivative(q + dt_s * k3, rotor_speed_rad_s, params, options)
    return q + dt_s / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
