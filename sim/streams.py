"""Telemetry: which messages stream, how often, and how each one is built.

Rates
-----
Most streams are timed in **sim** time (``10 Hz`` means every 0.1 s of simulated time, so a
log at ``--speedup 10`` sees the same density as in real time), but no stream is sent more
often than ``wall_cap_hz`` of **wall** time (default 50 Hz), so ``--speedup max`` does not
flood the loopback. HEARTBEAT (fixed 1 Hz), SYS_STATUS, SYSTEM_TIME, MISSION_CURRENT and
HOME_POSITION are timed in wall time: ground stations time out on them in wall time.
SET_MESSAGE_INTERVAL changes any of them (interval -1 disables, 0 restores the default);
REQUEST_DATA_STREAM changes the groups ArduPilot puts them in (HEARTBEAT and
MISSION_CURRENT excepted).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from qpsfly.frames import LocalFrame, deg_to_e7, enu_to_ned

__all__ = [
    "DATA_STREAM_GROUPS",
    "STREAMS",
    "StreamScheduler",
    "StreamSpec",
    "TelemetrySnapshot",
    "build_message",
    "rad_s_to_rpm",
]


@dataclass(frozen=True)
class StreamSpec:
    """One periodic message: ``default_hz`` (0 = only on request) in ``clock`` time."""

    name: str
    msg_id: int
    default_hz: float
    clock: str  # "sim" or "wall"


STREAMS: tuple[StreamSpec, ...] = (
    StreamSpec("SYS_STATUS", mavlink.MAVLINK_MSG_ID_SYS_STATUS, 1.0, "wall"),
    StreamSpec("SYSTEM_TIME", mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 1.0, "wall"),
    StreamSpec("MISSION_CURRENT", mavlink.MAVLINK_MSG_ID_MISSION_CURRENT, 1.0, "wall"),
    StreamSpec("HOME_POSITION", mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0.2, "wall"),
    StreamSpec("ATTITUDE", mavlink.MAVLINK_MSG_ID_ATTITUDE, 10.0, "sim"),
    StreamSpec("LOCAL_POSITION_NED", mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10.0, "sim"),
    StreamSpec("GLOBAL_POSITION_INT", mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10.0, "sim"),
    StreamSpec("GPS_RAW_INT", mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, 5.0, "sim"),
    StreamSpec("VFR_HUD", mavlink.MAVLINK_MSG_ID_VFR_HUD, 4.0, "sim"),
    StreamSpec("EXTENDED_SYS_STATE", mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2.0, "sim"),
    StreamSpec("ESC_TELEMETRY_1_TO_4", mavlink.MAVLINK_MSG_ID_ESC_TELEMETRY_1_TO_4, 4.0, "sim"),
    StreamSpec("SERVO_OUTPUT_RAW", mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 4.0, "sim"),
    StreamSpec(
        "POSITION_TARGET_LOCAL_NED", mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, 10.0, "sim"
    ),
)
_BY_ID = {s.msg_id: s for s in STREAMS}

#: REQUEST_DATA_STREAM stream id -> message names (ArduPilot's grouping).
DATA_STREAM_GROUPS: dict[int, tuple[str, ...]] = {
    mavlink.MAV_DATA_STREAM_RAW_SENSORS: ("GPS_RAW_INT",),
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (
        "SYS_STATUS", "GPS_RAW_INT", "POSITION_TARGET_LOCAL_NED",
    ),
    mavlink.MAV_DATA_STREAM_RC_CHANNELS: ("SERVO_OUTPUT_RAW",),
    mavlink.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mavlink.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    mavlink.MAV_DATA_STREAM_EXTRA3: ("EXTENDED_SYS_STATE", "ESC_TELEMETRY_1_TO_4"),
}
_ALL_GROUPED = tuple(sorted({n for names in DATA_STREAM_GROUPS.values() for n in names}))


def rad_s_to_rpm(omega_rad_s):
    """Rotor speed rad/s -> revolutions per minute."""
    return np.asarray(omega_rad_s, dtype=float) * (60.0 / (2.0 * math.pi))


class StreamScheduler:
    """Per-stream intervals and next-due times in sim or wall time, with a wall-rate cap.

    Parameters
    ----------
    wall_cap_hz : float
        Largest wall-clock send rate of any one stream.
    """

    def __init__(self, wall_cap_hz: float = 50.0):
        # 20 % tolerance: chunk timing jitter must not halve a stream sent at the cap
        self.wall_min_gap_s = 0.8 / float(wall_cap_hz)
        self.interval_s: dict[str, float | None] = {
            s.name: (1.0 / s.default_hz if s.default_hz > 0 else None) for s in STREAMS
        }
        self._next: dict[str, float] = {s.name: -math.inf for s in STREAMS}
        self._last_wall: dict[str, float] = {s.name: -math.inf for s in STREAMS}
        # nothing is due while sim < _quiet_sim and wall < _quiet_wall, or wall <
        # _quiet_gap (every stream within its wall cap): the loop asks after every chunk
        self._quiet_sim = self._quiet_wall = self._quiet_gap = -math.inf

    @staticmethod
    def spec_for_id(msg_id: int) -> StreamSpec | None:
        return _BY_ID.get(int(msg_id))

    def set_interval(self, msg_id: int, interval_us: float) -> bool:
        """SET_MESSAGE_INTERVAL semantics; False when ``msg_id`` is not a stream here."""
        spec = _BY_ID.get(int(msg_id))
        if spec is None or not math.isfinite(interval_us):
            return False
        if interval_us < 0:
            self.interval_s[spec.name] = None
        elif interval_us == 0:
            self.interval_s[spec.name] = 1.0 / spec.default_hz if spec.default_hz > 0 else None
        else:
            self.interval_s[spec.name] = max(float(interval_us) * 1e-6, 1e-3)
        self._next[spec.name] = -math.inf
        self._quiet_sim = self._quiet_wall = self._quiet_gap = -math.inf
        return True

    def interval_us(self, msg_id: int) -> int | None:
        """Current interval (us, -1 disabled) or None for an unknown stream."""
        spec = _BY_ID.get(int(msg_id))
        if spec is None:
            return None
        iv = self.interval_s[spec.name]
        return -1 if iv is None else round(iv * 1e6)

    def request_data_stream(self, stream_id: int, rate_hz: float, start: bool) -> None:
        """REQUEST_DATA_STREAM: set the rate of a group (stream_id 0 = all groups)."""
        names = _ALL_GROUPED if stream_id == mavlink.MAV_DATA_STREAM_ALL else (
            DATA_STREAM_GROUPS.get(int(stream_id), ())
        )
        for name in names:
            if not start or not (math.isfinite(rate_hz) and rate_hz > 0):
                self.interval_s[name] = None
            else:
                self.interval_s[name] = 1.0 / min(float(rate_hz), 1000.0)
            self._next[name] = -math.inf
        self._quiet_sim = self._quiet_wall = self._quiet_gap = -math.inf

    def due(self, sim_s: float, wall_s: float) -> list[str]:
        """Names of the streams to send now; marks them sent."""
        if wall_s < self._quiet_gap or (sim_s < self._quiet_sim and wall_s < self._quiet_wall):
            return []
        out = []
        quiet_sim = quiet_wall = quiet_gap = math.inf
        for spec in STREAMS:
            name = spec.name
            iv = self.interval_s[name]
            if iv is None:
                continue
            sim_clock = spec.clock == "sim"
            now = sim_s if sim_clock else wall_s
            if now >= self._next[name] and wall_s - self._last_wall[name] >= (
                self.wall_min_gap_s
            ):
                nxt = self._next[name] + iv
                self._next[name] = nxt if nxt > now else now + iv
                self._last_wall[name] = wall_s
                out.append(name)
            # the earliest this stream can be due again
            quiet_gap = min(quiet_gap, self._last_wall[name] + self.wall_min_gap_s)
            if sim_clock:
                quiet_sim = min(quiet_sim, self._next[name])
            else:
                quiet_wall = min(quiet_wall, self._next[name])
        self._quiet_sim, self._quiet_wall, self._quiet_gap = quiet_sim, quiet_wall, quiet_gap
        return out


@dataclass(frozen=True)
class TelemetrySnapshot:
    """What telemetry messages are built from (one instant of the vehicle).

    Attributes use the local ENU frame (z AMSL) and body FLU axes of qpsfly.dynamics; the
    builders convert to MAVLink's NED / FRD conventions.
    """

    time_boot_ms: int
    frame: LocalFrame
    position_m: np.ndarray  # (3,) ENU
    velocity_m_s: np.ndarray  # (3,) ENU
    euler_rad: np.ndarray  # (3,) phi, theta, psi (ENU/FLU, 3-2-1)
    omega_body_rad_s: np.ndarray  # (3,) FLU
    rotor_speed_rad_s: np.ndarray  # (4,)
    rotor_speed_max_rad_s: float
    thrust_n: float
    weight_n: float
    home_m: np.ndarray  # (3,) ENU
    home_geo: tuple[float, float, float]
    armed: bool
    on_ground: bool
    landed_state: int
    custom_mode: int
    system_status: int
    sensors_health: int
    mission_seq: int
    mission_total: int
    mission_state: int
    in_auto: bool
    target_frame: int
    target_type_mask: int
    target_position_ned: np.ndarray
    target_velocity_ned: np.ndarray
    target_accel_ned: np.ndarray

    @cached_property
    def geo_e7(self) -> tuple[int, int, float]:
        """Latitude and longitude (degrees * 1e7) and AMSL altitude (m) of the position;
        computed once for the messages of a burst that report it."""
        p = self.position_m
        lat, lon, alt = self.frame.enu_to_geodetic(p[0], p[1], p[2])
        return int(deg_to_e7(float(lat))), int(deg_to_e7(float(lon))), float(alt)


#: SYS_STATUS sensor bits this vehicle reports as present and enabled.
SENSORS_PRESENT = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)


def _heading_cdeg(psi_rad: float) -> int:
    """ENU yaw (from east, counter-clockwise) -> compass heading, centidegrees 0..35999."""
    return round(math.degrees(math.pi / 2 - psi_rad) % 360.0 * 100) % 36000


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _i16(v: float) -> int:
    return int(max(-32768, min(32767, round(v))))


def build_message(name: str, snap: TelemetrySnapshot):
    """The pymavlink message ``name`` for this snapshot (None if nothing to send)."""
    t_ms = snap.time_boot_ms & 0xFFFFFFFF
    if name == "SYS_STATUS":
        return mavlink.MAVLink_sys_status_message(
            SENSORS_PRESENT, SENSORS_PRESENT, snap.sensors_health, 100, 12600, 100, 100,
            0, 0, 0, 0, 0, 0,
        )
    if name == "SYSTEM_TIME":
        return mavlink.MAVLink_system_time_message(0, t_ms)
    if name == "MISSION_CURRENT":
        return mavlink.MAVLink_mission_current_message(
            snap.mission_seq, snap.mission_total, snap.mission_state, 1 if snap.in_auto else 0
        )
    if name == "HOME_POSITION":
        lat, lon, alt = snap.home_geo
        ned = snap.frame.enu_to_local_ned(snap.home_m)
        return mavlink.MAVLink_home_position_message(
            int(deg_to_e7(lat)), int(deg_to_e7(lon)), round(alt * 1000),
            float(ned[0]), float(ned[1]), float(ned[2]), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            snap.time_boot_ms * 1000,
        )
    if name == "ATTITUDE":
        phi, theta, psi = (float(a) for a in snap.euler_rad)
        p, q, r = (float(w) for w in snap.omega_body_rad_s)
        # FLU/ENU -> FRD/NED: roll same, pitch and yaw rate negated, yaw from north
        return mavlink.MAVLink_attitude_message(
            t_ms, phi, -theta, _wrap_pi(math.pi / 2 - psi), p, -q, -r
        )
    if name == "LOCAL_POSITION_NED":
        ned = snap.frame.enu_to_local_ned(snap.position_m)
        vel = enu_to_ned(snap.velocity_m_s)
        return mavlink.MAVLink_local_position_ned_message(
            t_ms, float(ned[0]), float(ned[1]), float(ned[2]),
            float(vel[0]), float(vel[1]), float(vel[2]),
        )
    if name == "GLOBAL_POSITION_INT":
        lat, lon, alt = snap.geo_e7
        vel = enu_to_ned(snap.velocity_m_s)
        return mavlink.MAVLink_global_position_int_message(
            t_ms, lat, lon, round(alt * 1000),
            round((alt - snap.home_geo[2]) * 1000),
            _i16(vel[0] * 100), _i16(vel[1] * 100), _i16(vel[2] * 100),
            _heading_cdeg(float(snap.euler_rad[2])),
        )
    if name == "GPS_RAW_INT":
        lat, lon, alt = snap.geo_e7
        v = snap.velocity_m_s
        ground_speed = math.hypot(v[0], v[1])
        cog = round(math.degrees(math.atan2(v[0], v[1])) % 360.0 * 100) % 36000
        return mavlink.MAVLink_gps_raw_int_message(
            snap.time_boot_ms * 1000, mavlink.GPS_FIX_TYPE_3D_FIX, lat, lon,
            round(alt * 1000), 80, 120, round(ground_speed * 100) & 0xFFFF,
            cog if ground_speed > 0.05 else 65535, 16,
        )
    if name == "VFR_HUD":
        v = snap.velocity_m_s
        speed = float(math.hypot(v[0], v[1]))
        throttle = round(100.0 * min(snap.thrust_n / max(snap.weight_n * 2.0, 1e-9), 1.0))
        return mavlink.MAVLink_vfr_hud_message(
            speed, speed, _heading_cdeg(float(snap.euler_rad[2])) // 100, max(throttle, 0),
            float(snap.position_m[2]), float(v[2]),
        )
    if name == "EXTENDED_SYS_STATE":
        return mavlink.MAVLink_extended_sys_state_message(
            mavlink.MAV_VTOL_STATE_UNDEFINED, snap.landed_state
        )
    if name == "ESC_TELEMETRY_1_TO_4":
        rpm = [int(min(max(r, 0.0), 65535.0)) for r in rad_s_to_rpm(snap.rotor_speed_rad_s)]
        return mavlink.MAVLink_esc_telemetry_1_to_4_message(
            [25, 25, 25, 25], [1260, 1260, 1260, 1260], [0, 0, 0, 0], [0, 0, 0, 0], rpm,
            [0, 0, 0, 0],
        )
    if name == "SERVO_OUTPUT_RAW":
        smax = snap.rotor_speed_max_rad_s
        pwm = [round(1000 + 1000 * min(max(float(s) / smax, 0.0), 1.0))
               for s in snap.rotor_speed_rad_s] + [0] * 4
        return mavlink.MAVLink_servo_output_raw_message(
            (snap.time_boot_ms * 1000) & 0xFFFFFFFF, 0, *pwm
        )
    if name == "POSITION_TARGET_LOCAL_NED":
        if snap.custom_mode != 4:  # GUIDED only
            return None
        p, v, a = snap.target_position_ned, snap.target_velocity_ned, snap.target_accel_ned
        return mavlink.MAVLink_position_target_local_ned_message(
            t_ms, snap.target_frame, snap.target_type_mask,
            float(p[0]), float(p[1]), float(p[2]), float(v[0]), float(v[1]), float(v[2]),
            float(a[0]), float(a[1]), float(a[2]), 0.0, 0.0,
        )
    raise KeyError(name)
