"""Physical parameters of the quadcopter, the payload and the composite QPS.

Values default to the paper's Tables 1 and 2. The QPS is composed with the parallel-axis
theorem (Simulation section): m = 0.8 kg, d' = 0.075 m, Jx = Jy = 0.0321 kg m^2,
Jz = 0.0314 kg m^2. The paper prints Jx = Jy = 0.035225 kg m^2, which its own sum does not
give (DESIGN.md, "Known traps"); pass ``inertia_override`` to reproduce that value.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qpsfly.errors import DynamicsError

__all__ = ["PAPER_PRINTED_INERTIA", "PayloadParams", "QPSParams", "QuadcopterParams"]

#: The composite inertia the paper prints (kg m^2), for exact reproduction on request.
PAPER_PRINTED_INERTIA = (0.035225, 0.035225, 0.0314)


@dataclass(frozen=True)
class QuadcopterParams:
    """The bare quadcopter (paper Table 1).

    Attributes
    ----------
    mass_kg, arm_length_m : float
        m and l.
    inertia_kg_m2 : tuple of 3 float
        Diagonal body inertia (Jx, Jy, Jz) about the quadcopter's own centre of mass.
    thrust_coeff_n_s2 : float
        b: rotor thrust = b s^2 (N s^2/rad^2).
    drag_coeff_n_m_s2 : float
        k: rotor reaction torque = k s^2 (N m s^2/rad^2).
    gravity_m_s2 : float
        g.
    rotor_speed_max_rad_s : float
        s_max, the rotor-speed bound of safety condition (1).
    """

    mass_kg: float = 0.5
    arm_length_m: float = 0.25
    inertia_kg_m2: tuple[float, float, float] = (0.0196, 0.0196, 0.0264)
    thrust_coeff_n_s2: float = 3e-5
    drag_coeff_n_m_s2: float = 1.1e-6
    gravity_m_s2: float = 9.81
    rotor_speed_max_rad_s: float = 400.0


@dataclass(frozen=True)
class PayloadParams:
    """The payload (paper Table 2), rigidly attached below the quadcopter.

    ``offset_m`` is d, the distance between the two centres of mass (paper: 0.2 m).
    """

    mass_kg: float = 0.3
    inertia_kg_m2: tuple[float, float, float] = (0.005, 0.005, 0.005)
    offset_m: float = 0.2


@dataclass(frozen=True)
class QPSParams:
    """The quadcopter-payload system as one rigid body, as the plant and controller use it.

    Attributes
    ----------
    mass_kg : float
        Total mass m.
    inertia_kg_m2 : tuple of 3 float
        Diagonal body inertia (Jx, Jy, Jz) about the composite centre of mass.
    com_offset_m : float
        d', distance from the quadcopter's centre of mass down to the composite one.
    arm_length_m, thrust_coeff_n_s2, drag_coeff_n_m_s2, gravity_m_s2, rotor_speed_max_rad_s
        l, b, k, g, s_max as in :class:`QuadcopterParams`.
    """

    mass_kg: float = 0.8
    inertia_kg_m2: tuple[float, float, float] = (0.0321, 0.0321, 0.0314)
    com_offset_m: float = 0.075
    arm_length_m: float = 0.25
    thrust_coeff_n_s2: float = 3e-5
    drag_coeff_n_m_s2: float = 1.1e-6
    gravity_m_s2: float = 9.81
    rotor_speed_max_rad_s: float = 400.0

    def __post_init__(self) -> None:
        checks = {
            "mass_kg": self.mass_kg,
            "arm_length_m": self.arm_length_m,
            "thrust_coeff_n_s2": self.thrust_coeff_n_s2,
            "drag_coeff_n_m_s2": self.drag_coeff_n_m_s2,
            "gravity_m_s2": self.gravity_m_s2,
            "rotor_speed_max_rad_s": self.rotor_speed_max_rad_s,
        }
        for name, value in checks.items():
            if not (np.isfinite(value) and value > 0):
                raise DynamicsError(f"QPS parameter {name} must be finite and > 0, got {value!r}")
        if len(self.inertia_kg_m2) != 3 or not all(
            np.isfinite(j) and j > 0 for j in self.inertia_kg_m2
        ):
            raise DynamicsError(f"QPS inertia must be 3 positive values, got {self.inertia_kg_m2!r}")

    @classmethod
    def compose(
        cls,
        quad: QuadcopterParams | None = None,
        payload: PayloadParams | None = None,
        inertia_override: tuple[float, float, float] | None = None,
    ) -> QPSParams:
        """Compose the QPS from its parts with the parallel-axis theorem.

        ``inertia_override`` replaces the derived (Jx, Jy, Jz), e.g.
        :data:`PAPER_PRINTED_INERTIA`.
        """
        quad = quad or QuadcopterParams()
        payload = payload or PayloadParams()
        m = quad.mass_kg + payload.mass_kg
        d_prime = payload.offset_m * payload.mass_kg / m
        d_payload = payload.offset_m - d_prime
        jq, jp = quad.inertia_kg_m2, payload.inertia_kg_m2
        lever = quad.mass_kg * d_prime**2 + payload.mass_kg * d_payload**2
        inertia = (jq[0] + jp[0] + lever, jq[1] + jp[1] + lever, jq[2] + jp[2])
        if inertia_override is not None:
            inertia = tuple(float(v) for v in inertia_override)
        return cls(
            mass_kg=m,
            inertia_kg_m2=inertia,
            com_offset_m=d_prime,
            arm_length_m=quad.arm_length_m,
            thrust_coeff_n_s2=quad.thrust_coeff_n_s2,
            drag_coeff_n_m_s2=quad.drag_coeff_n_m_s2,
            gravity_m_s2=quad.gravity_m_s2,
            rotor_speed_max_rad_s=quad.rotor_speed_max_rad_s,
        )

    @property
    def weight_n(self) -> float:
        return self.mass_kg * self.gravity_m_s2

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        """sqrt(m g / 4 b): 255.73 rad/s for the paper's QPS."""
        return float(np.sqrt(self.weight_n / (4.0 * self.thrust_coeff_n_s2)))

    @property
    def max_thrust_n(self) -> float:
        """4 b s_max^2: 19.2 N for the paper's QPS."""
        return 4.0 * self.thrust_coeff_n_s2 * self.rotor_speed_max_rad_s**2

    def to_dict(self) -> dict:
        return {
            "mass_kg": self.mass_kg,
            "inertia_kg_m2": list(self.inertia_kg_m2),
            "com_offset_m": self.com_offset_m,
            "arm_length_m": self.arm_length_m,
            "thrust_coeff_n_s2": self.thrust_coeff_n_s2,
            "drag_coeff_n_m_s2": self.drag_coeff_n_m_s2,
            "gravity_m_s2": self.gravity_m_s2,
            "rotor_speed_max_rad_s": self.rotor_speed_max_rad_s,
        }
