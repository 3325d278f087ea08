"""3-2-1 Euler kinematics and the feedback-linearising coordinates (pure numpy reference).

These functions are the readable statement of the maths in the paper's "Kinematics" and
"Control" sections (with the drift-term correction of DESIGN.md). The numba kernel in
:mod:`qpsfly.dynamics.kernel` repeats them in scalar form; the tests cross-check the two.

State conventions
-----------------
x (14,) = [r (3), r' (3), (phi, theta, psi), (phi', theta', psi'), p, p'] -- the paper's x.
z (14,) = [r, r', r'', r''', psi, psi'].
Vectors are inertial (world, ENU) unless named ``*_body``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qpsfly.dynamics.params import QPSParams
from qpsfly.errors import DynamicsError

__all__ = [
    "Bases",
    "angular_velocity",
    "angular_velocity_body",
    "bases",
    "decoupling_matrix",
    "drift_term",
    "euler_rate_matrix",
    "rotation_matrix",
    "state_to_z",
    "velocity_product_term",
    "z_to_state",
]

E3 = np.array([0.0, 0.0, 1.0])


def rotation_matrix(euler_rad) -> np.ndarray:
    """The paper's S(phi, theta, psi): world -> body, rows are b1, b2, b3 in world axes.

    Parameters
    ----------
    euler_rad : array_like, shape (3,)
        (phi, theta, psi), radians.

    Returns
    -------
    ndarray, shape (3, 3)
    """
    phi, theta, psi = (float(a) for a in euler_rad)
    cf, sf = np.cos(phi), np.sin(phi)
    ct, st = np.cos(theta), np.sin(theta)
    cp, sp = np.cos(psi), np.sin(psi)
    return np.array(
        [
            [ct * cp, ct * sp, -st],
            [sf * st * cp - cf * sp, sf * st * sp + cf * cp, sf * ct],
            [cf * st * cp + sf * sp, cf * st * sp - sf * cp, cf * ct],
        ]
    )


@dataclass(frozen=True)
class Bases:
    """Unit vectors of the body frame and the intermediate frames, world axes, each (3,)."""

    b1: np.ndarray
    b2: np.ndarray
    b3: np.ndarray
    c3: np.ndarray
    d2: np.ndarray


def bases(euler_rad) -> Bases:
    """b_h = S(phi, theta, psi)^T e_h, c3 = S(0, 0, psi)^T e3 (= e3), d2 = S(0, theta, psi)^T e2."""
    s = rotation_matrix(euler_rad)
    d2 = rotation_matrix((0.0, euler_rad[1], euler_rad[2]))[1]
    c3 = rotation_matrix((0.0, 0.0, euler_rad[2]))[2]
    return Bases(b1=s[0], b2=s[1], b3=s[2], c3=c3, d2=d2)


def angular_velocity(euler_rad, euler_rate_rad_s) -> np.ndarray:
    """omega = psi' c3 + theta' d2 + phi' b1, world axes, rad/s, shape (3,)."""
    e = bases(euler_rad)
    dphi, dtheta, dpsi = euler_rate_rad_s
    return dpsi * e.c3 + dtheta * e.d2 + dphi * e.b1


def angular_velocity_body(euler_rad, euler_rate_rad_s) -> np.ndarray:
    """omega in body axes, S omega = W(phi, theta) eta', shape (3,)."""
    return euler_rate_matrix(euler_rad) @ np.asarray(euler_rate_rad_s, dtype=float)


def euler_rate_matrix(euler_rad) -> np.ndarray:
    """W with omega_body = W eta' (columns S b1 = e1, S d2, S c3), shape (3, 3)."""
    phi, theta = float(euler_rad[0]), float(euler_rad[1])
    cf, sf, ct, st = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta)
    return np.array([[1.0, 0.0, -st], [0.0, cf, sf * ct], [0.0, -sf, cf * ct]])


def velocity_product_term(euler_rad, euler_rate_rad_s) -> np.ndarray:
    """N_omega = theta' psi' c3 x d2 + phi' (psi' c3 + theta' d2) x b1, world axes, (3,).

    omega' = phi'' b1 + theta'' d2 + psi'' c3 + N_omega (the paper's printed "N").
    """
    e = bases(euler_rad)
    dphi, dtheta, dpsi = euler_rate_rad_s
    return dtheta * dpsi * np.cross(e.c3, e.d2) + dphi * np.cross(dpsi * e.c3 + dtheta * e.d2, e.b1)


