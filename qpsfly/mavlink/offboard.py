"""Offboard (GUIDED) flight: stream a plan's reference (sigma_3 legs or the non-stop
minimum-snap curve, :meth:`qpsfly.plan.Plan.reference`) as position targets.

Pacing: answer-driven, by the vehicle's clock
---------------------------------------------
The vehicle may run faster than real time (``qpsfly sitl --speedup max``), so the stream is
paced by the **vehicle's clock**, never by the wall clock, and every setpoint says which
vehicle time it is for. Each SET_POSITION_TARGET_LOCAL_NED (type_mask
:data:`TYPE_MASK_POS_VEL_ACC`) carries the reference position, velocity and acceleration
(feed-forward) at vehicle time ``s`` and ``time_boot_ms = s``; the vehicle extrapolates it
from ``s`` (``p + v tau + a tau^2/2``), not from when it arrived.

* Start: the stream's t = 0 is the first clock report (ATTITUDE, LOCAL_POSITION_NED, ...)
  the vehicle sends after accepting the GUIDED mode change (:meth:`OffboardStreamer.
  expect_mode_change`), else the next fresh report. The first setpoint (the plan's start,
  at rest) is stamped with it. A qpsfly SITL at a speed-up > 1 waits in lockstep right after
  entering GUIDED, so that report is within 50 ms of where it waits.
* Then, whenever a report shows the vehicle at ``t >= s_last`` (it has reached the newest
  stamp), the next setpoint is sent at once, stamped ``s = max(s_last + P, t - P)`` with
  ``P = 1 / rate_hz`` (:class:`SetpointPacer`): one period after the last, or, when the
  vehicle has run further ahead, one period behind it (a late stream never bursts to catch
  up). Stamps are thus at most ``P`` apart while the vehicle waits for them.
* The qpsfly SITL in lockstep runs at most 50 ms of sim time past the newest stamp and,
  when it has to wait, reports LOCAL_POSITION_NED at once: each report is answered by the
  setpoint it needs, so the stream holds ``rate_hz`` of vehicle time (>= 20 Hz) at any
  speed-up, and the flight is the same whatever the host's load. A vehicle that does not
  wait (speed-up 1, another autopilot) gets one setpoint per clock report, stamped with
  the time it reports; ask for ATTITUDE/LOCAL_POSITION_NED at ``rate_hz`` (``fly`` does).
* A datagram lost on the way leaves a lockstepped vehicle waiting: without a new report
  for ``resend_wall_s`` the last setpoint is sent again. No report for ``clock_timeout_s``
  wall seconds raises :class:`OffboardError`.
* After the trajectory, the final (hold) setpoint is streamed for ``tail_s`` more vehicle
  seconds; the caller then switches mode (``fly``: LOITER), which ends the lockstep.

Frames: the plan is in local ENU (z AMSL) of its origin; the vehicle's LOCAL_NED origin may
be another point (the SITL uses its mission origin, or home). :func:`ned_alignment` finds the
shift from HOME_POSITION (geodetic and local coordinates of the same point).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from qpsfly.errors import LinkError
from qpsfly.frames import LocalFrame, enu_to_ned
from qpsfly.mavlink.link import MavlinkLink
from qpsfly.mavlink.telemetry import Telemetry, TelemetryError

__all__ = [
    "TYPE_MASK_POS_VEL_ACC",
    "OffboardError",
    "OffboardReport",
    "OffboardStreamer",
    "SetpointPacer",
    "ned_alignment",
]

#: type_mask: bits set = ignore. Use position (0-2), velocity (3-5), acceleration (6-8);
#: ignore yaw (10) and yaw rate (11): the vehicle keeps its heading.
TYPE_MASK_POS_VEL_ACC = (1 << 10) | (1 << 11)
MAV_FRAME_LOCAL_NED = 1
MAV_CMD_DO_SET_MODE = 176
#: Messages whose time_boot_ms is the vehicle's clock.
CLOCK_MESSAGES = frozenset({"ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
                            "SYSTEM_TIME"})


class OffboardError(LinkError):
    """The setpoint stream cannot start or the vehicle stopped reporting its clock."""


@dataclass(frozen=True)
class OffboardReport:
    """What a stream did.

    Attributes
    ----------
    n_setpoints : int
        Distinct setpoints sent (re-sends not counted).
    start_time_ms : int
        Vehicle time of the first setpoint (= the reference's t = 0).
    duration_sim_s : float
        Vehicle seconds from the first to the last setpoint.
    mean_rate_hz : float
        Setpoints per vehicle second.
    max_gap_sim_s : float
        Largest vehicle-time gap between consecutive setpoint stamps.
    wall_s : float
        Wall seconds the stream took.
    n_resent : int
        Setpoints sent again because the vehicle clock did not move for ``resend_wall_s``.
    synchronized : bool
        Whether t = 0 came from the first clock report after the mode change (else from
        the next fresh report).
    """

    n_setpoints: int
    start_time_ms: int
    duration_sim_s: float
    mean_rate_hz: float
    max_gap_sim_s: float
    wall_s: float
    n_resent: int = 0
    synchronized: bool = False


class SetpointPacer:
    """Answer-driven pacing (pure): which stamp to send when the vehicle reports its time.

    Parameters
    ----------
    start_ms : int
        Vehicle time of the first setpoint (already sent).
    end_ms : int
        Vehicle time of the last setpoint (>= start_ms).
    period_ms : int
        P, the nominal spacing of stamps (1000 / rate_hz).

    Rule (module docstring): a report at ``t >= last`` is answered with the stamp
    ``min(max(last + P, t - P), end_ms)``; an earlier report needs no answer.
    """

    def __init__(self, start_ms: int, end_ms: int, period_ms: int) -> None:
        if period_ms < 1 or end_ms < start_ms:
            raise OffboardError(f"bad pacing: start {start_ms}, end {end_ms}, period "
                                f"{period_ms} ms")
        self.start_ms = int(start_ms)
        self.end_ms = int(end_ms)
        self.period_ms = int(period_ms)
        self.last_ms = int(start_ms)

    @property
    def done(self) -> bool:
        """The last stamp (``end_ms``) has been handed out."""
        return self.last_ms >= self.end_ms

    def answer(self, vehicle_ms: int) -> int | None:
        """The stamp to send for a clock report of ``vehicle_ms``, or None (none due)."""
        if self.done or vehicle_ms < self.last_ms:
            return None
        stamp = min(max(self.last_ms + self.period_ms, int(vehicle_ms) - self.period_ms),
                    self.end_ms)
        self.last_ms = stamp
        return stamp


class _StartSync:
    """Link listener: the first clock report after the vehicle accepts DO_SET_MODE."""

    def __init__(self, link: MavlinkLink) -> None:
        self.link = link
        self.acked = False
        self.start_ms: int | None = None
        self.ready = threading.Event()

    def on_message(self, direction: str, msg: Any) -> None:
        if direction != "in" or self.ready.is_set():
            return
        if msg.get_srcSystem() != self.link.target_system:
            return
        mtype = msg.get_type()
        if mtype == "COMMAND_ACK":
            if int(msg.command) == MAV_CMD_DO_SET_MODE and int(msg.result) == 0:
                self.acked = True
        elif self.acked and mtype in CLOCK_MESSAGES:
            self.start_ms = int(msg.time_boot_ms)
            self.ready.set()


def ned_alignment(link: MavlinkLink, frame: LocalFrame, timeout_s: float = 5.0) -> np.ndarray:
    """Shift ``s`` (ENU, 3) with ``vehicle LOCAL_NED = enu_to_ned(p_enu - s)`` for ENU ``p``.

    Uses HOME_POSITION (its lat/lon/alt and its local x/y/z are the same point), asking for
    it with REQUEST_MESSAGE if none arrived yet; falls back to a GLOBAL_POSITION_INT /
    LOCAL_POSITION_NED pair. Differences below the 1e-7 degree quantisation (5 cm
    horizontally, 1 cm vertically) are snapped so an identical origin gives an exact shift.
    """
    tel = Telemetry(link)
    try:
        tel.wait_message("HOME_POSITION", min(timeout_s, 2.0), request_id=242)
        lat, lon, alt, ned = tel.home()
    except TelemetryError:
        gp = tel.wait_message("GLOBAL_POSITION_INT", timeout_s)
        lp = tel.wait_message("LOCAL_POSITION_NED", timeout_s)
        lat, lon, alt = gp.lat / 1e7, gp.lon / 1e7, gp.alt / 1e3
        ned = np.array([lp.x, lp.y, lp.z], dtype=float)
    x, y, z = frame.geodetic_to_enu(lat, lon, alt)
    p_enu = np.array([float(x), float(y), float(z)])
    # vehicle ENU with z_ref = 0: (east, north, -down)
    p_vehicle = np.array([ned[1], ned[0], -ned[2]])
    shift = p_enu - p_vehicle
    if np.hypot(shift[0], shift[1]) < 0.05:
        shift[:2] = 0.0
    if abs(shift[2] - frame.origin.alt_m) < 0.01:
        shift[2] = frame.origin.alt_m
    return shift


class OffboardStreamer:
    """Stream a trajectory as SET_POSITION_TARGET_LOCAL_NED, answer-driven by the vehicle clock.

    Parameters
    ----------
    link : MavlinkLink
    trajectory : qpsfly.dynamics.PiecewisePolynomial
        Reference in local ENU metres, t = 0 at the stream's start (before 0 it holds the
        start point, after its end the end point).
    ned_shift_enu_m : ndarray, shape (3,)
        From :func:`ned_alignment`.
    rate_hz : float
        Setpoints per second of vehicle time (>= 20 required by the contract).
    tail_s : float
        Vehicle seconds to keep sending the final (hold) setpoint after the trajectory ends.
    resend_wall_s : float
        Wall seconds without a new clock report after which the last setpoint is re-sent.

    Use :meth:`expect_mode_change` before commanding GUIDED, then :meth:`run`.
    """

    def __init__(self, link: MavlinkLink, trajectory, ned_shift_enu_m, *, rate_hz: float = 50.0,
                 tail_s: float = 2.0, resend_wall_s: float = 0.1) -> None:
        if not rate_hz >= 20.0:
            raise OffboardError(f"setpoint rate {rate_hz} Hz is below the required 20 Hz")
        self.link = link
        self.trajectory = trajectory
        self.shift = np.asarray(ned_shift_enu_m, dtype=float).reshape(3)
        self.period_ms = max(int(1000.0 // rate_hz), 1)
        self.tail_s = tail_s
        self.resend_wall_s = resend_wall_s
        self.setpoint_times_ms: list[int] = []
        self._sync: _StartSync | None = None

    @property
    def duration_s(self) -> float:
        return float(self.trajectory.t_end_s) + self.tail_s

    def setpoint_message(self, t_rel_s: float, time_boot_ms: int):
        """The SET_POSITION_TARGET_LOCAL_NED for reference time ``t_rel_s``."""
        ref = self.trajectory.evaluate(t_rel_s)  # (5, 3) ENU
        pos = enu_to_ned(ref[0] - self.shift)
        vel = enu_to_ned(ref[1])
        acc = enu_to_ned(ref[2])
        ts, tc = self.link.target_system, self.link.target_component
        return self.link.mav.set_position_target_local_ned_encode(
            int(time_boot_ms) & 0xFFFFFFFF, ts, tc, MAV_FRAME_LOCAL_NED, TYPE_MASK_POS_VEL_ACC,
            *pos, *vel, *acc, 0.0, 0.0)

    def expect_mode_change(self) -> None:
        """Take t = 0 from the first clock report after the next accepted DO_SET_MODE."""
        self.close()
        self._sync = _StartSync(self.link)
        self.link.add_listener(self._sync.on_message)

    def close(self) -> None:
        """Detach from the link (idempotent)."""
        if self._sync is not None:
            self.link.remove_listener(self._sync.on_message)
            self._sync = None

    def _start_time_ms(self, timeout_s: float) -> tuple[int, bool]:
        """t = 0: the first report after the mode change (see :meth:`expect_mode_change`)."""
        sync = self._sync
        if sync is not None:
            if sync.ready.wait(timeout_s) and sync.start_ms is not None:
                return sync.start_ms, True
            if not sync.acked:
                raise OffboardError("the vehicle did not accept the mode change "
                                    f"within {timeout_s:g} s")
        first = self.link.wait_vehicle_time(self.link.vehicle_time_ms or -1, timeout_s)
        if first is None:
            raise OffboardError("the vehicle reports no clock (no ATTITUDE/LOCAL_POSITION_NED)")
        return first, False

    def run(self, stop: threading.Event | None = None,
            on_setpoint: Callable[[float], None] | None = None,
            clock_timeout_s: float = 3.0) -> OffboardReport:
        """Stream until the trajectory (plus tail) is done in vehicle time, or ``stop``.

        ``on_setpoint(t_rel_s)`` is called after each new setpoint (progress display).
        Raises :class:`OffboardError` when the vehicle clock stops for ``clock_timeout_s``
        wall seconds.
        """
        wall0 = time.monotonic()
        try:
            t0_ms, synchronized = self._start_time_ms(clock_timeout_s)
        finally:
            self.close()
        pacer = SetpointPacer(t0_ms, t0_ms + round(self.duration_s * 1000.0), self.period_ms)
        last_msg = self._send(0.0, t0_ms, on_setpoint)
        seen_ms = t0_ms
        last_progress = time.monotonic()
        n_resent = 0
        while not pacer.done and (stop is None or not stop.is_set()):
            reported = self.link.wait_vehicle_time(seen_ms, self.resend_wall_s)
            if reported is None:
                if time.monotonic() - last_progress > clock_timeout_s:
                    raise OffboardError(
                        f"vehicle clock stopped for {clock_timeout_s:g} s during the stream")
                self.link.send(last_msg)  # lost on the way? a lockstepped vehicle waits
                n_resent += 1
                continue
            seen_ms, last_progress = reported, time.monotonic()
            stamp = pacer.answer(reported)
            if stamp is not None:
                last_msg = self._send((stamp - t0_ms) / 1000.0, stamp, on_setpoint)
        times = np.array(self.setpoint_times_ms, dtype=np.int64)
        duration = (times[-1] - times[0]) / 1000.0 if times.size > 1 else 0.0
        gaps = np.diff(times) / 1000.0 if times.size > 1 else np.zeros(1)
        return OffboardReport(
            n_setpoints=int(times.size),
            start_time_ms=int(t0_ms),
            duration_sim_s=float(duration),
            mean_rate_hz=float((times.size - 1) / duration) if duration > 0 else 0.0,
            max_gap_sim_s=float(gaps.max()),
            wall_s=time.monotonic() - wall0,
            n_resent=n_resent,
            synchronized=synchronized,
        )

    def _send(self, t_rel_s: float, stamp_ms: int, on_setpoint):
        msg = self.setpoint_message(t_rel_s, stamp_ms)
        self.link.send(msg)
        self.setpoint_times_ms.append(int(stamp_ms))
        if on_setpoint is not None:
            on_setpoint(t_rel_s)
        return msg
