"""Offboard control (GUIDED): the setpoint a client sent, and the stream and lockstep state.

Pure: no sockets and no clock of its own; every call gets the sim time (seconds) and, for
the lockstep's release, the wall time (seconds) it should use.

* :class:`SetpointRequest` is what :mod:`sim.adapter` decodes from a
  SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT (type_mask bits set = ignore that field).
* :func:`resolve_setpoint` refuses garbage (NaN/inf in a used field, or beyond the
  ceilings: a position more than 1 km from the reference, > 100 m/s, > 100 m/s^2; the
  reason is :func:`refusal`, sent as a STATUSTEXT) and fills the unused fields: a
  :class:`Target` in local ENU, whose :meth:`Target.echo` is the :class:`Setpoint` that
  POSITION_TARGET_LOCAL_NED reports.
* :meth:`OffboardStream.shape` decides what a stream sample flies. A sample that continues
  the reference (within 5 cm, 0.05 m/s, 0.25 m/s^2 -- what consecutive samples of a smooth
  trajectory differ by) and is within the limits passes UNCHANGED: a planned trajectory
  streamed by setpoints is flown as certified. Anything else -- a velocity step, a jump --
  is caught up onto with a jerk-limited, C3-continuous correction
  (:func:`sim.references.catch_up`) timed as short as :class:`ShapingLimits` allow
  (acceleration 3 m/s^2, jerk 4 m/s^3, 15 / 3 / 1.5 m/s, tilt 35 deg: PX4 and ArduCopter
  defaults), the horizontal and the vertical apart; a velocity command (position
  ignored) is first clipped to the speed and acceleration limits. The limits of a
  velocity command hold for the whole flight; a trajectory (position used) is held to
  the thrust at s_max only, since its sender's planner certified its speed (the campus
  plan's legs reach ~60 m/s).
* :class:`OffboardStream` is the stream of velocity/acceleration samples: which stamp a
  sample holds from, the jerk and snap feed-forward over the last three samples, the
  watchdog (``timeout_s`` of sim time between arrivals) and the lockstep (sim time runs at
  most ``lead_s`` past the newest sample, or past the GUIDED entry, until
  ``release_wall_s`` of wall time passes without a sample).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from qpsfly.dynamics.params import QPSParams
from qpsfly.dynamics.trajectory import PiecewisePolynomial
from qpsfly.frames import LocalFrame, enu_to_ned
from qpsfly.protocol.enums import mavlink
from sim.references import catch_up, catch_up_correction, stream_feedforward, stream_piece

__all__ = [
    "OffboardStream",
    "Setpoint",
    "SetpointRequest",
    "Target",
    "resolve_setpoint",
]

POS_IGNORE = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
              | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
              | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE)
VEL_IGNORE = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
              | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
              | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
ACC_IGNORE = (mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
              | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
              | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
YAW_IGNORE = (mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
              | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
#: The type_mask of a position-only target (a goto, a takeoff, the GUIDED hold).
GOTO_MASK = VEL_IGNORE | ACC_IGNORE | YAW_IGNORE
#: The type_mask of no target at all (every field ignored).
NO_TARGET_MASK = (POS_IGNORE | VEL_IGNORE | ACC_IGNORE | YAW_IGNORE
                  | mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET)
#: Setpoints beyond these are refused as garbage (a fast plan's legs reach ~60 m/s).
SETPOINT_SPEED_MAX_M_S = 100.0
SETPOINT_ACCEL_MAX_M_S2 = 100.0
SETPOINT_DISTANCE_MAX_M = 1000.0
#: Stream samples further apart than this (s) are not differenced for jerk and snap.
FF_MAX_SPACING_S = 0.1


@dataclass(frozen=True, eq=False)
class Setpoint:
    """The target POSITION_TARGET_LOCAL_NED echoes (LOCAL_NED, metres, m/s, m/s^2).

    ``type_mask`` bits set = that field ignored, as on the wire.
    """

    type_mask: int = NO_TARGET_MASK
    position_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    frame: int = mavlink.MAV_FRAME_LOCAL_NED

    @classmethod
    def goto(cls, position_ned) -> Setpoint:
        """A position-only target (a goto, a takeoff, the GUIDED hold)."""
        return cls(GOTO_MASK, np.asarray(position_ned, dtype=float).copy())

    @property
    def uses_position(self) -> bool:
        return not self.type_mask & POS_IGNORE


@dataclass(frozen=True, eq=False)
class SetpointRequest:
    """One decoded SET_POSITION_TARGET_* message.

    Parameters
    ----------
    time_boot_ms : int
        The sender's stamp (the vehicle clock when it follows it).
    type_mask : int
        POSITION_TARGET_TYPEMASK bits (set = ignore).
    position_ned, velocity_ned, accel_ned : ndarray, shape (3,)
        LOCAL_NED metres (absolute; NaN when ignored), m/s, m/s^2.
    """

    time_boot_ms: int
    type_mask: int
    position_ned: np.ndarray
    velocity_ned: np.ndarray
    accel_ned: np.ndarray

    @property
    def uses_position(self) -> bool:
        return not self.type_mask & POS_IGNORE

    @property
    def uses_velocity(self) -> bool:
        return not self.type_mask & VEL_IGNORE

    @property
    def uses_acceleration(self) -> bool:
        return not self.type_mask & ACC_IGNORE

    @property
    def is_stream(self) -> bool:
        """Velocity or acceleration feed-forward: a stream sample, not a goto."""
        return self.uses_velocity or self.uses_acceleration


@dataclass(frozen=True, eq=False)
class Target:
    """A valid setpoint in local ENU (unused fields filled: the reference, zeros)."""

    type_mask: int
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    accel_m_s2: np.ndarray
    is_stream: bool
    uses_position: bool = True
    uses_velocity: bool = True

    def echo(self, frame: LocalFrame) -> Setpoint:
        """The :class:`Setpoint` POSITION_TARGET_LOCAL_NED reports for this target."""
        return Setpoint(self.type_mask, frame.enu_to_local_ned(self.position_m),
                        enu_to_ned(self.velocity_m_s), enu_to_ned(self.accel_m_s2))


def refusal(req: SetpointRequest, reference_m: np.ndarray, frame: LocalFrame) -> str | None:
    """Why ``req`` is refused (a STATUSTEXT), None when it is not; an empty setpoint
    (every field ignored) is ``""``: refused, nothing worth saying.

    Refused: NaN/inf in a used field, or beyond the ceilings (a position more than 1 km
    from the reference, > 100 m/s, > 100 m/s^2). Everything below the ceilings is flown,
    shaped when it is beyond what the vehicle flies (:class:`ShapingLimits`).
    """
    used = (("position", req.uses_position, req.position_ned),
            ("velocity", req.uses_velocity, req.velocity_ned),
            ("acceleration", req.uses_acceleration, req.accel_ned))
    if not any(u for _, u, _ in used):
        return ""
    for name, u, v in used:
        if u and not np.all(np.isfinite(v)):
            return f"Setpoint refused: {name} not finite"
    ref = np.asarray(reference_m, dtype=float)
    if req.uses_position:
        far = float(np.linalg.norm(frame.local_ned_to_enu(req.position_ned) - ref))
        if far > SETPOINT_DISTANCE_MAX_M:
            return f"Setpoint refused: {far:.0f} m away > {SETPOINT_DISTANCE_MAX_M:.0f} m"
    if req.uses_velocity and float(np.linalg.norm(req.velocity_ned)) > SETPOINT_SPEED_MAX_M_S:
        return f"Setpoint refused: speed > {SETPOINT_SPEED_MAX_M_S:.0f} m/s"
    if req.uses_acceleration and float(np.linalg.norm(req.accel_ned)) > SETPOINT_ACCEL_MAX_M_S2:
        return f"Setpoint refused: acceleration > {SETPOINT_ACCEL_MAX_M_S2:.0f} m/s^2"
    return None


def resolve_setpoint(req: SetpointRequest, reference_m: np.ndarray,
                     frame: LocalFrame) -> Target | None:
    """The target ``req`` asks for, or None when it is refused (:func:`refusal`).

    Parameters
    ----------
    req : SetpointRequest
    reference_m : ndarray, shape (3,)
        The reference position now (local ENU, m): the position of a target that ignores it.
    frame : LocalFrame
    """
    if refusal(req, reference_m, frame) is not None:
        return None
    ref = np.asarray(reference_m, dtype=float)
    pos = frame.local_ned_to_enu(req.position_ned) if req.uses_position else ref
    vel = enu_to_ned(req.velocity_ned) if req.uses_velocity else np.zeros(3)
    acc = enu_to_ned(req.accel_ned) if req.uses_acceleration else np.zeros(3)
    return Target(int(req.type_mask), pos, vel, acc, req.is_stream,
                  uses_position=req.uses_position, uses_velocity=req.uses_velocity)


@dataclass(frozen=True)
class ShapingLimits:
    """What a shaped offboard reference stays within (SI units).

    Defaults and sources:

    * speeds: 15 m/s horizontal, 3 m/s up, 1.5 m/s down -- the kinematic defaults of
      :mod:`qpsfly.dynamics.limits` (PX4 MPC_XY_VEL_MAX 12 m/s, ArduCopter WPNAV_SPEED up to
      20 m/s; PX4 MPC_Z_VEL_MAX_UP 3 m/s, MPC_Z_VEL_MAX_DN 1.5 m/s);
    * tilt 35 deg of the thrust from vertical (between ArduCopter ANGLE_MAX 30 deg and PX4
      MPC_TILTMAX_AIR 45 deg);
    * acceleration 3 m/s^2 (PX4 MPC_ACC_HOR 3 m/s^2; ArduCopter WPNAV_ACCEL 2.5 m/s^2),
      capped by a quarter of the thrust margin at s_max (the default timing's ``a_max``,
      3.6 m/s^2 for the paper's QPS) and by ``g tan(tilt)``;
    * jerk 4 m/s^3 (PX4 MPC_JERK_AUTO 4 m/s^3; ArduCopter PSC_JERK_XY 5 m/s^3);
    * ``thrust_accel_max_m_s2``: ``|a + g e_z|`` at full thrust (every rotor at s_max): a
      sample beyond it cannot be flown by any reference and is never passed through.

    A sample within ``position_tolerance_m`` / ``velocity_tolerance_m_s`` /
    ``accel_tolerance_m_s2`` of the reference (what one 20 ms sample of a smooth trajectory
    differs by, far less than the controller absorbs) continues it and passes unchanged.
    """

    horizontal_speed_max_m_s: float = 15.0
    climb_rate_max_m_s: float = 3.0
    descent_rate_max_m_s: float = 1.5
    tilt_max_deg: float = 35.0
    accel_max_m_s2: float = 3.0
    jerk_max_m_s3: float = 4.0
    thrust_accel_max_m_s2: float = math.inf
    position_tolerance_m: float = 0.05
    velocity_tolerance_m_s: float = 0.05
    accel_tolerance_m_s2: float = 0.25
    gravity_m_s2: float = 9.81

    @classmethod
    def from_params(cls, params: QPSParams) -> ShapingLimits:
        """The defaults, the acceleration capped by the vehicle's thrust and the tilt."""
        g = float(params.gravity_m_s2)
        thrust_accel = float(params.max_thrust_n) / float(params.mass_kg)
        quarter_margin = 0.25 * (thrust_accel - g)
        accel = min(cls.accel_max_m_s2, quarter_margin,
                    g * math.tan(math.radians(cls.tilt_max_deg)))
        return cls(accel_max_m_s2=max(accel, 0.2), thrust_accel_max_m_s2=thrust_accel,
                   gravity_m_s2=g)

    def clip_velocity(self, v: np.ndarray) -> np.ndarray:
        """``v`` (ENU m/s) within the horizontal, climb and descent speeds."""
        out = np.array(v, dtype=float)
        h = math.hypot(out[0], out[1])
        if h > self.horizontal_speed_max_m_s:
            out[:2] *= self.horizontal_speed_max_m_s / h
        out[2] = min(max(out[2], -self.descent_rate_max_m_s), self.climb_rate_max_m_s)
        return out

    def clip_accel(self, a: np.ndarray) -> np.ndarray:
        """``a`` (ENU m/s^2) within the acceleration limit (the tilt limit follows)."""
        out = np.array(a, dtype=float)
        n = float(np.linalg.norm(out))
        return out * (self.accel_max_m_s2 / n) if n > self.accel_max_m_s2 else out

    def velocity_ok(self, v: np.ndarray) -> bool:
        return bool(np.allclose(self.clip_velocity(v), v, rtol=0.0, atol=1e-9))

    def accel_ok(self, a: np.ndarray) -> bool:
        a = np.asarray(a, dtype=float)
        tilt = math.degrees(math.atan2(math.hypot(a[0], a[1]), self.gravity_m_s2 + a[2]))
        return float(np.linalg.norm(a)) <= self.accel_max_m_s2 + 1e-9 and (
            tilt <= self.tilt_max_deg + 1e-9)

    def thrust_ok(self, a: np.ndarray) -> bool:
        lift = np.asarray(a, dtype=float) + np.array([0.0, 0.0, self.gravity_m_s2])
        return float(np.linalg.norm(lift)) <= self.thrust_accel_max_m_s2


#: Shaped catch-ups are timed on this grid: the shortest T = T_lb * growth^k within limits.
_SHAPE_GROWTH = 1.1
_SHAPE_MAX_STEPS = 120
_SHAPE_SAMPLES = 65


def _catch_up_ok(diff: np.ndarray, command_va: np.ndarray, T: float, free_position: bool,
                 limits: ShapingLimits) -> bool:
    """Whether the catch-up of ``diff`` in ``T`` stays within ``limits`` (dense sampling).

    A velocity command (free position) is checked in total (command plus correction) against
    the speeds and the acceleration; a trajectory command only in its correction (the
    trajectory itself is its sender's). Jerk is the correction's. Values the reference
    already has at the start cannot be undone and only bound the rest.
    """
    c = catch_up_correction(diff, T, free_position)
    tau = np.linspace(0.0, T, _SHAPE_SAMPLES)
    powers = tau[:, None] ** np.arange(8)[None, :]  # (n, 8)
    k = np.arange(8, dtype=float)
    vel = powers[:, :7] @ (c[:, 1:] * k[1:]).T
    acc = powers[:, :6] @ (c[:, 2:] * (k[2:] * (k[2:] - 1))).T
    jerk = powers[:, :5] @ (c[:, 3:] * (k[3:] * (k[3:] - 1) * (k[3:] - 2))).T
    if free_position:
        vel = vel + command_va[0]
        acc = acc + command_va[1]
    h = np.hypot(vel[:, 0], vel[:, 1])
    up, down = vel[:, 2], -vel[:, 2]
    a_norm = np.linalg.norm(acc, axis=1)
    j_norm = np.linalg.norm(jerk, axis=1)
    tol = 1e-6
    return bool(
        h.max() <= max(limits.horizontal_speed_max_m_s, h[0]) + tol
        and up.max() <= max(limits.climb_rate_max_m_s, up[0]) + tol
        and down.max() <= max(limits.descent_rate_max_m_s, down[0]) + tol
        and a_norm.max() <= max(limits.accel_max_m_s2, a_norm[0]) + tol
        and j_norm.max() <= max(limits.jerk_max_m_s3, j_norm[0]) + tol)


def _shortest_catch_up_s(d: np.ndarray, command_va: np.ndarray, free_position: bool,
                         limits: ShapingLimits, speed_m_s: float) -> float:
    dp, dv, da = (float(np.linalg.norm(d[i])) for i in range(3))
    a, j = limits.accel_max_m_s2, limits.jerk_max_m_s3
    bounds = [0.05, 1.875 * dv / a, math.sqrt(5.7735 * dv / j), da / j]
    if not free_position:
        bounds += [2.1875 * dp / speed_m_s, math.sqrt(7.5132 * dp / a),
                   (52.5 * dp / j) ** (1 / 3)]
    T = max(bounds)
    for _ in range(_SHAPE_MAX_STEPS):
        if _catch_up_ok(d, command_va, T, free_position, limits):
            break
        T *= _SHAPE_GROWTH
    return round(T, 6)


def catch_up_duration_s(diff: np.ndarray, command_va: np.ndarray, free_position: bool,
                        limits: ShapingLimits) -> tuple[float, float, float]:
    """The shortest catch-up times (s) within ``limits``, per axis (E, N, U).

    The horizontal pair and the vertical axis are timed apart, each the first time on a
    10 % grid from a lower bound that passes :func:`_catch_up_ok`. The lower bound takes
    each difference alone with the rest-to-rest profiles' peak factors (velocity:
    1.875 dv/a and sqrt(5.77 dv/j); position: 2.1875 dp/v, sqrt(7.51 dp/a),
    cbrt(52.5 dp/j)); a difference in acceleration alone needs da/j.
    """
    d = np.asarray(diff, dtype=float)
    horizontal, vertical = d.copy(), d.copy()
    horizontal[:, 2] = 0.0
    vertical[:, :2] = 0.0
    t_h = _shortest_catch_up_s(horizontal, command_va, free_position, limits,
                               limits.horizontal_speed_max_m_s)
    t_v = _shortest_catch_up_s(vertical, command_va, free_position, limits,
                               min(limits.climb_rate_max_m_s, limits.descent_rate_max_m_s))
    return t_h, t_h, t_v


def _stream_piece_at(t_s: float, p, v, a) -> PiecewisePolynomial:
    return stream_piece(t_s, t_s, p, v, a)


def _anchored(command: PiecewisePolynomial, position_m: np.ndarray) -> PiecewisePolynomial:
    """``command`` (one open piece) with its position now moved to ``position_m``."""
    coeffs = np.array(command.coeffs, dtype=float)
    coeffs[0, :, 0] = position_m
    return PiecewisePolynomial(command.breaks_s, coeffs)


@dataclass(frozen=True, eq=False)
class Shaped:
    """What to fly for a stream sample: ``trajectory`` None = keep the reference."""

    trajectory: PiecewisePolynomial | None
    shaped: bool
    duration_s: float = 0.0


class OffboardStream:
    """The offboard stream's state: active, awaited (lockstep), watchdog, feed-forward.

    Parameters
    ----------
    timeout_s : float
        Sim seconds between arrivals after which the stream counts as lost.
    lockstep : bool
        Hold sim time for the stream (the SITL turns it on for speed-ups > 1).
    """

    #: Sim seconds the vehicle may run past the newest sample (or the GUIDED entry).
    lead_s = 0.05
    #: Wall seconds without a sample after which the lockstep lets the vehicle run free.
    release_wall_s = 1.0
    #: A sample's time_boot_ms is honoured when within this of the vehicle clock (s).
    stamp_window_s = 0.5

    def __init__(self, timeout_s: float = 0.5, lockstep: bool = True):
        self.timeout_s = float(timeout_s)
        self.lockstep = bool(lockstep)
        self.active = False  # samples are arriving
        self.awaiting = False  # GUIDED entered armed, no sample yet (lockstep)
        self.last_arrival_s = 0.0  # sim time of the newest sample's arrival (watchdog)
        self.anchor_s = 0.0  # lockstep: sim time may run lead_s past this
        self.anchor_wall_s = 0.0  # wall time the anchor was last renewed
        self._accels: list[tuple[float, np.ndarray]] = []  # (stamp s, accel) for jerk/snap
        self._shaping: PiecewisePolynomial | None = None  # the command being caught up

    def engaged(self, guided_armed: bool) -> bool:
        """Whether the lockstep holds sim time now (armed in GUIDED, stream on or awaited)."""
        return self.lockstep and guided_armed and (self.active or self.awaiting)

    def await_stream(self, t_s: float, wall_s: float) -> None:
        """Armed in GUIDED: wait (briefly, in wall time) for a stream to start from ``t_s``."""
        self.awaiting = True
        self.anchor_s = float(t_s)
        self.anchor_wall_s = float(wall_s)

    def may_advance(self, t_s: float, chunk_s: float, wall_s: float,
                    guided_armed: bool) -> bool:
        """False while the lockstep holds the clock before a chunk of ``chunk_s``."""
        if not self.engaged(guided_armed):
            return True
        if t_s + chunk_s <= self.anchor_s + self.lead_s + 1e-9:
            return True
        if wall_s - self.anchor_wall_s > self.release_wall_s:
            self.awaiting = False  # nobody is streaming: fly the GUIDED hold freely
            return True
        return False

    def sample_time(self, time_boot_ms: int, t_s: float) -> tuple[float, bool]:
        """When a sample holds (s), and whether that is its own stamp.

        Its time_boot_ms when within :attr:`stamp_window_s` of the vehicle clock, else now
        (its arrival): at a large speed-up a sample reaches the vehicle many sim ms after
        the vehicle time it was computed for, and extrapolating from its arrival would run
        the reference ahead by that lag.
        """
        stamp_s = int(time_boot_ms) / 1000.0
        if abs(stamp_s - t_s) <= self.stamp_window_s:
            return stamp_s, True
        return float(t_s), False

    def feedforward(self, t_sample_s: float, accel_m_s2: np.ndarray,
                    honoured: bool) -> tuple[np.ndarray, np.ndarray]:
        """Jerk and snap for a sample at ``t_sample_s`` (zero unless stamps are honoured
        and the samples are close together), remembering its acceleration."""
        history = self._accels
        if (not honoured or not history
                or not 0.0 < t_sample_s - history[-1][0] <= FF_MAX_SPACING_S):
            history.clear()
        if not honoured:
            return np.zeros(3), np.zeros(3)
        if not (history and t_sample_s == history[-1][0]):
            history.append((t_sample_s, np.array(accel_m_s2, dtype=float)))
            del history[:-3]
        return stream_feedforward(history)

    def shape(self, t_now_s: float, state: np.ndarray, command: PiecewisePolynomial,
              free_position: bool, limits: ShapingLimits) -> Shaped:
        """What to fly for a stream sample (its open piece ``command``, from ``t_now_s``).

        Unchanged when it continues the reference ``state`` (5, 3) within the tolerances
        and within the limits (a velocity command: the speeds and the acceleration; a
        trajectory, position used: the thrust at s_max). Otherwise a jerk-limited
        :func:`sim.references.catch_up` onto it -- a velocity command first clipped to the
        speed and acceleration limits -- timed by :func:`catch_up_duration_s`; a sample
        that agrees with the command already being caught up keeps that reference (None).
        """
        ref = np.asarray(state, dtype=float)
        now = np.asarray(command.evaluate(t_now_s), dtype=float)
        lim = limits
        close_v = float(np.linalg.norm(now[1] - ref[1])) <= lim.velocity_tolerance_m_s
        close_a = float(np.linalg.norm(now[2] - ref[2])) <= lim.accel_tolerance_m_s2
        if free_position:
            within = (close_v and close_a and lim.velocity_ok(now[1]) and lim.accel_ok(now[2]))
        else:
            close_p = float(np.linalg.norm(now[0] - ref[0])) <= lim.position_tolerance_m
            within = close_p and close_v and close_a and lim.thrust_ok(now[2])
        if within:
            self._shaping = None
            if free_position:  # the command's position is the reference's now
                return Shaped(_anchored(command, ref[0]), False)
            return Shaped(command, False)
        if free_position or not lim.thrust_ok(now[2]):
            command = _stream_piece_at(t_now_s, ref[0] if free_position else now[0],
                                       lim.clip_velocity(now[1]) if free_position else now[1],
                                       lim.clip_accel(now[2]))
            now = np.asarray(command.evaluate(t_now_s), dtype=float)
        previous = self._shaping
        if previous is not None:
            before = np.asarray(previous.evaluate(t_now_s), dtype=float)
            rows = slice(1, 3) if free_position else slice(0, 3)
            if np.all(np.linalg.norm(before[rows] - now[rows], axis=1) <= 1e-6):
                return Shaped(None, True)  # the same command again: keep catching up
        diff = ref[:4] - now[:4]
        if free_position:
            diff[0] = 0.0
        T = catch_up_duration_s(diff, now[1:3], free_position, lim)
        self._shaping = command
        return Shaped(catch_up(t_now_s, ref, command, T, free_position), True, max(T))

    @property
    def shaping(self) -> bool:
        """A command is being caught up (shaped) now."""
        return self._shaping is not None

    def accept(self, t_sample_s: float, t_s: float, wall_s: float) -> bool:
        """A sample was applied at sim time ``t_s``; True when it starts the stream."""
        started = not self.active
        self.active = True
        self.awaiting = False
        self.last_arrival_s = float(t_s)
        self.anchor_s = max(self.anchor_s, float(t_sample_s))
        self.anchor_wall_s = float(wall_s)
        return started

    def end(self) -> bool:
        """The stream (or the wait for one) is over; True when a stream was active."""
        self.awaiting = False
        self._accels.clear()
        self._shaping = None
        was_active, self.active = self.active, False
        return was_active

    def lost(self, t_s: float) -> bool:
        """The watchdog: an active stream silent for more than ``timeout_s`` sim seconds."""
        return self.active and t_s - self.last_arrival_s > self.timeout_s
