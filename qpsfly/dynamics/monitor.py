"""Safety monitor vocabulary: limits, violations and how a run ended.

The checks themselves run inside the kernel at every physics step (rotor commands against
[rotor_speed_min, rotor_speed_max], ||r - p|| against delta, and the configured kinematic
limits against the *flown* state: horizontal ground speed, climb and descent rate, tilt of
b3 from vertical); clearance against a terrain map is checked post hoc on recorded samples
by the planner / log checker.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from qpsfly.dynamics.limits import KinematicLimits
from qpsfly.dynamics.params import QPSParams
from qpsfly.errors import DynamicsError

__all__ = ["ExitStatus", "SafetyLimits", "Violation", "ViolationKind"]


class ExitStatus(Enum):
    """Why a simulation run ended."""

    COMPLETED = "completed"
    #: Stopped at the first violation because ``stop_on_violation`` was set.
    VIOLATION = "violation"
    #: The controller's thrust state p fell to ~0, where M is singular.
    SINGULAR_THRUST = "singular_thrust"
    #: |theta| or |phi| reached ~90 deg (Euler kinematics / M singular).
    SINGULAR_ATTITUDE = "singular_attitude"
    #: A state or command became NaN or infinite.
    NONFINITE = "nonfinite"


class ViolationKind(str, Enum):
    """What a violation broke (compares equal to its string value)."""

    ROTOR_SPEED_HIGH = "rotor_speed_high"
    ROTOR_SPEED_LOW = "rotor_speed_low"
    TRACKING_ERROR = "tracking_error"
    HORIZONTAL_SPEED = "horizontal_speed"
    CLIMB_RATE = "climb_rate"
    DESCENT_RATE = "descent_rate"
    TILT = "tilt"


#: Kernel index of each kind (order of the kernel's violation arrays).
VIOLATION_KINDS = (
    ViolationKind.ROTOR_SPEED_HIGH,
    ViolationKind.ROTOR_SPEED_LOW,
    ViolationKind.TRACKING_ERROR,
    ViolationKind.HORIZONTAL_SPEED,
    ViolationKind.CLIMB_RATE,
    ViolationKind.DESCENT_RATE,
    ViolationKind.TILT,
)

#: Unit of each kind's value and limit.
_UNITS = {
    ViolationKind.ROTOR_SPEED_HIGH: "rad/s",
    ViolationKind.ROTOR_SPEED_LOW: "rad/s",
    ViolationKind.TRACKING_ERROR: "m",
    ViolationKind.HORIZONTAL_SPEED: "m/s",
    ViolationKind.CLIMB_RATE: "m/s",
    ViolationKind.DESCENT_RATE: "m/s",
    ViolationKind.TILT: "deg",
}


@dataclass(frozen=True)
class SafetyLimits:
    """Bounds of the paper's safety conditions (1) and (2).

    Attributes
    ----------
    rotor_speed_max_rad_s : float
        s_max: a commanded rotor speed above it is a violation.
    tracking_error_max_m : float or None
        delta: ||r - p|| above it is a violation; None = not checked.
    rotor_speed_min_rad_s : float
        Lower bound; a negative commanded s^2 shows as a negative speed, below 0.
    kinematic : KinematicLimits or None
        Horizontal ground speed, climb rate, descent rate and tilt checked on the flown
        state at every step (each configured one; None = none of them).
    """

    rotor_speed_max_rad_s: float
    tracking_error_max_m: float | None = None
    rotor_speed_min_rad_s: float = 0.0
    kinematic: KinematicLimits | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rotor_speed_max_rad_s) and self.rotor_speed_max_rad_s > 0):
            raise DynamicsError("rotor_speed_max_rad_s must be finite and > 0")
        if not (
            math.isfinite(self.rotor_speed_min_rad_s)
            and 0.0 <= self.rotor_speed_min_rad_s < self.rotor_speed_max_rad_s
        ):
            raise DynamicsError("rotor_speed_min_rad_s must be in [0, rotor_speed_max_rad_s)")
        if self.tracking_error_max_m is not None and not (
            math.isfinite(self.tracking_error_max_m) and self.tracking_error_max_m > 0
        ):
            raise DynamicsError("tracking_error_max_m must be finite and > 0, or None")
        if self.kinematic is not None and not isinstance(self.kinematic, KinematicLimits):
            raise DynamicsError("kinematic must be a KinematicLimits or None")

    @classmethod
    def from_params(
        cls, params: QPSParams, tracking_error_max_m: float | None = None
    ) -> SafetyLimits:
        """s_max from the parameters, optional delta."""
        return cls(params.rotor_speed_max_rad_s, tracking_error_max_m)


@dataclass(frozen=True)
class Violation:
    """The first step at which one kind of bound was broken.

    Attributes
    ----------
    kind : ViolationKind
        (a str enum: "rotor_speed_high", "rotor_speed_low", "tracking_error",
        "horizontal_speed", "climb_rate", "descent_rate" or "tilt").
    time_s : float
        Simulated time of that step, seconds.
    value : float
        The offending value then (rad/s, m, m/s or deg: :attr:`unit`).
    limit : float
        The bound it broke.
    """

    kind: ViolationKind
    time_s: float
    value: float
    limit: float

    @property
    def unit(self) -> str:
        """Unit of ``value`` and ``limit``."""
        return _UNITS[ViolationKind(self.kind)]

    def __str__(self) -> str:
        unit = self.unit
        return (
            f"{self.kind.value} at t={self.time_s:.3f} s: {self.value:.4g} {unit} "
            f"(limit {self.limit:.4g} {unit})"
        )
