"""MavlinkLink: the ground side's one MAVLink connection (the only place with sockets here).

A :class:`MavlinkLink` wraps a pymavlink ``mavutil`` connection and runs two daemon threads:

* a **reader** that parses everything arriving, keeps the latest message of each type from
  the target vehicle, tracks the vehicle's clock (``time_boot_ms``), and hands messages to
  subscriptions (:meth:`MavlinkLink.subscribe`) and listeners (loggers);
* a **heartbeat** sender: HEARTBEAT (type GCS) at 1 Hz of wall-clock time, so the vehicle's
  GCS-loss failsafe stays quiet whatever the simulation speed-up.

The protocol modules (:mod:`.mission`, :mod:`.action`, :mod:`.offboard`, :mod:`.telemetry`)
build messages with :attr:`MavlinkLink.mav` and send them with :meth:`MavlinkLink.send`.

Signing key files are read by :func:`qpsfly.protocol.signing.read_signing_key`, the same
rules as the SITL's ``--signing-key``.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

# qpsfly.mavlink's __init__ has selected MAVLink 2 (qpsfly.protocol) before this loads.
from pymavlink import mavutil

from qpsfly.errors import LinkError

__all__ = [
    "DEFAULT_URL",
    "GCS_COMPONENT_ID",
    "GCS_SYSTEM_ID",
    "LinkConnectionError",
    "MavlinkLink",
    "Subscription",
    "VehicleIdentity",
]

DEFAULT_URL = "udpin:0.0.0.0:14550"
GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190  # MAV_COMP_ID_MISSIONPLANNER

#: Messages whose ``time_boot_ms`` is the vehicle's (simulated) clock.
_CLOCK_MESSAGES = frozenset(
    {"ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "SYSTEM_TIME",
     "POSITION_TARGET_LOCAL_NED", "POSITION_TARGET_GLOBAL_INT"}
)

Listener = Callable[[str, Any], None]


class LinkConnectionError(LinkError):
    """The link cannot be opened, no vehicle answered, or the vehicle went silent."""


@dataclass(frozen=True)
class VehicleIdentity:
    """Who answered: from the vehicle's first HEARTBEAT."""

    system_id: int
    component_id: int
    autopilot: int
    vehicle_type: int
    mavlink_version: int


