"""Offboard (GUIDED) flight: stream a plan's sigma_3 trajectory as position targets.

The vehicle may run faster than real time, so the stream is paced by the **vehicle's clock**,
never by the wall clock: every ``time_boot_ms`` the vehicle reports (ATTITUDE,
LOCAL_POSITION_NED, GLOBAL_POSITION_INT, SYSTEM_TIME, ...) updates a :class:`VehicleClock`,
which also estimates the vehicle's speed-up (vehicle ms per wall second) so that between
reports it can *predict* the vehicle time (never more than ``max_lead_ms`` past the last
report). A setpoint is due every ``1 / rate_hz`` of vehicle time; each one carries the
reference position, velocity and acceleration (feed-forward) at the predicted vehicle time
``t`` as SET_POSITION_TARGET_LOCAL_NED with type_mask :data:`TYPE_MASK_POS_VEL_ACC`, and
``time_boot_ms = t``. The reference clock starts at the vehicle time of the first setpoint.

Frames: the plan is in local ENU (z AMSL) of its origin; the vehicle's LOCAL_NED origin may
be another point (the SITL uses its mission origin, or home). :func:`ned_alignment` finds the
shift from HOME_POSITION (geodetic and local coordinates of the same point).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from qpsfly.errors import LinkError
from qpsfly.frames import LocalFrame, enu_to_ned
from qpsfly.mavlink.link import MavlinkLink

__all__ = [
    "TYPE_MASK_POS_VEL_ACC",
    "OffboardError",
    "OffboardReport",
    "OffboardStreamer",
    "VehicleClock",
    "ned_alignment",
]

#: type_mask: bits set = ignore. Use position (0-2), velocity (3-5), acceleration (6-8);
#: ignore yaw (10) and yaw rate (11): the vehicle keeps its heading.
TYPE_MASK_POS_VEL_ACC = (1 << 10) | (1 << 11)
MAV_FRAME_LOCAL_NED = 1


class OffboardError(LinkError):
    """The setpoint stream cannot start or the vehicle stopped reporting its clock."""


@dataclass(frozen=True)
class OffboardReport:
    """What a stream did.

    Attributes
    ----------
    n_setpoints : int
    start_time_ms : int
        Vehicle time of the first setpoint (= the reference's t = 0).
    duration_sim_s : float
        Vehicle seconds from the first to the last setpoint.
    mean_rate_hz : float
        Setpoints per vehicle second.
    max_gap_sim_s : float
        Largest vehicle-time gap between consecutive setpoints.
    wall_s : float
        Wall seconds the stream took.
    """

    n_setpoints: int
    start_time_ms: int
    duration_sim_s: float
    mean_rate_hz: float
    max_gap_sim_s: float
    wall_s: float


class VehicleClock:
    """The vehicle's time, observed through the link and predicted between reports.

    Each clock report is a vehicle time ``m_i`` that *arrived* at wall time ``w_i``; transit
    and our own scheduling only ever delay arrivals, so over a window of recent reports the
    vehicle clock is described by an upper envelope ``m(w) = r w + P80_i(m_i - r w_i)``, with
    ``r`` (vehicle ms per wall s, the speed-up) the slope across the window: a report that
    reached us late does not drag the prediction back, and the 80th percentile (rather than
    the maximum) keeps a vehicle that advances in bursts from pulling it ahead. Predictions never run
    more than ``max_lead_ms`` past the last report, so a stalled vehicle is not outrun.

    Parameters
    ----------
    link : MavlinkLink
    max_lead_ms : int, optional
        Cap on the prediction past the last report; default 1.5x the median interval between
        reports (at least 10 ms).
    window_s : float
        Wall seconds of reports the estimate uses.
    """

    def __init__(self, link: MavlinkLink, *, max_lead_ms: int | None = None,
                 window_s: float = 2.0) -> None:
        self.link = link
        self.fixed_lead_ms = max_lead_ms
        self.window_s = window_s
        self.envelope_percentile = 80.0
        self._samples: list[tuple[float, int]] = []  # (wall monotonic at arrival, vehicle ms)
        self.speedup = 1.0

    def observe(self) -> int | None:
        """Record the latest report; returns the reported vehicle time (ms) or None."""
        sample = self.link.vehicle_clock_sample
        if sample is None:
            return None
        received, t_ms = sample
        if not self._samples or t_ms > self._samples[-1][1]:
            self._samples.append((received, t_ms))
            while len(self._samples) > 3 and received - self._samples[0][0] > self.window_s:
                self._samples.pop(0)
            (w0, m0), (w1, m1) = self._samples[0], self._samples[-1]
            if w1 - w0 > 0.05:
                self.speedup = max((m1 - m0) / 1000.0 / (w1 - w0), 1e-3)
        return t_ms

    @property
    def max_lead_ms(self) -> float:
        if self.fixed_lead_ms is not None:
            return float(self.fixed_lead_ms)
        if len(self._samples) < 3:
            return 50.0
        steps = np.diff([m for _, m in self._samples])
        return max(10.0, 1.5 * float(np.median(steps)))

    def predict_ms(self) -> int | None:
        """Predicted vehicle time now (ms), or None before any report."""
        self.observe()
        if not self._samples:
            return None
        rate = self.speedup * 1000.0  # vehicle ms per wall s
        w = np.array([s[0] for s in self._samples])
        m = np.array([s[1] for s in self._samples], dtype=float)
        now = time.monotonic()
        envelope = rate * now + float(np.percentile(m - rate * w, self.envelope_percentile))
        last = m[-1]
        return int(min(max(envelope, last), last + self.max_lead_ms))

    def sleep_until(self, vehicle_ms: int, max_wall_s: float = 0.05) -> None:
        """Wait until the predicted vehicle time reaches ``vehicle_ms`` (or a clock report)."""
        now_ms = self.predict_ms()
        if now_ms is None or now_ms >= vehicle_ms:
            return
        wait_s = min((vehicle_ms - now_ms) / 1000.0 / self.speedup, max_wall_s)
        last = self.link.vehicle_time_ms or 0
        self.link.wait_vehicle_time(last, max(wait_s, 0.0))


def ned_alignment(link: MavlinkLink, frame: LocalFrame, timeout_s: float = 5.0) -> np.ndarray:
    """Shift ``s`` (ENU, 3) with ``vehicle LOCAL_NED = enu_to_ned(p_enu - s)`` for ENU ``p``.

    Uses HOME_POSITION (its lat/lon/alt and its local x/y/z are the same point), asking for
    it with REQUEST_MESSAGE if none arrived yet; falls back to a GLOBAL_POSITION_INT /
    LOCAL_POSITION_NED pair. Differences below the 1e-7 degree quantisation (5 cm
    horizontally, 1 cm vertically) are snapped so an identical origin gives an exact shift.
    """
    from qpsfly.mavlink.telemetry import Telemetry, TelemetryError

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
    """Stream a trajectory as SET_POSITION_TARGET_LOCAL_NED paced by the vehicle clock.

    Parameters
    ----------
    link : MavlinkLink
    trajectory : qpsfly.dynamics.PiecewisePolynomial
        Reference in local ENU metres, t = 0 at the stream's start.
    ned_shift_enu_m : ndarray, shape (3,)
        From :func:`ned_alignment`.
    rate_hz : float
        Setpoints per second of vehicle time (>= 20 required by the contract).
    tail_s : float
        Vehicle seconds to keep sending the final (hold) setpoint after the trajectory ends.
    """

    def __init__(self, link: MavlinkLink, trajectory, ned_shift_enu_m, *, rate_hz: float = 50.0,
                 tail_s: float = 2.0) -> None:
        if not rate_hz >= 20.0:
            raise OffboardError(f"setpoint rate {rate_hz} Hz is below the required 20 Hz")
        self.link = link
        self.trajectory = trajectory
        self.shift = np.asarray(ned_shift_enu_m, dtype=float).reshape(3)
        self.period_ms = max(round(1000.0 / rate_hz), 1)
        self.tail_s = tail_s
        self.clock = VehicleClock(link)
        self.setpoint_times_ms: list[int] = []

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

    def prime(self, n: int = 3) -> int:
        """Send ``n`` setpoints at the reference start (t = 0) before a mode switch."""
        t_ms = self.clock.predict_ms() or 0
        for _ in range(n):
            self.link.send(self.setpoint_message(0.0, t_ms))
        return t_ms

    def run(self, stop: threading.Event | None = None,
            on_setpoint: Callable[[float], None] | None = None,
            clock_timeout_s: float = 3.0) -> OffboardReport:
        """Stream until the trajectory (plus tail) is done in vehicle time, or ``stop``.

        ``on_setpoint(t_rel_s)`` is called after each send (progress display).
        Raises :class:`OffboardError` when the vehicle clock stops for ``clock_timeout_s``
        wall seconds.
        """
        wall0 = time.monotonic()
        first = self.link.wait_vehicle_time(-1, clock_timeout_s)
        if first is None:
            raise OffboardError("the vehicle reports no clock (no ATTITUDE/LOCAL_POSITION_NED)")
        self.clock.observe()
        t0_ms = self.clock.predict_ms()
        next_ms = t0_ms
        end_ms = t0_ms + round(self.duration_s * 1000.0)
        last_report_wall = time.monotonic()
        last_reported = self.link.vehicle_time_ms
        while stop is None or not stop.is_set():
            self.clock.sleep_until(next_ms)
            now_ms = self.clock.predict_ms()
            reported = self.link.vehicle_time_ms
            if reported != last_reported:
                last_reported, last_report_wall = reported, time.monotonic()
            elif time.monotonic() - last_report_wall > clock_timeout_s:
                raise OffboardError(
                    f"vehicle clock stopped for {clock_timeout_s:g} s during the stream")
            if now_ms < next_ms:
                continue
            t_ms = min(now_ms, end_ms)
            self.link.send(self.setpoint_message((t_ms - t0_ms) / 1000.0, t_ms))
            self.setpoint_times_ms.append(t_ms)
            if on_setpoint is not None:
                on_setpoint((t_ms - t0_ms) / 1000.0)
            if t_ms >= end_ms:
                break
            next_ms = t_ms + self.period_ms  # a late send never causes a burst of catch-ups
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
        )
