"""The input-state feedback-linearising controller (paper "Control"), gains and laws.

Dynamic extension: the thrust p and its rate p' are controller states integrated from
u1 = p''. In the flat coordinates z = [r, r', r'', r''', psi, psi'] the closed loop is the
linear chain z' = A z + B v, v = M u + N (M, N in :mod:`qpsfly.dynamics.kinematics`).

Two outer laws (:class:`ControlLaw`):

* PAPER: ``v = K (z_d - z)``. No snap feed-forward, so the tracking error is driven by the
  reference snap: quasi-statically e ~ snap_ref / k0 per axis (840 d / T^4 / k0 at a sigma_3
  leg's ends).
* SNAP_FEEDFORWARD: ``v = [p''''; psi_d''] + K (z_d - z)``; exact tracking in the model.

Default gains (:meth:`ControllerGains.default`): each translational axis is a 4th-order
chain with poles at -3, -4, -5, -6 rad/s (k0 = 360 s^-4, k1 = 342, k2 = 119, k3 = 18), yaw a
2nd-order chain with poles at -4, -5 rad/s. Why these: with SNAP_FEEDFORWARD the 10 m / 5 s
sigma_3 leg is tracked to well under 1 cm (6e-5 m; the error only comes from the 1 kHz
zero-order hold). With the PAPER law the error is the response of
1 / (s^4 + k3 s^3 + k2 s^2 + k1 s + k0) to the reference snap: it tends to
840 d / (T^4 k0) = 2.3 d/T^4 metres for long legs and is smaller for short ones
(0.97 d/T^4 at T = 10 s, 0.8 d/T^4 at T = 5 s), which keeps Table-3-like legs timed at the
400 rad/s rotor limit inside delta = 0.35 m (0.13 m for the 27.7 m leg, 0.002 m with
feed-forward). The fastest pole (6 rad/s) is far below the 1 kHz sample rate and slow enough
not to drive the rotors into saturation when correcting initial errors of a few decimetres
(tests/test_dynamics_control.py checks these statements).

Gains are closed-form (numpy only; scipy.signal and scipy.linalg cost half a second of
import for what is a polynomial product and a 2n x 2n eigenproblem): a chain of n
integrators under u = -k z has the characteristic polynomial s^n + k_{n-1} s^{n-1} + ... +
k_0, so pole placement is the coefficients of prod(s - p_i) (:func:`chain_gains_from_poles`);
LQR is the stable invariant subspace of the Hamiltonian (:func:`chain_gains_lqr`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from qpsfly.dynamics import kinematics
from qpsfly.dynamics.mixer import rotor_speeds_squared
from qpsfly.dynamics.params import QPSParams
from qpsfly.errors import DynamicsError

__all__ = [
    "DEFAULT_TRANSLATION_POLES",
    "DEFAULT_YAW_POLES",
    "ControlLaw",
    "ControlOutput",
    "ControllerGains",
    "chain_gains_from_poles",
    "chain_gains_lqr",
    "control_output",
    "flat_system_matrices",
]

#: Closed-loop poles of each translational 4th-order chain, rad/s.
DEFAULT_TRANSLATION_POLES = (-3.0, -4.0, -5.0, -6.0)
#: Closed-loop poles of the yaw 2nd-order chain, rad/s.
DEFAULT_YAW_POLES = (-4.0, -5.0)


class ControlLaw(str, Enum):
    """The outer linear law acting on the flat coordinates."""

    PAPER = "paper"
    SNAP_FEEDFORWARD = "snap_feedforward"


def flat_system_matrices() -> tuple[np.ndarray, np.ndarray]:
    """A (14, 14) and B (14, 4) of z' = A z + B v (paper's Control section)."""
    a = np.zeros((14, 14))
    a[0:9, 3:12] = np.eye(9)
    a[12, 13] = 1.0
    b = np.zeros((14, 4))
    b[9:12, 0:3] = np.eye(3)
    b[13, 3] = 1.0
    return a, b


def _chain(order: int) -> tuple[np.ndarray, np.ndarray]:
    a = np.eye(order, k=1)
    b = np.zeros((order, 1))
    b[-1, 0] = 1.0
    return a, b


def chain_gains_from_poles(poles) -> np.ndarray:
    """Gain k (n,) that places the poles of an n-integrator chain under u = -k z.

    Parameters
    ----------
    poles : sequence of complex, rad/s
        Closed-loop poles; complex ones in conjugate pairs. Repeated poles are allowed.

    Returns
    -------
    ndarray (n,)
        [k_0, ..., k_{n-1}] (units s^-n ... s^-1): prod(s - p_i) = s^n + k_{n-1} s^{n-1}
        + ... + k_0.

    Raises
    ------
    DynamicsError
        Non-finite poles, or complex poles without their conjugates (the gain would be
        complex).
    """
    p = np.asarray(poles, dtype=complex).ravel()
    if p.size == 0 or not np.all(np.isfinite(p)):
        raise DynamicsError(f"poles must be finite numbers, got {tuple(poles)}")
    # numpy.poly returns real coefficients exactly when the roots pair up with conjugates
    coeffs = np.poly(p)
    if np.iscomplexobj(coeffs):
        raise DynamicsError(
            f"complex poles must come in conjugate pairs, got {tuple(poles)}")
    return np.asarray(coeffs[1:][::-1], dtype=float)


def chain_gains_lqr(q, r: float) -> np.ndarray:
    """LQR gain k (n,) of an n-integrator chain: minimises the integral of z'Qz + r u^2.

    The stabilising solution X of the continuous algebraic Riccati equation is spanned by
    the eigenvectors [U1; U2] of the Hamiltonian [[A, -B B'/r], [-Q, -A']] whose
    eigenvalues have negative real part: X = U2 U1^-1 and k = B' X / r.

    Parameters
    ----------
    q : sequence of n float >= 0
        Diagonal state weights (position, velocity, ... of the chain).
    r : float > 0
        Input weight.

    Raises
    ------
    DynamicsError
        Wrong shapes, r <= 0, or no stabilising solution (e.g. q_0 = 0 leaves the chain's
        position unobserved).
    """
    qd = np.asarray(q, dtype=float).ravel()
    n = qd.size
    if n == 0 or not np.all(np.isfinite(qd)) or np.any(qd < 0) or not (r > 0):
        raise DynamicsError("LQR weights have the wrong shape, are negative or r <= 0")
    a, b = _chain(n)
    h = np.block([[a, -(b @ b.T) / float(r)], [-np.diag(qd), -a.T]])
    eig, vec = np.linalg.eig(h)
    # a Hamiltonian's spectrum is symmetric about the imaginary axis; eigenvalues on it mean
    # no stabilising solution exists
    scale = max(1.0, float(np.abs(eig).max()))
    if np.any(np.abs(eig.real) < 1e-9 * scale):
        raise DynamicsError("LQR has no stabilising solution for these weights "
                            "(a state with zero weight is not observable)")
    stable = vec[:, eig.real < 0]
    x = np.real(np.linalg.solve(stable[:n].T, stable[n:].T).T)
    return (b.T @ (0.5 * (x + x.T)) / float(r))[0]


def _assemble(k_axis: np.ndarray, k_yaw: np.ndarray) -> np.ndarray:
    """Block-structured K (4, 14) from a chain gain (4,) [pos, vel, acc, jerk] and yaw (2,)."""
    k = np.zeros((4, 14))
    for axis in range(3):
        k[axis, [axis, 3 + axis, 6 + axis, 9 + axis]] = k_axis
    k[3, 12:14] = k_yaw
    return k


@dataclass(frozen=True)
class ControllerGains:
    """The gain matrix K of v = K (z_d - z), with how it was made.

    Attributes
    ----------
    K : ndarray, shape (4, 14)
        Rows: snap x, y, z and yaw acceleration; columns: z components.
    method : str
        "poles", "lqr" or "explicit".
    translation_poles, yaw_poles : tuple of complex
        Closed-loop poles per translational chain and of the yaw chain (rad/s), as realised.
    """

    K: np.ndarray
    method: str = "explicit"
    translation_poles: tuple = field(default=())
    yaw_poles: tuple = field(default=())

    def __post_init__(self) -> None:
        k = np.array(self.K, dtype=float)
        if k.shape != (4, 14) or not np.all(np.isfinite(k)):
            raise DynamicsError(f"gain matrix K must be a finite (4, 14) array, got {k.shape}")
        eig = np.linalg.eigvals(self.closed_loop_matrix(k))
        if not np.all(eig.real < 0):
            raise DynamicsError(
                f"A - B K is not Hurwitz (max real part of its eigenvalues {eig.real.max():.3g})"
            )
        k.setflags(write=False)
        object.__setattr__(self, "K", k)

    @staticmethod
    def closed_loop_matrix(k: np.ndarray) -> np.ndarray:
        a, b = flat_system_matrices()
        return a - b @ np.asarray(k, dtype=float)

    @property
    def closed_loop_eigenvalues(self) -> np.ndarray:
        """Eigenvalues of A - B K (14,), all with negative real part."""
        return np.linalg.eigvals(self.closed_loop_matrix(self.K))

    @classmethod
    def from_poles(
        cls,
        translation_poles=DEFAULT_TRANSLATION_POLES,
        yaw_poles=DEFAULT_YAW_POLES,
    ) -> ControllerGains:
        """Pole placement per chain, closed form (:func:`chain_gains_from_poles`).

        Parameters
        ----------
        translation_poles : sequence of 4 complex, rad/s
            Poles of each translational chain (x, y and z alike); conjugate pairs for complex.
        yaw_poles : sequence of 2 complex, rad/s
        """
        tp, yp = tuple(translation_poles), tuple(yaw_poles)
        if len(tp) != 4 or len(yp) != 2:
            raise DynamicsError("need 4 translational and 2 yaw poles")
        k_axis = chain_gains_from_poles(tp)
        k_yaw = chain_gains_from_poles(yp)
        return cls(_assemble(k_axis, k_yaw), "poles", tp, yp)

    @classmethod
    def lqr(
        cls,
        q_translation=(1.0, 1.0, 1.0, 1.0),
        r_translation: float = 1.0,
        q_yaw=(1.0, 1.0),
        r_yaw: float = 1.0,
    ) -> ControllerGains:
        """LQR per chain (:func:`chain_gains_lqr`).

        Parameters
        ----------
        q_translation : sequence of 4 float >= 0
            State weights on position, velocity, acceleration, jerk error of each axis.
        r_translation : float > 0
            Weight on snap.
        q_yaw, r_yaw
            Same for (psi, psi') and psi''.
        """
        gains = []
        for order, q, r in ((4, q_translation, r_translation), (2, q_yaw, r_yaw)):
            if np.size(q) != order:
                raise DynamicsError("LQR weights have the wrong shape or r <= 0")
            gains.append(chain_gains_lqr(q, r))
        k = _assemble(gains[0], gains[1])
        tp = tuple(np.linalg.eigvals(_chain(4)[0] - _chain(4)[1] @ gains[0][None, :]))
        yp = tuple(np.linalg.eigvals(_chain(2)[0] - _chain(2)[1] @ gains[1][None, :]))
        return cls(k, "lqr", tp, yp)

    @classmethod
    def default(cls) -> ControllerGains:
        """Poles DEFAULT_TRANSLATION_POLES and DEFAULT_YAW_POLES (see the module docstring)."""
        return cls.from_poles(DEFAULT_TRANSLATION_POLES, DEFAULT_YAW_POLES)


@dataclass(frozen=True)
class ControlOutput:
    """One evaluation of the controller (reference implementation).

    Attributes
    ----------
    v : ndarray (4,)
        Commanded snap (m/s^4) and yaw acceleration (rad/s^2).
    u : ndarray (4,)
        (p'' [N/s^2], phi'', theta'', psi'' [rad/s^2]) = M^{-1} (v - N).
    torque_body_n_m : ndarray (3,)
        tau_B = J omega'_B + omega_B x J omega_B.
    rotor_speed_squared : ndarray (4,)
        Inverse mixer of (p, tau_B); negative entries are infeasible commands.
    """

    v: np.ndarray
    u: np.ndarray
    torque_body_n_m: np.ndarray
    rotor_speed_squared: np.ndarray


def control_output(
    x,
    reference,
    params: QPSParams,
    gains: ControllerGains,
    law: ControlLaw = ControlLaw.SNAP_FEEDFORWARD,
) -> ControlOutput:
    """Evaluate the controller once (pure numpy; the kernel does the same in scalars).

    Parameters
    ----------
    x : array_like (14,)
        The extended state (p, p' are the controller's states).
    reference : array_like (5, 3)
        [p, p', p'', p''', p''''] at this time; psi_d = psi_d' = psi_d'' = 0.
    """
    x = np.asarray(x, dtype=float)
    ref = np.asarray(reference, dtype=float)
    z = kinematics.state_to_z(x, params)
    z_d = np.concatenate([ref[0], ref[1], ref[2], ref[3], [0.0, 0.0]])
    v = gains.K @ (z_d - z)
    if ControlLaw(law) is ControlLaw.SNAP_FEEDFORWARD:
        v = v + np.concatenate([ref[4], [0.0]])
    m_mat = kinematics.decoupling_matrix(x, params)
    n_vec = kinematics.drift_term(x, params)
    u = np.linalg.solve(m_mat, v - n_vec)
    euler, rates = x[6:9], x[9:12]
    e = kinematics.bases(euler)
    omega_dot = (
        u[1] * e.b1 + u[2] * e.d2 + u[3] * e.c3 + kinematics.velocity_product_term(euler, rates)
    )
    s = kinematics.rotation_matrix(euler)
    omega_dot_body = s @ omega_dot
    omega_body = kinematics.angular_velocity_body(euler, rates)
    j = np.asarray(params.inertia_kg_m2, dtype=float)
    torque = j * omega_dot_body + np.cross(omega_body, j * omega_body)
    return ControlOutput(v, u, torque, rotor_speeds_squared(float(x[12]), torque, params))