class Subscription:
    """A queue of incoming messages of some types from the target vehicle.

    Use as a context manager (or call :meth:`close`) so the link stops feeding it.
    """

    def __init__(self, link: MavlinkLink, types: frozenset[str] | None, maxsize: int) -> None:
        self._link = link
        self.types = types
        self._queue: queue.Queue = queue.Queue(maxsize=maxsize)
        self.dropped = 0

    def _offer(self, msg: Any) -> None:
        try:
            self._queue.put_nowait(msg)
        except queue.Full:
            self.dropped += 1

    def get(self, timeout_s: float | None) -> Any | None:
        """Next message, or None after ``timeout_s`` wall seconds."""
        try:
            if timeout_s is not None and timeout_s <= 0:
                return self._queue.get_nowait()
            return self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def drain(self) -> list[Any]:
        out = []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        self._link._unsubscribe(self)

    def __enter__(self) -> Subscription:  # noqa: PYI034
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class MavlinkLink:
    """One MAVLink 2 connection to one vehicle.

    Parameters
    ----------
    url : str
        pymavlink connection string, e.g. ``udpin:0.0.0.0:14550`` (listen where the vehicle
        sends) or ``udpout:127.0.0.1:14550``.
    target_system : int, optional
        The vehicle's system id; default: the first autopilot whose HEARTBEAT arrives.
    source_system, source_component : int
        Our identity (a GCS: 255 / 190 by default).
    signing_key : bytes, optional
        32-byte MAVLink 2 secret key: sign everything we send.
    heartbeat_period_s : float
        Wall-clock period of our HEARTBEAT (0 disables it).
    """

    def __init__(
        self,
        url: str = DEFAULT_URL,
        *,
        target_system: int | None = None,
        source_system: int = GCS_SYSTEM_ID,
        source_component: int = GCS_COMPONENT_ID,
        signing_key: bytes | None = None,
        heartbeat_period_s: float = 1.0,
    ) -> None:
        if signing_key is not None and len(signing_key) != 32:
            raise LinkConnectionError("signing key must be 32 bytes")
        self.url = url
        self.target_system = target_system
        self.target_component = 1
        self.source_system = source_system
        self.source_component = source_component
        self._signing_key = signing_key
        self._heartbeat_period_s = heartbeat_period_s
        self._conn: Any = None
        self._send_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._subs: list[Subscription] = []
        self._listeners: list[Listener] = []
        self._latest: dict[str, Any] = {}
        self._identity: VehicleIdentity | None = None
        self._identity_event = threading.Event()
        self._clock_cond = threading.Condition()
        self._vehicle_time_ms: int | None = None
        self._vehicle_time_received = 0.0
        self._last_heartbeat_monotonic: float | None = None
        self._last_message_monotonic: float | None = None
        self.messages_in = 0
        self.messages_out = 0
        self.bad_packets = 0

    # -- lifecycle ----------------------------------------------------------------------
    def open(self) -> MavlinkLink:
        """Open the socket and start the reader and heartbeat threads."""
        if self._conn is not None:
            return self
        if not mavutil.mavlink20():
            # pymavlink was imported before qpsfly.mavlink chose MAVLink 2: reload the
            # dialect as MAVLink 2 (mission_type extensions and signing need it)
            os.environ["MAVLINK20"] = "1"
            mavutil.set_dialect(mavutil.current_dialect)
        try:
            self._conn = mavutil.mavlink_connection(
                self.url,
                source_system=self.source_system,
                source_component=self.source_component,
                autoreconnect=True,
            )
        except Exception as exc:  # noqa: BLE001  pymavlink raises bare OSError/ValueError/...
            raise LinkConnectionError(f"cannot open {self.url}: {exc}") from None
        if self._signing_key is not None:
            self._conn.setup_signing(self._signing_key, sign_outgoing=True)
        self._stop.clear()
        reader = threading.Thread(target=self._read_loop, name="mavlink-reader", daemon=True)
        reader.start()
        self._threads = [reader]
        if self._heartbeat_period_s > 0:
            hb = threading.Thread(target=self._heartbeat_loop, name="mavlink-heartbeat",
                                  daemon=True)
            hb.start()
            self._threads.append(hb)
        return self

    def connect(self, timeout_s: float = 10.0) -> VehicleIdentity:
        """Open and wait for the vehicle's HEARTBEAT; raises on timeout."""
        self.open()
        return self.wait_vehicle(timeout_s)

    def wait_vehicle(self, timeout_s: float = 10.0) -> VehicleIdentity:
        """Block until a vehicle heartbeat (from ``target_system`` if set) arrives."""
        if not self._identity_event.wait(timeout_s):
            which = f"system {self.target_system}" if self.target_system else "any vehicle"
            raise LinkConnectionError(
                f"no heartbeat from {which} on {self.url} within {timeout_s:g} s"
            )
        assert self._identity is not None
        return self._identity

    def close(self) -> None:
        """Stop the threads and close the socket (idempotent)."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass
            self._conn = None
        with self._clock_cond:
            self._clock_cond.notify_all()

    def __enter__(self) -> MavlinkLink:  # noqa: PYI034
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- sending ------------------------------------------------------------------------
    @property
    def mav(self) -> Any:
        """The pymavlink ``MAVLink`` encoder (use its ``*_encode`` methods)."""
        if self._conn is None:
            raise LinkConnectionError("link is not open")
        return self._conn.mav

    def send(self, msg: Any) -> None:
        """Send one message (thread-safe) and hand it to the listeners as ``"out"``."""
        if self._conn is None:
            raise LinkConnectionError("link is not open")
        with self._send_lock:
            try:
                self._conn.mav.send(msg)
            except OSError as exc:
                raise LinkConnectionError(f"send on {self.url} failed: {exc}") from None
            self.messages_out += 1
        for listener in list(self._listeners):
            listener("out", msg)

    def send_raw(self, data: bytes) -> None:
        """Write raw bytes to the link (tests of hostile input use this)."""
        with self._send_lock:
            self._conn.write(data)

    # -- receiving ----------------------------------------------------------------------
    def subscribe(self, *types: str, maxsize: int = 100_000) -> Subscription:
        """Queue every future message of ``types`` (all types if none) from the vehicle."""
        sub = Subscription(self, frozenset(types) if types else None, maxsize)
        with self._state_lock:
            self._subs.append(sub)
        return sub

    def _unsubscribe(self, sub: Subscription) -> None:
        with self._state_lock:
            if sub in self._subs:
                self._subs.remove(sub)

    def add_listener(self, listener: Listener) -> None:
        """Call ``listener(direction, msg)`` for every message in ("in") and out ("out")."""
        self._listeners.append(listener)

    def remove_listener(self, listener: Listener) -> None:
        if listener in self._listeners:
            self._listeners.remove(listener)

    def latest(self, msg_type: str) -> Any | None:
        """The most recent message of ``msg_type`` from the vehicle, or None."""
        return self._latest.get(msg_type)

    @property
    def identity(self) -> VehicleIdentity | None:
        return self._identity

    @property
    def vehicle_time_ms(self) -> int | None:
        """The vehicle's clock (largest ``time_boot_ms`` seen), or None before any."""
        return self._vehicle_time_ms

    @property
    def vehicle_clock_sample(self) -> tuple[float, int] | None:
        """(wall monotonic s when it arrived, vehicle ms) of the latest clock report."""
        with self._clock_cond:
            if self._vehicle_time_ms is None:
                return None
            return self._vehicle_time_received, self._vehicle_time_ms

    @property
    def vehicle_time_ns(self) -> int:
        """The vehicle's clock in integer ns (0 before any clock message)."""
        return (self._vehicle_time_ms or 0) * 1_000_000

    def seconds_since_heartbeat(self) -> float:
        """Wall seconds since the vehicle's last HEARTBEAT (inf if none yet)."""
        last = self._last_heartbeat_monotonic
        return float("inf") if last is None else time.monotonic() - last

    def seconds_since_vehicle_message(self) -> float:
        """Wall seconds since the last message of any type from the vehicle (inf if none).

        Over a lossy link the 1 Hz heartbeat can miss several seconds in a row while the
        telemetry streams still arrive: the link is alive while either does (MAVProxy's
        link-down rule).
        """
        last = self._last_message_monotonic
        return float("inf") if last is None else time.monotonic() - last

    def wait_vehicle_time(self, after_ms: int, timeout_s: float) -> int | None:
        """Block until the vehicle clock exceeds ``after_ms``; returns it, or None on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._clock_cond:
            while True:
                now_ms = self._vehicle_time_ms
                if now_ms is not None and now_ms > after_ms:
                    return now_ms
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._stop.is_set():
                    return None
                self._clock_cond.wait(remaining)

    def _read_loop(self) -> None:
        conn = self._conn
        while not self._stop.is_set():
            try:
                msg = conn.recv_match(blocking=True, timeout=0.05)
            except OSError:
                if self._stop.is_set():
                    return
                time.sleep(0.01)
                continue
            except Exception:  # noqa: BLE001  malformed bytes must never kill the reader
                self.bad_packets += 1
                continue
            if msg is None:
                continue
            self._dispatch(msg)

    def _dispatch(self, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN"):
            self.bad_packets += 1
            return
        src = msg.get_srcSystem()
        # adopt the first autopilot (not a GCS / onboard computer) as our vehicle
        if mtype == "HEARTBEAT" and self._identity is None and msg.type != 6 and (
            msg.autopilot != 8 and (self.target_system is None or src == self.target_system)
        ):
            self.target_system = src
            self.target_component = msg.get_srcComponent()
            self._identity = VehicleIdentity(src, msg.get_srcComponent(), msg.autopilot,
                                             msg.type, msg.mavlink_version)
            self._identity_event.set()
        if self.target_system is None or src != self.target_system:
            return
        self.messages_in += 1
        self._latest[mtype] = msg
        self._last_message_monotonic = time.monotonic()
        if mtype == "HEARTBEAT" and msg.get_srcComponent() == self.target_component:
            self._last_heartbeat_monotonic = self._last_message_monotonic
        if mtype in _CLOCK_MESSAGES:
            t_ms = int(msg.time_boot_ms)
            with self._clock_cond:
                if self._vehicle_time_ms is None or t_ms > self._vehicle_time_ms:
                    self._vehicle_time_ms = t_ms
                    self._vehicle_time_received = time.monotonic()
                    self._clock_cond.notify_all()
        for listener in list(self._listeners):
            listener("in", msg)
        with self._state_lock:
            subs = list(self._subs)
        for sub in subs:
            if sub.types is None or mtype in sub.types:
                sub._offer(msg)

    def _heartbeat_loop(self) -> None:
        m = mavutil.mavlink
        while not self._stop.is_set():
            if self._conn is not None and getattr(self._conn, "last_address", True):
                try:
                    self.send(self.mav.heartbeat_encode(
                        m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE))
                except LinkError:
                    pass
            self._stop.wait(self._heartbeat_period_s)


def wait_for(
    sub: Subscription,
    predicate: Callable[[Any], bool],
    timeout_s: float,
) -> Any | None:
    """First message from ``sub`` satisfying ``predicate`` within ``timeout_s`` wall s."""
    deadline = time.monotonic() + timeout_s
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return None
        msg = sub.get(remaining)
        if msg is not None and predicate(msg):
            return msg


def message_types(msgs: Iterable[Any]) -> list[str]:
    """Types of some messages (a small helper for diagnostics)."""
    return [m.get_type() for m in msgs]