def _split(x) -> tuple[np.ndarray, ...]:
    x = np.asarray(x, dtype=float).reshape(-1)
    if x.shape != (14,):
        raise DynamicsError(f"state x must have 14 components, got {x.size}")
    return x[0:3], x[3:6], x[6:9], x[9:12], float(x[12]), float(x[13])


def state_to_z(x, params: QPSParams) -> np.ndarray:
    """z(x): [r, r', r'', r''', psi, psi'] from the 14-state x, shape (14,).

    r'' = p b3 / m - g e3 and r''' = (p' b3 + p omega x b3) / m.
    """
    r, v, euler, rates, p, dp = _split(x)
    m, g = params.mass_kg, params.gravity_m_s2
    e = bases(euler)
    omega = angular_velocity(euler, rates)
    acc = p * e.b3 / m - g * E3
    jerk = (dp * e.b3 + p * np.cross(omega, e.b3)) / m
    return np.concatenate([r, v, acc, jerk, [euler[2], rates[2]]])


def z_to_state(z, params: QPSParams) -> np.ndarray:
    """The inverse map x(z) of the paper's Proposition 1, shape (14,).

    p = m |r'' + g e3|, b3 = (r'' + g e3) / |.|, (phi, theta) from b3 rotated by -psi, and
    (p', phi', theta') from the jerk through the 3x3 block of M. Valid for p > 0,
    |phi| < 90 deg, |theta| < 90 deg.
    """
    z = np.asarray(z, dtype=float).reshape(-1)
    if z.shape != (14,):
        raise DynamicsError(f"flat state z must have 14 components, got {z.size}")
    m, g = params.mass_kg, params.gravity_m_s2
    r, v, acc, jerk, psi, dpsi = z[0:3], z[3:6], z[6:9], z[9:12], z[12], z[13]
    force = m * (acc + g * E3)
    p = float(np.linalg.norm(force))
    if p <= 0.0:
        raise DynamicsError("z -> x needs a non-zero thrust (r'' != -g e3)")
    b3 = force / p
    cp, sp = np.cos(psi), np.sin(psi)
    # Rz(-psi) b3 = (cos phi sin theta, -sin phi, cos phi cos theta).
    bx = cp * b3[0] + sp * b3[1]
    by = -sp * b3[0] + cp * b3[1]
    phi = float(np.arctan2(-by, np.hypot(bx, b3[2])))
    theta = float(np.arctan2(bx, b3[2]))
    euler = np.array([phi, theta, psi])
    e = bases(euler)
    block = np.column_stack([e.b3 / m, -p / m * e.b2, p / m * np.cross(e.d2, e.b3)])
    rhs = jerk - p / m * dpsi * np.cross(e.c3, e.b3)
    dp, dphi, dtheta = np.linalg.solve(block, rhs)
    return np.concatenate([r, v, euler, [dphi, dtheta, dpsi], [p, dp]])


def decoupling_matrix(x, params: QPSParams) -> np.ndarray:
    """M (4, 4) of v = M u + N, u = (p'', phi'', theta'', psi'').

    Columns of the snap rows: b3/m, -p b2/m, p d2 x b3 / m, p c3 x b3 / m; yaw row (0, 0, 0, 1).
    """
    _, _, euler, _, p, _ = _split(x)
    m = params.mass_kg
    e = bases(euler)
    out = np.zeros((4, 4))
    out[:3, 0] = e.b3 / m
    out[:3, 1] = -p / m * e.b2
    out[:3, 2] = p / m * np.cross(e.d2, e.b3)
    out[:3, 3] = p / m * np.cross(e.c3, e.b3)
    out[3, 3] = 1.0
    return out


def drift_term(x, params: QPSParams) -> np.ndarray:
    """N (4,) of v = M u + N: the corrected snap drift and 0 for yaw.

    m snap = p'' b3 + 2 p' omega x b3 + p (omega' x b3) + p omega x (omega x b3), with
    omega' = phi'' b1 + theta'' d2 + psi'' c3 + N_omega, so
    N_snap = (2 p' omega x b3 + p N_omega x b3 + p omega x (omega x b3)) / m.
    """
    _, _, euler, rates, p, dp = _split(x)
    m = params.mass_kg
    e = bases(euler)
    omega = angular_velocity(euler, rates)
    n_omega = velocity_product_term(euler, rates)
    w_b3 = np.cross(omega, e.b3)
    snap = (2.0 * dp * w_b3 + p * np.cross(n_omega, e.b3) + p * np.cross(omega, w_b3)) / m
    return np.concatenate([snap, [0.0]])
