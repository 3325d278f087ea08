"""Offboard control (GUIDED): the setpoint a client sent, and the stream and lockstep state.

Pure: no sockets and no clock of its own; every call gets the sim time (seconds) and, for
the lockstep's release, the wall time (seconds) it should use.

* :class:`SetpointRequest` is what :mod:`sim.adapter` decodes from a
  SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT (type_mask bits set = ignore that field).
* :func:`resolve_setpoint` refuses garbage (NaN/inf in a used field, a position more than
  1 km from the reference, > 100 m/s, > 100 m/s^2) and fills the unused fields: a
  :class:`Target` in local ENU, whose :meth:`Target.echo` is the :class:`Setpoint` that
  POSITION_TARGET_LOCAL_NED reports.
* :class:`OffboardStream` is the stream of velocity/acceleration samples: which stamp a
  sample holds from, the jerk and snap feed-forward over the last three samples, the
  watchdog (``timeout_s`` of sim time between arrivals) and the lockstep (sim time runs at
  most ``lead_s`` past the newest sample, or past the GUIDED entry, until
  ``release_wall_s`` of wall time passes without a sample).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from qpsfly.frames import LocalFrame, enu_to_ned
from qpsfly.protocol.enums import mavlink
from sim.references import stream_feedforward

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

    def echo(self, frame: LocalFrame) -> Setpoint:
        """The :class:`Setpoint` POSITION_TARGET_LOCAL_NED reports for this target."""
        return Setpoint(self.type_mask, frame.enu_to_local_ned(self.position_m),
                        enu_to_ned(self.velocity_m_s), enu_to_ned(self.accel_m_s2))


def resolve_setpoint(req: SetpointRequest, reference_m: np.ndarray,
                     frame: LocalFrame) -> Target | None:
    """The target ``req`` asks for, or None when it is refused (module docstring).

    Parameters
    ----------
    req : SetpointRequest
    reference_m : ndarray, shape (3,)
        The reference position now (local ENU, m): the position of a target that ignores it.
    frame : LocalFrame
    """
    used = ((req.uses_position, req.position_ned), (req.uses_velocity, req.velocity_ned),
            (req.uses_acceleration, req.accel_ned))
    if not any(u for u, _ in used):
        return None
    for u, v in used:
        if u and not np.all(np.isfinite(v)):
            return None  # NaN/inf in a used field: refuse the whole setpoint
    ref = np.asarray(reference_m, dtype=float)
    pos = frame.local_ned_to_enu(req.position_ned) if req.uses_position else ref
    if req.uses_position and float(np.linalg.norm(pos - ref)) > SETPOINT_DISTANCE_MAX_M:
        return None
    vel = enu_to_ned(req.velocity_ned) if req.uses_velocity else np.zeros(3)
    acc = enu_to_ned(req.accel_ned) if req.uses_acceleration else np.zeros(3)
    if req.uses_velocity and float(np.linalg.norm(vel)) > SETPOINT_SPEED_MAX_M_S:
        return None
    if req.uses_acceleration and float(np.linalg.norm(acc)) > SETPOINT_ACCEL_MAX_M_S2:
        return None
    return Target(int(req.type_mask), pos, vel, acc, req.is_stream)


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
        was_active, self.active = self.active, False
        return was_active

    def lost(self, t_s: float) -> bool:
        """The watchdog: an active stream silent for more than ``timeout_s`` sim seconds."""
        return self.active and t_s - self.last_arrival_s > self.timeout_s
