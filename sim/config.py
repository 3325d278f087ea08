"""SITL configuration: one frozen value built from the command line (or by tests directly).

Signing key files (``--signing-key FILE``)
------------------------------------------
The MAVLink 2 secret key is 32 bytes. The file may hold

* exactly 32 raw bytes;
* 64 hexadecimal characters (whitespace around them ignored);
* anything else: a passphrase (one line, surrounding whitespace stripped), hashed with
  SHA-256 to 32 bytes -- the same derivation as MAVProxy's ``signing setup PASSPHRASE``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from qpsfly.errors import QpsflyError
from qpsfly.frames import GeoPoint

__all__ = [
    "DEFAULT_HOME",
    "SitlConfig",
    "SitlError",
    "parse_home",
    "parse_output",
    "parse_speedup",
]

#: Home without a mission or ``--home``: the paper's mission start (UA campus, Table 3).
DEFAULT_HOME = GeoPoint(32.2318344, -110.9543101, 753.0)


class SitlError(QpsflyError):
    """The SITL vehicle cannot start or run: bad option, unreadable key, socket trouble."""


def parse_home(text: str) -> GeoPoint:
    """``"LAT,LON,ALT"`` (degrees, degrees, metres AMSL) -> GeoPoint."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 3:
        raise SitlError(f"--home {text!r}: expected LAT,LON,ALT")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise SitlError(f"--home {text!r}: LAT,LON,ALT must be numbers") from None
    try:
        return GeoPoint(lat, lon, alt)
    except QpsflyError as exc:
        raise SitlError(f"--home {text!r}: {exc}") from None


