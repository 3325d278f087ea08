"""Telemetry: typed snapshots of what the vehicle reports, and waiting helpers.

Everything here reads the latest messages a :class:`~qpsfly.mavlink.link.MavlinkLink` keeps;
positions come back in the local ENU frame of :mod:`qpsfly.frames` when a frame is given.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from qpsfly.errors import LinkError
from qpsfly.frames import LocalFrame, ned_to_enu
from qpsfly.mavlink.action import ActionClient, ActionError, mode_name
from qpsfly.mavlink.link import MavlinkLink, Subscription, wait_for
from qpsfly.protocol.enums import MAV_MODE_FLAG_SAFETY_ARMED, MissionState

__all__ = [
    "GlobalPosition",
    "LocalPosition",
    "MissionProgress",
    "MissionState",
    "Telemetry",
    "TelemetryError",
    "VehicleStatus",
    "status_text_line",
]



class TelemetryError(LinkError):
    """Expected telemetry did not arrive in time."""


@dataclass(frozen=True)
class MissionProgress:
    """MISSION_CURRENT: ``current_seq`` of ``total`` items, and the mission state."""

    current_seq: int
    total: int
    state: MissionState


@dataclass(frozen=True)
class LocalPosition:
    """LOCAL_POSITION_NED: vehicle time (ms), position and velocity in NED (m, m/s)."""

    time_boot_ms: int
    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray

    def position_enu_m(self, origin_alt_m: float) -> np.ndarray:
        """The position in local ENU (z AMSL) for a NED origin at ``origin_alt_m``."""
        return ned_to_enu(self.position_ned_m, origin_alt_m)


@dataclass(frozen=True)
class GlobalPosition:
    """GLOBAL_POSITION_INT: lat/lon degrees, AMSL and relative altitude in metres."""

    time_boot_ms: int
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    relative_alt_m: float

    def enu_m(self, frame: LocalFrame) -> np.ndarray:
        x, y, z = frame.geodetic_to_enu(self.lat_deg, self.lon_deg, self.alt_amsl_m)
        return np.array([float(x), float(y), float(z)])


@dataclass(frozen=True)
class VehicleStatus:
    """From HEARTBEAT: armed flag, ArduCopter mode name and number, MAV_STATE."""

    armed: bool
    mode: str
    custom_mode: int
    system_status: int


def status_text_line(msg) -> str:
    """``"<SEVERITY>: text"`` for a STATUSTEXT message."""
    names = {0: "EMERGENCY", 1: "ALERT", 2: "CRITICAL", 3: "ERROR", 4: "WARNING",
             5: "NOTICE", 6: "INFO", 7: "DEBUG"}
    return f"{names.get(int(msg.severity), str(msg.severity))}: {msg.text}"


class Telemetry:
    """Read-side helpers over a link."""

    def __init__(self, link: MavlinkLink) -> None:
        self.link = link

    # -- snapshots ----------------------------------------------------------------------
    def status(self) -> VehicleStatus | None:
        hb = self.link.latest("HEARTBEAT")
        if hb is None:
            return None
        return VehicleStatus(bool(hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED),
                             mode_name(hb.custom_mode), int(hb.custom_mode),
                             int(hb.system_status))

    def local_position(self) -> LocalPosition | None:
        m = self.link.latest("LOCAL_POSITION_NED")
        if m is None:
            return None
        return LocalPosition(int(m.time_boot_ms), np.array([m.x, m.y, m.z], dtype=float),
                             np.array([m.vx, m.vy, m.vz], dtype=float))

    def global_position(self) -> GlobalPosition | None:
        m = self.link.latest("GLOBAL_POSITION_INT")
        if m is None:
            return None
        return GlobalPosition(int(m.time_boot_ms), m.lat / 1e7, m.lon / 1e7, m.alt / 1e3,
                              m.relative_alt / 1e3)

    def mission_progress(self) -> MissionProgress | None:
        m = self.link.latest("MISSION_CURRENT")
        if m is None:
            return None
        state = int(getattr(m, "mission_state", 0) or 0)
        return MissionProgress(int(m.seq), int(getattr(m, "total", 0) or 0),
                               MissionState(state) if state in range(6)
                               else MissionState.UNKNOWN)

    def home(self):
        """HOME_POSITION as (lat_deg, lon_deg, alt_amsl_m, local NED (3,)) or None."""
        m = self.link.latest("HOME_POSITION")
        if m is None:
            return None
        return (m.latitude / 1e7, m.longitude / 1e7, m.altitude / 1e3,
                np.array([m.x, m.y, m.z], dtype=float))

    # -- subscriptions ------------------------------------------------------------------
    def status_texts(self) -> Subscription:
        """A subscription to STATUSTEXT (use :func:`status_text_line` on each message)."""
        return self.link.subscribe("STATUSTEXT")

    def mission_events(self) -> Subscription:
        """A subscription to MISSION_CURRENT and MISSION_ITEM_REACHED."""
        return self.link.subscribe("MISSION_CURRENT", "MISSION_ITEM_REACHED")

    def wait_item_reached(self, seq: int, timeout_s: float,
                          sub: Subscription | None = None) -> None:
        """Wait for MISSION_ITEM_REACHED(seq) (pass ``sub`` opened before the trigger)."""
        own = sub is None
        sub = sub or self.link.subscribe("MISSION_ITEM_REACHED")
        try:
            if wait_for(sub, lambda m: m.get_type() == "MISSION_ITEM_REACHED"
                        and m.seq == seq, timeout_s) is None:
                raise TelemetryError(f"mission item {seq} not reached within {timeout_s:g} s")
        finally:
            if own:
                sub.close()

    # -- waiting ------------------------------------------------------------------------
    def wait_until(self, predicate: Callable[[], bool], timeout_s: float, what: str,
                   poll_s: float = 0.01) -> None:
        """Poll ``predicate`` until true; :class:`TelemetryError` naming ``what`` on timeout."""
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                raise TelemetryError(f"timed out after {timeout_s:g} s waiting for {what}")
            time.sleep(poll_s)

    def wait_message(self, msg_type: str, timeout_s: float, request_id: int | None = None):
        """The latest ``msg_type``, waiting (and asking with REQUEST_MESSAGE) if none yet."""
        deadline = time.monotonic() + timeout_s
        asked = request_id is None
        while True:
            msg = self.link.latest(msg_type)
            if msg is not None:
                return msg
            if not asked:
                try:
                    ActionClient(self.link, max_retries=2).request_message(request_id)
                except ActionError:
                    pass
                asked = True
            if time.monotonic() > deadline:
                raise TelemetryError(f"no {msg_type} from the vehicle within {timeout_s:g} s")
            time.sleep(0.02)
