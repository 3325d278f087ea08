"""The QPS dynamics core: parameters, reference trajectories, FL controller, plant, monitor.

Pure numpy / numba, no I/O. :func:`simulate` runs one leg (the planner's ``test(T)``);
:class:`Simulator` steps the same kernel for the SITL.
"""

from qpsfly.dynamics.controller import ControlLaw, ControllerGains
from qpsfly.dynamics.monitor import ExitStatus, SafetyLimits, Violation, ViolationKind
from qpsfly.dynamics.params import PayloadParams, QPSParams, QuadcopterParams
from qpsfly.dynamics.plant import PlantOptions
from qpsfly.dynamics.simulate import SimResult, Simulator, VehicleState, simulate
from qpsfly.dynamics.trajectory import PiecewisePolynomial, sigma3

__all__ = [
    "ControlLaw",
    "ControllerGains",
    "ExitStatus",
    "PayloadParams",
    "PiecewisePolynomial",
    "PlantOptions",
    "QPSParams",
    "QuadcopterParams",
    "SafetyLimits",
    "SimResult",
    "Simulator",
    "VehicleState",
    "Violation",
    "ViolationKind",
    "sigma3",
    "simulate",
]