def parse_wind(text: str) -> tuple[float, float, float]:
    """``"E,N,U"`` (the air's ENU velocity, m/s) -> a tuple."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise SitlError(f"--wind {text!r}: E,N,U must be numbers (m/s)") from None
    if len(values) != 3:
        raise SitlError(f"--wind {text!r}: expected E,N,U (m/s)")
    return values  # type: ignore[return-value]


def parse_output(url: str) -> tuple[str, int]:
    """``udp:HOST:PORT`` / ``udpout:HOST:PORT`` / ``HOST:PORT`` -> (host, port)."""
    text = str(url).strip()
    for prefix in ("udpout:", "udp:"):
        if text.startswith(prefix):
            text = text[len(prefix):]
            break
    else:
        if text.count(":") != 1:
            raise SitlError(f"--out {url!r}: expected udp:HOST:PORT")
    host, sep, port_text = text.rpartition(":")
    if not sep or not host:
        raise SitlError(f"--out {url!r}: expected udp:HOST:PORT")
    try:
        port = int(port_text)
    except ValueError:
        raise SitlError(f"--out {url!r}: port {port_text!r} is not an integer") from None
    if not 1 <= port <= 65535:
        raise SitlError(f"--out {url!r}: port {port} outside 1..65535")
    return host, port


def parse_speedup(text: str) -> float:
    """``"max"`` -> inf, else a positive finite factor of real time."""
    if str(text).strip().lower() == "max":
        return math.inf
    try:
        value = float(text)
    except ValueError:
        raise SitlError(f"--speedup {text!r}: expected a number or 'max'") from None
    if not (math.isfinite(value) and value > 0):
        raise SitlError(f"--speedup {text!r}: must be > 0 (or 'max')")
    return value


@dataclass(frozen=True)
class SitlConfig:
    """Everything the SITL vehicle needs to run.

    Attributes
    ----------
    mission_path : Path or None
        ``--mission`` TOML: vehicle parameters, safety limits, home (its start), LOCAL_NED
        origin (its origin), terrain for the log.
    home : GeoPoint or None
        ``--home``; default the mission's start, else :data:`DEFAULT_HOME`.
    outputs : tuple of (host, port)
        Where telemetry goes (every output also may send commands).
    sysid : int
        MAVLink system id (component is always 1, MAV_COMP_ID_AUTOPILOT1).
    speedup : float
        Sim seconds per wall second; ``math.inf`` = as fast as possible.
    log_path : Path or None
        MCAP flight log.
    signing_key : bytes or None
        32-byte MAVLink 2 secret key; when set, outgoing messages are signed and
        state-changing incoming messages must be signed.
    gcs_timeout_s : float
        GCS heartbeat-loss failsafe, wall seconds (0 disables); armed by the first GCS
        heartbeat.
    failsafe_loiter_s : float
        Sim seconds the GCS failsafe loiters before it lands.
    offboard_timeout_s : float
        A feed-forward setpoint stream with a gap longer than this (sim time; the vehicle
        waits for the stream, see :mod:`sim.vehicle`) fails safe to LOITER.
    seed : int
        Seeds the vehicle's numpy Generator (the gusts); recorded in the log.
    wind_m_s, gust_std_m_s, drag_n_s_m : optional
        ``--wind``, ``--gust``, ``--drag``: override the mission's ``[environment]``.
    disturbance_observer_rad_s : float, optional
        ``--disturbance-observer``: overrides ``[timing] disturbance_observer_rad_s``.
    duration_s : float or None
        Stop after this much sim time.
    chunk_s : float
        Physics chunk: sim time advanced between I/O polls (also the log sample period).
    stream_wall_cap_hz : float
        Upper bound on each telemetry stream's wall-clock send rate.
    default_speed_m_s : float
        Peak speed for legs without a DO_CHANGE_SPEED item (see :mod:`sim.references`).
    bind_host : str
        Local address of the vehicle's UDP socket.
    foxglove_port : int or None
        ``--foxglove [PORT]``: serve the flight live on a Foxglove WebSocket at
        ``ws://127.0.0.1:PORT`` (0 = any free port; :mod:`qpsfly.telemetry.live`).
    command : str
        The command line, for the log metadata.
    """

    mission_path: Path | None = None
    home: GeoPoint | None = None
    outputs: tuple[tuple[str, int], ...] = (("127.0.0.1", 14550),)
    sysid: int = 1
    speedup: float = 1.0
    log_path: Path | None = None
    signing_key: bytes | None = field(default=None, repr=False)
    gcs_timeout_s: float = 5.0
    failsafe_loiter_s: float = 5.0
    offboard_timeout_s: float = 0.5
    seed: int = 0
    wind_m_s: tuple[float, float, float] | None = None
    gust_std_m_s: float | None = None
    drag_n_s_m: float | None = None
    disturbance_observer_rad_s: float | None = None
    duration_s: float | None = None
    chunk_s: float = 0.02
    stream_wall_cap_hz: float = 50.0
    default_speed_m_s: float = 2.0
    bind_host: str = "0.0.0.0"
    foxglove_port: int | None = None
    command: str = ""

    def __post_init__(self) -> None:
        if not 1 <= int(self.sysid) <= 255:
            raise SitlError(f"--sysid {self.sysid}: must be 1..255")
        if not (self.speedup > 0):
            raise SitlError(f"--speedup {self.speedup!r}: must be > 0")
        if not self.outputs:
            raise SitlError("need at least one --out")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise SitlError("signing key must be 32 bytes")
        for name in ("gcs_timeout_s", "failsafe_loiter_s", "offboard_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise SitlError(f"{name} must be finite and >= 0, got {v!r}")
        if self.duration_s is not None and not (
            math.isfinite(self.duration_s) and self.duration_s > 0
        ):
            raise SitlError(f"--duration {self.duration_s!r}: must be > 0")
        if self.wind_m_s is not None and (len(self.wind_m_s) != 3 or not all(
                math.isfinite(w) and abs(w) <= 100 for w in self.wind_m_s)):
            raise SitlError(f"--wind {self.wind_m_s!r}: need E,N,U within +-100 m/s")
        for flag, v, hi in (("--gust", self.gust_std_m_s, 50.0), ("--drag", self.drag_n_s_m, 100.0),
                            ("--disturbance-observer", self.disturbance_observer_rad_s, 100.0)):
            if v is not None and not (math.isfinite(v) and 0 <= v <= hi):
                raise SitlError(f"{flag} {v!r}: must be in [0, {hi:g}]")
        if not (0.001 <= self.chunk_s <= 0.1):
            raise SitlError(f"chunk_s {self.chunk_s!r} outside [0.001, 0.1] s")
        if self.foxglove_port is not None and (
                isinstance(self.foxglove_port, bool) or not isinstance(self.foxglove_port, int)
                or not 0 <= self.foxglove_port <= 65535):
            raise SitlError(f"--foxglove {self.foxglove_port!r}: port must be 0..65535")
        if not (self.stream_wall_cap_hz > 0):
            raise SitlError("stream_wall_cap_hz must be > 0")
        if not (math.isfinite(self.default_speed_m_s) and self.default_speed_m_s > 0):
            raise SitlError("default_speed_m_s must be > 0")

    @property
    def max_speed(self) -> bool:
        """True for ``--speedup max``."""
        return math.isinf(self.speedup)
