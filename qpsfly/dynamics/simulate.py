"""The simulate API: one call per leg (planner) and a stateful stepper (SITL).

Both run the same numba kernel (:mod:`qpsfly.dynamics.kernel`): reference evaluation, the
FL controller, the inverse mixer with clipping, RK4 of the plant and the safety monitor at
every physics step, with integer-nanosecond simulated time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from qpsfly.dynamics import kernel as kn
from qpsfly.dynamics.controller import ControlLaw, ControllerGains
from qpsfly.dynamics.monitor import VIOLATION_KINDS, ExitStatus, SafetyLimits, Violation
from qpsfly.dynamics.params import QPSParams
from qpsfly.dynamics.plant import PlantOptions
from qpsfly.dynamics.trajectory import PiecewisePolynomial
from qpsfly.errors import DynamicsError

__all__ = [
    "ARM_IDLE_THRUST_FRACTION",
    "SINGULAR_COS",
    "SINGULAR_THRUST_FRACTION",
    "SimResult",
    "Simulator",
    "VehicleState",
    "simulate",
]

#: The run ends SINGULAR_THRUST when the controller's p <= this fraction of the weight.
SINGULAR_THRUST_FRACTION = 1e-3
#: The run ends SINGULAR_ATTITUDE when |cos theta| (or, armed, |cos phi|) < this (0.06 deg).
SINGULAR_COS = 1e-3
#: Fastest yaw turn toward a new heading or region of interest, rad/s: ArduCopter's
#: ATC_SLEW_YAW default, 6000 cdeg/s ("the yaw target slew rate in RTL and Auto modes").
YAW_SLEW_RATE_RAD_S = math.radians(60.0)
#: On arming, the controller's thrust state starts at least at this fraction of the weight.
#: The feedback linearisation is singular at p = 0, and starting at the hover thrust puts
#: the controller in the very state the planner's test(T) assumes for every leg (at rest,
#: hovering): the ground contact holds the vehicle until the controller asks for more than
#: its weight, so a leg flown right after arming behaves as it did when it was timed.
ARM_IDLE_THRUST_FRACTION = 1.0

_CODE_TO_STATUS = {
    kn.CODE_COMPLETED: ExitStatus.COMPLETED,
    kn.CODE_VIOLATION: ExitStatus.VIOLATION,
    kn.CODE_SINGULAR_THRUST: ExitStatus.SINGULAR_THRUST,
    kn.CODE_SINGULAR_ATTITUDE: ExitStatus.SINGULAR_ATTITUDE,
    kn.CODE_NONFINITE: ExitStatus.NONFINITE,
}


def _vec3(value, name: str) -> np.ndarray:
    v = np.array(value, dtype=float).reshape(-1)
    if v.shape != (3,) or not np.isfinite(v).all():
        raise DynamicsError(f"{name} must be 3 finite numbers, got {value!r}")
    v.setflags(write=False)
    return v


@dataclass(frozen=True)
class VehicleState:
    """The paper's 14-state x: body state plus the controller's thrust states.

    Attributes
    ----------
    position_m, velocity_m_s : ndarray (3,)
        r and r', world ENU.
    euler_rad, euler_rate_rad_s : ndarray (3,)
        (phi, theta, psi) (3-2-1) and their rates.
    thrust_n, thrust_rate_n_s : float
        p and p'.
    """

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    euler_rad: np.ndarray
    euler_rate_rad_s: np.ndarray
    thrust_n: float
    thrust_rate_n_s: float

    def __post_init__(self) -> None:
        for name in ("position_m", "velocity_m_s", "euler_rad", "euler_rate_rad_s"):
            object.__setattr__(self, name, _vec3(getattr(self, name), name))
        for name in ("thrust_n", "thrust_rate_n_s"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise DynamicsError(f"{name} must be finite, got {value!r}")
            object.__setattr__(self, name, value)

    @classmethod
    def at_rest(cls, position_m, params: QPSParams, hovering: bool = True) -> VehicleState:
        """Level, motionless at ``position_m``; thrust m g if hovering else 0."""
        zero = np.zeros(3)
        return cls(position_m, zero, zero, zero, params.weight_n if hovering else 0.0, 0.0)

    def as_array(self) -> np.ndarray:
        """x (14,) = [r, r', euler, euler rates, p, p']."""
        return np.concatenate(
            [
                self.position_m,
                self.velocity_m_s,
                self.euler_rad,
                self.euler_rate_rad_s,
                [self.thrust_n, self.thrust_rate_n_s],
            ]
        )

    @classmethod
    def _from_kernel(cls, x: np.ndarray) -> VehicleState:
        # States the kernel produced are finite by construction (it stops on non-finite
        # values), so skip the per-field validation on this hot path.
        out = object.__new__(cls)
        values = np.array(x[:14], dtype=float)
        values.setflags(write=False)
        for name, sl in (
            ("position_m", slice(0, 3)),
            ("velocity_m_s", slice(3, 6)),
            ("euler_rad", slice(6, 9)),
            ("euler_rate_rad_s", slice(9, 12)),
        ):
            object.__setattr__(out, name, values[sl])
        object.__setattr__(out, "thrust_n", float(values[12]))
        object.__setattr__(out, "thrust_rate_n_s", float(values[13]))
        return out

    @classmethod
    def from_array(cls, x) -> VehicleState:
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != (14,):
            raise DynamicsError(f"a vehicle state has 14 components, got {x.size}")
        return cls(x[0:3], x[3:6], x[6:9], x[9:12], float(x[12]), float(x[13]))


@dataclass(frozen=True)
class SimResult:
    """Samples and verdict of one run (or one Simulator block).

    Attributes
    ----------
    t_s : ndarray (n,)
        Sample times, seconds (absolute simulated time).
    position_m, velocity_m_s, euler_rad, omega_body_rad_s : ndarray (n, 3)
    thrust_n : ndarray (n,)
        Applied thrust b sum(s_i^2) of the applied rotor speeds.
    rotor_speed_rad_s : ndarray (n, 4)
        Applied rotor speeds (after clipping and motor lag).
    rotor_command_rad_s : ndarray (n, 4)
        Commanded speeds before clipping; a negative s^2 shows as -sqrt|s^2|.
    reference : ndarray (n, 5, 3)
        [p, p', p'', p''', p''''] at each sample.
    tracking_error_m : ndarray (n,)
        ||r - p||.
    status : ExitStatus
    violations : tuple of Violation
        The first violation of each kind, in time order.
    max_rotor_speed_rad_s, min_rotor_speed_rad_s, max_tracking_error_m : float
        Extremes of the commanded rotor speeds and the tracking error over every physics
        step while armed (not only recorded samples); nan if no armed step ran.
    final_state : VehicleState
        State at the end of the run (after the last physics step).
    n_steps : int
        Physics steps taken.
    max_horizontal_speed_m_s, max_climb_rate_m_s, max_descent_rate_m_s : float
        Largest flown horizontal ground speed, upward and downward speed over every armed
        step, m/s (>= 0); nan if no armed step ran.
    max_tilt_deg : float
        Largest flown tilt of b3 from vertical over every armed step, degrees.
    stride_extrema : ndarray (m, 3) or None
        From :meth:`Simulator.advance` with ``extrema_per_stride``: [max, min commanded
        rotor speed (rad/s), max tracking error (m)] over every physics step of each
        ``record_stride``-long stretch run (the last may be shorter), nan where no armed
        step ran; None otherwise.
    """

    t_s: np.ndarray
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    euler_rad: np.ndarray
    omega_body_rad_s: np.ndarray
    thrust_n: np.ndarray
    rotor_speed_rad_s: np.ndarray
    rotor_command_rad_s: np.ndarray
    reference: np.ndarray
    tracking_error_m: np.ndarray
    status: ExitStatus
    violations: tuple
    max_rotor_speed_rad_s: float
    min_rotor_speed_rad_s: float
    max_tracking_error_m: float
    final_state: VehicleState
    n_steps: int = 0
    max_horizontal_speed_m_s: float = math.nan
    max_climb_rate_m_s: float = math.nan
    max_descent_rate_m_s: float = math.nan
    max_tilt_deg: float = math.nan
    stride_extrema: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        """True when the run completed without any violation."""
        return self.status is ExitStatus.COMPLETED and not self.violations

    def violation(self, kind) -> Violation | None:
        """The first violation of ``kind`` (ViolationKind or its string), or None."""
        for v in self.violations:
            if v.kind == kind:
                return v
        return None


def _control_law(law) -> ControlLaw:
    try:
        return ControlLaw(law)
    except ValueError:
        names = ", ".join(repr(v.value) for v in ControlLaw)
        raise DynamicsError(f"unknown control law {law!r} (expected one of {names})") from None


def _pack_params(
    params: QPSParams,
    plant: PlantOptions,
    limits: SafetyLimits,
    law: ControlLaw,
    stop_on_violation: bool,
    disturbance_observer_rad_s: float = 0.0,
) -> np.ndarray:
    if not (math.isfinite(disturbance_observer_rad_s) and 0.0 <= disturbance_observer_rad_s
            <= 100.0):
        raise DynamicsError(f"disturbance observer bandwidth must be in [0, 100] rad/s, got "
                            f"{disturbance_observer_rad_s!r}")
    prm = np.zeros(kn.PRM_SIZE)
    prm[kn.PRM_MASS] = params.mass_kg
    prm[kn.PRM_GRAVITY] = params.gravity_m_s2
    prm[kn.PRM_JX : kn.PRM_JZ + 1] = params.inertia_kg_m2
    prm[kn.PRM_B] = params.thrust_coeff_n_s2
    prm[kn.PRM_K] = params.drag_coeff_n_m_s2
    prm[kn.PRM_ARM] = params.arm_length_m
    prm[kn.PRM_SMAX_PLANT] = params.rotor_speed_max_rad_s
    prm[kn.PRM_TAU_MOTOR] = plant.motor_time_constant_s
    prm[kn.PRM_DRAG] = plant.linear_drag_n_s_m
    prm[kn.PRM_HAS_GROUND] = 0.0 if plant.ground_altitude_m is None else 1.0
    prm[kn.PRM_GROUND_Z] = 0.0 if plant.ground_altitude_m is None else plant.ground_altitude_m
    prm[kn.PRM_LIM_SMAX] = limits.rotor_speed_max_rad_s
    prm[kn.PRM_LIM_SMIN] = limits.rotor_speed_min_rad_s
    prm[kn.PRM_LIM_TRACK] = (
        np.inf if limits.tracking_error_max_m is None else limits.tracking_error_max_m
    )
    prm[kn.PRM_LAW_FEEDFORWARD] = 1.0 if _control_law(law) is ControlLaw.SNAP_FEEDFORWARD else 0.0
    prm[kn.PRM_STOP_ON_VIOLATION] = 1.0 if stop_on_violation else 0.0
    prm[kn.PRM_THRUST_SINGULAR] = SINGULAR_THRUST_FRACTION * params.weight_n
    prm[kn.PRM_COS_SINGULAR] = SINGULAR_COS
    prm[kn.PRM_WIND_X : kn.PRM_WIND_Z + 1] = plant.wind_m_s
    prm[kn.PRM_DOB_OMEGA] = disturbance_observer_rad_s
    prm[kn.PRM_DRAG_QUAD] = plant.quadratic_drag_n_s2_m2
    kin = limits.kinematic
    prm[kn.PRM_LIM_HSPEED] = _limit_or_inf(None if kin is None else kin.horizontal_speed_max_m_s)
    prm[kn.PRM_LIM_CLIMB] = _limit_or_inf(None if kin is None else kin.climb_rate_max_m_s)
    prm[kn.PRM_LIM_DESCENT] = _limit_or_inf(None if kin is None else kin.descent_rate_max_m_s)
    # tilt as the least allowed b3 . e3; -2 is below every cosine: not checked
    prm[kn.PRM_LIM_TILT_COS] = (-2.0 if kin is None or kin.tilt_max_deg is None
                                else math.cos(math.radians(kin.tilt_max_deg)))
    return prm


def _limit_or_inf(value: float | None) -> float:
    return math.inf if value is None else float(value)


def _kernel_state(initial: VehicleState, params: QPSParams, armed: bool) -> np.ndarray:
    state = np.zeros(kn.STATE_SIZE)
    state[:14] = initial.as_array()
    # Applied rotor speeds start at the speed giving the initial thrust, torque free.
    state[kn.ST_ROTOR : kn.ST_ROTOR + 4] = math.sqrt(
        max(initial.thrust_n, 0.0) / (4.0 * params.thrust_coeff_n_s2)
    )
    state[kn.ST_ARMED] = 1.0 if armed else 0.0
    state[kn.ST_DOB_V : kn.ST_DOB_V + 3] = initial.velocity_m_s
    return state


class _Trajectory:
    """Flat arrays of a PiecewisePolynomial for the kernel (cached per object).

    ``cursor`` is the piece the last :meth:`Simulator.reference_at` used: the next query
    (usually a little later) starts its search there.
    """

    __slots__ = ("_rows", "breaks", "cursor", "hcoeffs", "source")

    def __init__(self, trajectory: PiecewisePolynomial):
        self.source = trajectory
        # Knots on the integer-ns clock: the kernel compares them with t_ns * 1e-9, so a
        # step exactly at a knot always takes the next piece, whatever the float rounding
        # of the knot's seconds (a plan started at any sim time flies the same steps).
        self.breaks = np.rint(np.asarray(trajectory.breaks_s, dtype=float) * 1e9) * 1e-9
        self.hcoeffs = kn.horner_coefficients(trajectory.derivative_coeffs())
        self.cursor = 0
        self._rows: dict[int, list[list[float]]] = {}

    def horner_rows(self, seg: int) -> list[list[float]]:
        """Piece ``seg``'s 15 polynomials (the 5 derivatives of x, y, z, row-major) as
        Python floats, highest power first: the order of a Horner sum."""
        rows = self._rows.get(seg)
        if rows is None:
            n_coeffs = self.hcoeffs.shape[1]
            rows = self._rows[seg] = self.hcoeffs[seg].reshape(n_coeffs, 15).T.tolist()
        return rows


#: Initial extrema of a kernel run: max / min rotor speed, max tracking error, max horizontal
#: speed, max climb, max descent, min cos(tilt).
_EXTREMA_START = kn.EXTREMA_START


def _violations(viol: np.ndarray, limits: SafetyLimits) -> list[Violation]:
    """The kernel's first-violation array (one row per kind) as Violations."""
    kin = limits.kinematic
    limit_values = (
        limits.rotor_speed_max_rad_s,
        limits.rotor_speed_min_rad_s,
        limits.tracking_error_max_m if limits.tracking_error_max_m is not None else np.inf,
        _limit_or_inf(None if kin is None else kin.horizontal_speed_max_m_s),
        _limit_or_inf(None if kin is None else kin.climb_rate_max_m_s),
        _limit_or_inf(None if kin is None else kin.descent_rate_max_m_s),
        _limit_or_inf(None if kin is None else kin.tilt_max_deg),
    )
    # the kernel records the tilt as cos(tilt); the Violation carries degrees
    values = viol[:, 2].copy()
    values[kn.VK_TILT] = _tilt_deg(values[kn.VK_TILT])
    return [
        Violation(kind, int(viol[i, 1]) * 1e-9, float(values[i]), float(limit_values[i]))
        for i, kind in enumerate(VIOLATION_KINDS)
        if viol[i, 0] > 0.0
    ]


def _result(rec: np.ndarray, n: int, code: int, violations: list, extrema: np.ndarray,
            state: np.ndarray, steps_done: int,
            stride_extrema: np.ndarray | None = None) -> SimResult:
    ran = np.isfinite(extrema[0])
    rec = rec[:n]
    return SimResult(
        t_s=rec[:, kn.REC_T_NS] * 1e-9,
        position_m=rec[:, kn.REC_BODY : kn.REC_BODY + 3],
        velocity_m_s=rec[:, kn.REC_BODY + 3 : kn.REC_BODY + 6],
        euler_rad=rec[:, kn.REC_BODY + 6 : kn.REC_BODY + 9],
        omega_body_rad_s=rec[:, kn.REC_OMEGA : kn.REC_OMEGA + 3],
        thrust_n=rec[:, kn.REC_THRUST],
        rotor_speed_rad_s=rec[:, kn.REC_ROTOR : kn.REC_ROTOR + 4],
        rotor_command_rad_s=rec[:, kn.REC_CMD : kn.REC_CMD + 4],
        reference=rec[:, kn.REC_REF : kn.REC_REF + 15].reshape(n, 5, 3),
        tracking_error_m=rec[:, kn.REC_ERR],
        status=_CODE_TO_STATUS[int(code)],
        violations=tuple(sorted(violations, key=lambda v: v.time_s)),
        max_rotor_speed_rad_s=float(extrema[0]) if ran else math.nan,
        min_rotor_speed_rad_s=float(extrema[1]) if ran else math.nan,
        max_tracking_error_m=float(extrema[2]) if ran else math.nan,
        final_state=VehicleState._from_kernel(state),
        n_steps=int(steps_done),
        max_horizontal_speed_m_s=float(extrema[kn.EX_HSPEED]) if ran else math.nan,
        max_climb_rate_m_s=max(0.0, float(extrema[kn.EX_CLIMB])) if ran else math.nan,
        max_descent_rate_m_s=max(0.0, float(extrema[kn.EX_DESCENT])) if ran else math.nan,
        max_tilt_deg=_tilt_deg(float(extrema[kn.EX_TILT_COS])) if ran else math.nan,
        stride_extrema=stride_extrema,
    )


def _run_block(
    state: np.ndarray,
    prm: np.ndarray,
    gains: np.ndarray,
    traj: _Trajectory,
    t0_ns: int,
    dt_ns: int,
    n_steps: int,
    stride: int,
    final_eval: bool,
    limits: SafetyLimits,
) -> SimResult:
    n_cap = n_steps // stride + 2
    rec = np.empty((n_cap, kn.REC_SIZE))
    viol = np.zeros((1, kn.N_VIOLATION_KINDS, 3))
    extrema = np.array([_EXTREMA_START])
    code, steps_done, n_rec, _ = kn.run(
        state,
        prm,
        gains,
        traj.breaks,
        traj.hcoeffs,
        t0_ns,
        dt_ns,
        n_steps,
        stride,
        final_eval,
        rec,
        viol,
        extrema,
        n_steps + 1,  # one row: the whole block
    )
    return _result(rec, int(n_rec), code, _violations(viol[0], limits), extrema[0], state,
                   steps_done)


def _run_strides(
    state: np.ndarray,
    prm: np.ndarray,
    gains: np.ndarray,
    traj: _Trajectory,
    t0_ns: int,
    dt_ns: int,
    n_steps: int,
    stride: int,
    limits: SafetyLimits,
) -> SimResult:
    """The block of ``_run_block`` plus each stride's extrema, in one compiled loop
    (:func:`qpsfly.dynamics.kernel.run_strides`).

    Bit-identical to one call (the kernel's state carries everything from step to step);
    the violations are the first of each kind in every stride, as stepping stride by
    stride reports them.
    """
    n_strides = -(-n_steps // stride)
    # one row per stride, two for the stride that ends early (its stop is recorded too)
    rec = np.empty((n_strides + 2, kn.REC_SIZE))
    ext = np.empty((n_strides, len(_EXTREMA_START)))
    viol = np.zeros((n_strides, kn.N_VIOLATION_KINDS, 3))
    per_stride = np.empty((n_strides, 3))
    total = np.empty(len(_EXTREMA_START))
    code, done, n_rec, j, flagged = kn.run_strides(
        state, prm, gains, traj.breaks, traj.hcoeffs, t0_ns, dt_ns, n_steps, stride, rec,
        viol, ext, per_stride, total)
    violations: list[Violation] = []
    if flagged:
        for row in np.flatnonzero(viol[:j, :, 0].any(axis=1)):
            violations.extend(_violations(viol[row], limits))
    return _result(rec, n_rec, code, violations, total, state, done,
                   stride_extrema=per_stride[:j])


def _tilt_deg(cos_tilt: float) -> float:
    """Tilt of b3 from vertical, degrees, from its cosine (clipped: float noise at 1)."""
    return math.degrees(math.acos(min(1.0, max(-1.0, float(cos_tilt)))))


def _step_ns(rate_hz: float) -> int:
    if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 1e6):
        raise DynamicsError(f"rate_hz must be in [1, 1e6] Hz, got {rate_hz!r}")
    return round(1e9 / rate_hz)


def simulate(
    params: QPSParams,
    trajectory: PiecewisePolynomial,
    *,
    t_end_s: float | None = None,
    initial_state: VehicleState | None = None,
    law: ControlLaw = ControlLaw.SNAP_FEEDFORWARD,
    gains: ControllerGains | None = None,
    rate_hz: float = 1000.0,
    limits: SafetyLimits | None = None,
    stop_on_violation: bool = False,
    record_stride: int = 1,
    plant: PlantOptions | None = None,
    disturbance_observer_rad_s: float = 0.0,
) -> SimResult:
    """Fly ``trajectory`` from ``trajectory.t_start_s`` to ``t_end_s`` with the FL controller.

    Parameters
    ----------
    params : QPSParams
    trajectory : PiecewisePolynomial
        Reference p(t) (psi_d = 0).
    t_end_s : float, optional
        End time, seconds; default ``trajectory.t_end_s`` (must then be finite). The run
        takes ceil((t_end - t_start) * rate) steps, so it covers t_end.
    initial_state : VehicleState, optional
        Default: at rest, hovering, at the reference's start position.
    law : ControlLaw
    gains : ControllerGains, optional
        Default :meth:`ControllerGains.default`.
    rate_hz : float
        Control and RK4 rate (default 1 kHz); the step is round(1e9 / rate) ns.
    limits : SafetyLimits, optional
        Default: s_max of ``params``, no tracking bound.
    stop_on_violation : bool
        End at the first violation (status VIOLATION), e.g. for the planner's test(T).
    record_stride : int
        Record every n-th step (the end point is always recorded); maxima still cover
        every step.
    plant : PlantOptions, optional
    disturbance_observer_rad_s : float
        Bandwidth omega of the disturbance observer (0 = off, the paper's controller; see
        :mod:`qpsfly.dynamics.kernel`), rad/s.

    Returns
    -------
    SimResult
    """
    if not isinstance(trajectory, PiecewisePolynomial):
        raise DynamicsError("trajectory must be a PiecewisePolynomial")
    t_start = trajectory.t_start_s
    t_end = trajectory.t_end_s if t_end_s is None else float(t_end_s)
    if not math.isfinite(t_end):
        raise DynamicsError("t_end_s is needed for an open-ended trajectory")
    if t_end < t_start:
        raise DynamicsError(f"t_end_s {t_end} is before the trajectory start {t_start}")
    record_stride = int(record_stride)
    if record_stride < 1:
        raise DynamicsError("record_stride must be >= 1")
    dt_ns = _step_ns(rate_hz)
    t0_ns = round(t_start * 1e9)
    span_ns = round(t_end * 1e9) - t0_ns
    n_steps = -(-span_ns // dt_ns)
    if initial_state is None:
        # Position of the first piece at its start (tau = 0).
        initial_state = VehicleState.at_rest(trajectory.coeffs[0, :, 0], params)
    gains = gains or _default_gains()
    limits = limits or SafetyLimits.from_params(params)
    plant = plant or PlantOptions()
    prm = _pack_params(params, plant, limits, law, stop_on_violation,
                       disturbance_observer_rad_s)
    state = _kernel_state(initial_state, params, armed=True)
    return _run_block(
        state,
        prm,
        gains.K,
        _Trajectory(trajectory),
        t0_ns,
        dt_ns,
        n_steps,
        record_stride,
        True,
        limits,
    )


_DEFAULT_GAINS: list[ControllerGains] = []


def _default_gains() -> ControllerGains:
    if not _DEFAULT_GAINS:
        _DEFAULT_GAINS.append(ControllerGains.default())
    return _DEFAULT_GAINS[0]


class Simulator:
    """Stateful stepping of the same kernel, for the SITL.

    Parameters
    ----------
    params : QPSParams
    rate_hz : float
        Physics / control rate; the clock advances round(1e9 / rate) ns per step.
    law, gains, plant, limits, disturbance_observer_rad_s
        As in :func:`simulate`.
    initial_state : VehicleState
    t_start_s : float
        Initial simulated time.
    armed : bool
        Initial arming state (default False: rotors stopped unless armed).

    Notes
    -----
    Disarmed, the rotors are commanded to 0 (they spin down through the motor lag) and the
    controller states follow the applied thrust. Arming starts the controller from the
    applied thrust, but at least ARM_IDLE_THRUST_FRACTION of the weight. The reference
    defaults to a hold at the initial position.
    """

    def __init__(
        self,
        params: QPSParams,
        *,
        rate_hz: float = 1000.0,
        law: ControlLaw = ControlLaw.SNAP_FEEDFORWARD,
        gains: ControllerGains | None = None,
        plant: PlantOptions | None = None,
        limits: SafetyLimits | None = None,
        initial_state: VehicleState,
        t_start_s: float = 0.0,
        armed: bool = False,
        disturbance_observer_rad_s: float = 0.0,
    ):
        self.params = params
        self.law = _control_law(law)
        self.gains = gains or _default_gains()
        self.plant = plant or PlantOptions()
        self.limits = limits or SafetyLimits.from_params(params)
        self.dt_ns = _step_ns(rate_hz)
        self.t_ns = round(float(t_start_s) * 1e9)
        self._prm = _pack_params(params, self.plant, self.limits, self.law, False,
                                 disturbance_observer_rad_s)
        self._state = _kernel_state(initial_state, params, armed=bool(armed))
        if not armed:
            self._state[kn.ST_P] = self._applied_thrust()
            self._state[kn.ST_DP] = 0.0
        ground = self.plant.ground_altitude_m
        if ground is not None and initial_state.position_m[2] <= ground:
            self._state[kn.ST_ON_GROUND] = 1.0
        self._traj = _Trajectory(PiecewisePolynomial.hold(initial_state.position_m, self.t_s))
        # VehicleState of self._state, built on first use after each change: the SITL
        # reads the state several times per 20 ms chunk
        self._state_view: VehicleState | None = None
        #: advance() reports extrema (and first violations) per record stride; the SITL
        #: steps several 20 ms chunks in one call and logs each chunk's extrema
        self.extrema_per_stride = False

    # ------------------------------------------------------------------ clock and state
    @property
    def t_s(self) -> float:
        return self.t_ns * 1e-9

    @property
    def dt_s(self) -> float:
        return self.dt_ns * 1e-9

    @property
    def state(self) -> VehicleState:
        view = self._state_view
        if view is None:
            view = self._state_view = VehicleState._from_kernel(self._state)
        return view

    @property
    def rotor_speed_rad_s(self) -> np.ndarray:
        """Applied rotor speeds now (4,)."""
        return self._state[kn.ST_ROTOR : kn.ST_ROTOR + 4].copy()

    @property
    def on_ground(self) -> bool:
        return bool(self._state[kn.ST_ON_GROUND] > 0.5)

    def _applied_thrust(self) -> float:
        s = self._state[kn.ST_ROTOR : kn.ST_ROTOR + 4]
        return float(self.params.thrust_coeff_n_s2 * np.dot(s, s))

    @property
    def armed(self) -> bool:
        return bool(self._state[kn.ST_ARMED] > 0.5)

    @armed.setter
    def armed(self, value: bool) -> None:
        value = bool(value)
        if value == self.armed:
            return
        thrust = self._applied_thrust()
        if value:
            thrust = max(thrust, ARM_IDLE_THRUST_FRACTION * self.params.weight_n)
        self._state[kn.ST_P] = thrust
        self._state[kn.ST_DP] = 0.0
        self._state[kn.ST_ARMED] = 1.0 if value else 0.0
        self._state_view = None

    # ------------------------------------------------------------------ reference
    def set_reference(self, trajectory: PiecewisePolynomial) -> None:
        """Track ``trajectory`` (absolute simulated time, seconds) from now on."""
        if not isinstance(trajectory, PiecewisePolynomial):
            raise DynamicsError("reference must be a PiecewisePolynomial")
        self._traj = _Trajectory(trajectory)

    @property
    def reference(self) -> PiecewisePolynomial:
        return self._traj.source

    def reference_at(self, t_s: float) -> np.ndarray:
        """The current reference (5, 3) at ``t_s`` (seconds).

        The kernel's rule (:func:`~qpsfly.dynamics.kernel.eval_reference`: the ns-snapped
        knots, the piece searched from the last one used, the end held), and its Horner sums
        in the same order, so the same bits as ``PiecewisePolynomial.evaluate``. In Python
        floats (IEEE doubles, as in the kernel), not through the compiled kernel: loading
        that from numba's cache took 10 ms of every SITL run's start; one evaluation here
        costs ~10 us.
        """
        t = float(t_s)
        if not math.isfinite(t):
            raise DynamicsError("trajectory sample times must be finite")
        traj = self._traj
        breaks = traj.breaks
        n_pieces = traj.hcoeffs.shape[0]
        hold = False
        if t <= breaks[0]:
            seg, tau, hold = 0, 0.0, t < breaks[0]
        elif t >= breaks[n_pieces]:
            seg = n_pieces - 1
            tau = float(breaks[n_pieces] - breaks[n_pieces - 1])
            hold = t > breaks[n_pieces]
        else:
            seg = traj.cursor
            while seg < n_pieces - 1 and t >= breaks[seg + 1]:
                seg += 1
            while seg > 0 and t < breaks[seg]:
                seg -= 1
            tau = t - float(breaks[seg])
        traj.cursor = seg
        values = []
        for row in traj.horner_rows(seg):
            acc = 0.0
            for c in row:
                acc = acc * tau + c
            values.append(acc)
        out = np.array(values).reshape(5, 3)
        if hold:
            out[1:] = 0.0
        return out

    @property
    def disturbance_estimate_m_s2(self) -> np.ndarray:
        """The observer's unmodelled acceleration d_hat, ENU m/s^2 (3,); zeros when off."""
        return self._state[kn.ST_DOB_D : kn.ST_DOB_D + 3].copy()

    # ------------------------------------------------------------------ environment
    @property
    def wind_m_s(self) -> np.ndarray:
        """The air's velocity now, ENU m/s (3,)."""
        return self._prm[kn.PRM_WIND_X : kn.PRM_WIND_Z + 1].copy()

    @property
    def ground_altitude_m(self) -> float | None:
        """World z of the flat ground contact now, or None for none."""
        return float(self._prm[kn.PRM_GROUND_Z]) if self._prm[kn.PRM_HAS_GROUND] > 0.5 else None

    def set_ground_altitude(self, z_m: float) -> None:
        """Move the ground contact to ``z_m`` (metres, world z) for the following steps.

        The SITL sets it to the surface under a landing spot (a roof, the street).
        """
        z = float(z_m)
        if not math.isfinite(z):
            raise DynamicsError(f"ground altitude must be finite, got {z_m!r}")
        self._prm[kn.PRM_HAS_GROUND] = 1.0
        self._prm[kn.PRM_GROUND_Z] = z

    def set_wind(self, wind_m_s) -> None:
        """Set the air's velocity (ENU m/s, (3,)) for the following steps.

        It acts through the body drag only (``plant.linear_drag_n_s_m`` and
        ``plant.quadratic_drag_n_s2_m2`` on the air-relative velocity).
        """
        w = np.asarray(wind_m_s, dtype=float).reshape(-1)
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            raise DynamicsError(f"wind must be 3 finite numbers (m/s), got {wind_m_s!r}")
        self._prm[kn.PRM_WIND_X : kn.PRM_WIND_Z + 1] = w

    def snapshot(self) -> tuple:
        """The stepping state (kernel state, clock, parameters, reference) as it is now,
        for :meth:`restore`: stepping again from it repeats the same steps exactly."""
        return self._state.copy(), self.t_ns, self._prm.copy(), self._traj

    def restore(self, snapshot: tuple) -> None:
        """Go back to a :meth:`snapshot` of this simulator."""
        state, t_ns, prm, traj = snapshot
        self._state[:] = state
        self._prm[:] = prm
        self.t_ns, self._traj, self._state_view = int(t_ns), traj, None

    def set_yaw(self, *, heading_rad: float = 0.0, roi_m=None,
                slew_rate_rad_s: float = YAW_SLEW_RATE_RAD_S) -> None:
        """Point the vehicle: a fixed ENU yaw ``heading_rad`` (from east, counter-clockwise),
        or with ``roi_m`` ((x, y) ENU m, a region of interest) the bearing from the position
        reference to it, kept as the vehicle flies (DO_SET_ROI).

        The heading turns from where it is now to the new target at ``slew_rate_rad_s`` at
        most (a quintic blend whose peak rate is that), the shorter way round.
        """
        rate = float(slew_rate_rad_s)
        if not (math.isfinite(rate) and rate > 0.0):
            raise DynamicsError(f"yaw slew rate must be > 0 rad/s, got {slew_rate_rad_s!r}")
        heading = float(heading_rad)
        if not math.isfinite(heading):
            raise DynamicsError(f"heading must be finite, got {heading_rad!r}")
        prm = self._prm
        now = float(self._state[kn.ST_EUL + 2])
        if roi_m is None:
            prm[kn.PRM_YAW_ROI] = 0.0
            target = heading
        else:
            roi = np.asarray(roi_m, dtype=float).reshape(-1)[:2]
            if roi.shape != (2,) or not np.all(np.isfinite(roi)):
                raise DynamicsError(f"region of interest must be finite (x, y) m, got {roi_m!r}")
            prm[kn.PRM_YAW_ROI] = 1.0
            prm[kn.PRM_ROI_X], prm[kn.PRM_ROI_Y] = roi
            here = self.reference_at(self.t_s)[0]
            target = math.atan2(roi[1] - here[1], roi[0] - here[0])
        prm[kn.PRM_YAW_TARGET] = heading
        offset = (now - target + math.pi) % (2.0 * math.pi) - math.pi
        prm[kn.PRM_YAW_T0] = self.t_s
        prm[kn.PRM_YAW_OFFSET0] = offset
        # a quintic's peak rate is 15/8 of its mean
        prm[kn.PRM_YAW_SLEW_S] = 1.875 * abs(offset) / rate

    # ------------------------------------------------------------------ stepping
    def advance(self, n_steps: int, record_stride: int = 1) -> SimResult:
        """Run ``n_steps`` physics steps; samples at the start of every stride-th step.

        Violations and maxima are those of this block. If the block ends early (status
        not COMPLETED) the clock stops at the last completed step. With
        :attr:`extrema_per_stride` set, the block also carries the extrema of every
        stride (``SimResult.stride_extrema``) and the first violation of each kind in
        every stride, as if it had been run stride by stride.
        """
        n_steps = int(n_steps)
        record_stride = int(record_stride)
        if n_steps < 0 or record_stride < 1:
            raise DynamicsError("advance needs n_steps >= 0 and record_stride >= 1")
        if self.extrema_per_stride and n_steps > 0:
            result = _run_strides(self._state, self._prm, self.gains.K, self._traj, self.t_ns,
                                  self.dt_ns, n_steps, record_stride, self.limits)
        else:
            result = _run_block(
                self._state,
                self._prm,
                self.gains.K,
                self._traj,
                self.t_ns,
                self.dt_ns,
                n_steps,
                record_stride,
                False,
                self.limits,
            )
        self._state_view = None
        self.t_ns += result.n_steps * self.dt_ns
        return result
