"""The paper's rotor mixer: squared rotor speeds <-> (thrust, body torques).

    [p, tau_phi, tau_theta, tau_psi]^T = X [s1^2, s2^2, s3^2, s4^2]^T,
    X = [[b, b, b, b], [0, -b l, 0, b l], [-b l, 0, b l, 0], [-k, k, -k, k]]

Rotors 2 and 4 produce positive yaw torque, rotors 1 and 3 negative (DESIGN.md, rotor
order and signs). The closed-form inverse below is what the kernel uses.
"""

from __future__ import annotations

import numpy as np

from qpsfly.dynamics.params import QPSParams

__all__ = [
    "mixer_matrix",
    "rotor_speeds_squared",
    "signed_rotor_speeds",
    "thrust_and_torque",
]


def mixer_matrix(params: QPSParams) -> np.ndarray:
    """X (4, 4) mapping squared rotor speeds (rad^2/s^2) to (p [N], tau_B [N m])."""
    b, k, bl = (
        params.thrust_coeff_n_s2,
        params.drag_coeff_n_m_s2,
        (params.thrust_coeff_n_s2 * params.arm_length_m),
    )
    return np.array([[b, b, b, b], [0.0, -bl, 0.0, bl], [-bl, 0.0, bl, 0.0], [-k, k, -k, k]])


def thrust_and_torque(rotor_speed_rad_s, params: QPSParams) -> tuple[float, np.ndarray]:
    """(p, tau_B) from rotor speeds (4,): thrust in N along b3, body torque (3,) in N m."""
    s = np.asarray(rotor_speed_rad_s, dtype=float)
    out = mixer_matrix(params) @ (s * s)
    return float(out[0]), out[1:]


def rotor_speeds_squared(thrust_n: float, torque_body_n_m, params: QPSParams) -> np.ndarray:
    """s_i^2 (4,) = X^{-1} (p, tau_B), closed form; entries may be negative (infeasible)."""
    b, k, bl = (
        params.thrust_coeff_n_s2,
        params.drag_coeff_n_m_s2,
        (params.thrust_coeff_n_s2 * params.arm_length_m),
    )
    t_phi, t_theta, t_psi = (float(v) for v in torque_body_n_m)
    base = thrust_n / (4.0 * b)
    yaw = t_psi / (4.0 * k)
    return np.array(
        [
            base - t_theta / (2.0 * bl) - yaw,
            base - t_phi / (2.0 * bl) + yaw,
            base + t_theta / (2.0 * bl) - yaw,
            base + t_phi / (2.0 * bl) + yaw,
        ]
    )


def signed_rotor_speeds(speed_squared) -> np.ndarray:
    """sign(s^2) sqrt|s^2|: the commanded speed, negative where s^2 < 0 (a violation)."""
    q = np.asarray(speed_squared, dtype=float)
    return np.sign(q) * np.sqrt(np.abs(q))
