"""A live Foxglove view of a running flight: the log's topics on a Foxglove WebSocket server.

:class:`LiveView` serves the MCAP log's topics (same names, JSON encoding, the same
``jsonschema`` schemas of :mod:`qpsfly.telemetry.schemas`, the same message bodies: the
per-sample topics are rendered by the log's own templates) with foxglove-sdk's WebSocket
server. It has the recording methods of :class:`~qpsfly.telemetry.writer.FlightLog`
(``samples``, ``block_extrema``, ``mavlink``, ``event``, ``violation``, ``plan``,
``text``, ``terrain_grid``), so :class:`TeeLog` can hand every record the SITL gives its
log to the view as well; :meth:`LiveView.publish` sends any other message.

Rates
-----
Each topic goes out at most ``max_rate_hz`` (50) times a second of *wall* time, whatever
the SITL's speed-up: a background thread sends, every ``1 / max_rate_hz`` s, the newest
message of each topic that has a new one, and the rest are dropped (``/safety/extrema`` is
coalesced instead: the maxima and minimum over the dropped blocks, so no peak is lost).
The event topics (:data:`EVENT_TOPICS`: ``/mission/events``, ``/log``,
``/safety/violations``, ``/mission/plan``, ``/terrain/grid``) are rare and are never
dropped: each is sent at once. ``/mission/plan`` and ``/terrain/grid`` are sent again when
they get a subscriber (none before), since a viewer that connects later would otherwise
never see them. Nothing is encoded for a topic no client subscribes to.

Every fixed topic of the log is advertised at start (so a viewer can subscribe before the
first event); ``/mavlink/<in|out>/<MSG>`` topics are advertised at their first message.
Log times are sim time in integer ns, as in the log. The server binds to loopback only.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from qpsfly.errors import QpsflyError
from qpsfly.telemetry.encoding import EXTREMA_TOPIC, dumps, rows, sample_values, stamp
from qpsfly.telemetry.records import (
    MissionEventRecord,
    MissionFenceRecord,
    MissionPlanRecord,
    SafetyViolationRecord,
)
from qpsfly.telemetry.schemas import SCHEMAS, TOPIC_SCHEMA, mavlink_schema, schema_bytes

__all__ = [
    "DEFAULT_PORT",
    "EVENT_TOPICS",
    "LATCHED_TOPICS",
    "LiveView",
    "LiveViewError",
    "TeeLog",
]

#: Foxglove's default WebSocket port.
DEFAULT_PORT = 8765
#: Sent whole, never rate-limited.
EVENT_TOPICS = frozenset({MissionEventRecord.TOPIC, "/log", SafetyViolationRecord.TOPIC,
                          MissionPlanRecord.TOPIC, "/terrain/grid", MissionFenceRecord.TOPIC,
                          # each message adds to the path (an entity of its own)
                          "/scene/flown_path"})
#: Re-sent (the latest message of each) when the topic goes from no subscriber to one.
LATCHED_TOPICS = frozenset({MissionPlanRecord.TOPIC, "/terrain/grid"})
_LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "warn": 3, "error": 4, "fatal": 5}


class LiveViewError(QpsflyError):
    """The live view cannot start: port in use, bad port, foxglove-sdk missing."""


class LiveView:
    """The flight's log topics on a Foxglove WebSocket server (foxglove-sdk).

    Parameters
    ----------
    port : int
        TCP port on 127.0.0.1; 0 picks a free one (read :attr:`port` after :meth:`start`).
    frame : LocalFrame, optional
        ENU -> WGS84 for ``/vehicle/gps``, as the log's ``frame``; without it no GPS topic.
    max_rate_hz : float
        Most messages per topic per wall second (event topics excepted), Hz.
    name : str
        Server name shown by Foxglove.

    Use :meth:`start` and :meth:`stop` (or ``with``); records are dropped before start and
    after stop, as a closed log drops them.
    """

    def __init__(self, port: int = DEFAULT_PORT, *, frame: Any | None = None,
                 max_rate_hz: float = 50.0, name: str = "qpsfly sitl") -> None:
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise LiveViewError(f"--foxglove {port!r}: port must be an integer in 0..65535")
        if not (math.isfinite(max_rate_hz) and max_rate_hz > 0):
            raise LiveViewError(f"live view rate {max_rate_hz!r} Hz: must be > 0")
        self.host = "127.0.0.1"
        self.requested_port = port
        self.frame = frame
        self.period_s = 1.0 / max_rate_hz
        self.name = name
        self.sent: dict[str, int] = {}  # topic -> messages sent (tests, diagnostics)
        self._lock = threading.Lock()
        self._server = None
        self._context = None
        self._channels: dict[str, Any] = {}
        # topic -> (log time ns, payload: bytes | dict | pymavlink message | extrema row)
        self._pending: dict[str, tuple[int, Any]] = {}
        self._latest: dict[str, tuple[int, bytes]] = {}  # LATCHED_TOPICS, as sent
        # LATCHED_TOPICS that had a subscriber at the last tick; no ServerListener: its
        # callbacks come from the server's threads and would contend for the GIL with a
        # thread inside Channel.log
        self._subscribed: set[str] = set()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> LiveView:
        """Start the server and the sender thread; advertise the log's fixed topics.

        Raises
        ------
        LiveViewError
            The port is in use (one line), or foxglove-sdk is not installed.
        """
        try:
            import foxglove
        except ImportError:
            raise LiveViewError("--foxglove needs foxglove-sdk (pip install foxglove-sdk)") \
                from None
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(
                name=self.name, host=self.host, port=self.requested_port,
                context=self._context)
        except RuntimeError as exc:
            text = str(exc)
            if "in use" in text.lower():
                raise LiveViewError(
                    f"--foxglove {self.requested_port}: port in use on {self.host} "
                    "(give another PORT, or 0 for any free one)") from None
            raise LiveViewError(f"--foxglove {self.requested_port}: {text}") from None
        with self._lock:
            for topic in TOPIC_SCHEMA:
                if topic != "/vehicle/gps" or self.frame is not None:
                    self._channel(topic, None)
        self._stop.clear()
        self._thread = threading.Thread(target=self._send_loop, name="qpsfly-live-view",
                                        daemon=True)
        self._thread.start()
        return self

    def advertise_mavlink(self, direction: str, names) -> None:
        """Create the ``/mavlink/<direction>/<NAME>`` channels of these MAVLink messages
        now, before a client connects, as the log's own topics are at :meth:`start`.

        foxglove-sdk 0.30 can refuse a client's subscription to a channel created while
        that client is connected, a moment after advertising it to it ("attempted to
        subscribe to unknown channel"), and clients do not ask again: a message type first
        seen mid-session may then never reach that client. Other types still get their
        channel at their first message.
        """
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        with self._lock:
            if self._server is None:
                return
            for name in names:
                topic = f"/mavlink/{direction}/{name}"
                if topic not in self._channels:
                    cls = getattr(mavlink, f"MAVLink_{name.lower()}_message")
                    self._channel(topic, mavlink_schema(_MessageType(cls)))

    def stop(self) -> None:
        """Send what is pending (on the thread's schedule), stop the thread and the server.
        Idempotent."""
        if self._server is None:
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self._lock:
            server, self._server = self._server, None
            channels, self._channels = self._channels, {}
        for channel in channels.values():
            channel.close()
        server.stop()

    close = stop

    def __enter__(self) -> LiveView:  # noqa: PYI034
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    @property
    def port(self) -> int:
        """The port served (the chosen one when started with port 0)."""
        return self._server.port if self._server is not None else self.requested_port

    @property
    def url(self) -> str:
        """``ws://127.0.0.1:PORT``, what Foxglove's "Open connection" takes."""
        return f"ws://{self.host}:{self.port}"

    # -- publishing -----------------------------------------------------------------------
    def publish(self, topic: str, log_time_ns: int, payload: Mapping[str, Any] | bytes, *,
                schema: Mapping[str, Any] | None = None) -> None:
        """Send one message on ``topic`` (rate-limited unless it is an event topic).

        Parameters
        ----------
        topic : str
            A log topic (its schema comes from :data:`TOPIC_SCHEMA`) or a new one with
            ``schema``.
        log_time_ns : int
            Sim time, ns; also the message's ``timestamp`` (``{"sec", "nsec"}``).
        payload : mapping or bytes
            The message body without ``timestamp`` (as ``FlightLog`` writes it), or the
            finished JSON document.
        schema : mapping, optional
            ``jsonschema`` of a topic the log does not know.
        """
        if not isinstance(payload, (Mapping, bytes)):
            raise LiveViewError(f"{topic}: payload must be a dict or JSON bytes")
        if topic not in TOPIC_SCHEMA and schema is None and topic not in self._channels:
            raise LiveViewError(f"{topic}: not a log topic; give its schema")
        self._put(topic, int(log_time_ns), payload, schema)

    def _put(self, topic: str, t_ns: int, payload: Any, schema: Any = None) -> None:
        with self._lock:
            if self._server is None:
                return
            channel = self._channels.get(topic) or self._channel(topic, schema)
            if topic not in EVENT_TOPICS:
                if topic == EXTREMA_TOPIC.topic and topic in self._pending:
                    # coalesce: the extrema over every block since the last send
                    payload = _coalesce_extrema(self._pending[topic][1], payload)
                self._pending[topic] = (t_ns, payload)
                return
            if not channel.has_sinks() and topic not in LATCHED_TOPICS:
                return
            data = _encode(t_ns, payload)
            if topic in LATCHED_TOPICS:
                self._latest[topic] = (t_ns, data)
            self._log(topic, channel, data, t_ns)

    def _channel(self, topic: str, schema: Mapping[str, Any] | None) -> Any:
        """Create (advertise) the channel of ``topic``; lock held."""
        from foxglove import Channel, Schema

        schema = SCHEMAS[TOPIC_SCHEMA[topic]] if schema is None else schema
        channel = Channel(
            topic, message_encoding="json", context=self._context,
            schema=Schema(name=schema["title"], encoding="jsonschema",
                          data=schema_bytes(dict(schema))))
        self._channels[topic] = channel
        return channel

    def _log(self, topic: str, channel: Any, data: bytes, t_ns: int) -> None:
        channel.log(data, log_time=t_ns)
        self.sent[topic] = self.sent.get(topic, 0) + 1

    def _send_loop(self) -> None:
        next_tick = time.monotonic()
        while True:
            # a late tick is not made up: at most one message per topic per period, the
            # last one (at stop) included
            next_tick = max(next_tick + self.period_s, time.monotonic())
            stopping = self._stop.wait(max(0.0, next_tick - time.monotonic()))
            if stopping:
                time.sleep(max(0.0, next_tick - time.monotonic()))
            self._send_pending()
            if stopping:
                return

    def _send_pending(self) -> None:
        with self._lock:
            if self._server is None:
                return
            pending, self._pending = self._pending, {}
            for topic in LATCHED_TOPICS:
                listened = self._channels[topic].has_sinks()
                if listened and topic not in self._subscribed and topic in self._latest:
                    t_ns, data = self._latest[topic]  # a first subscriber gets the latest
                    self._log(topic, self._channels[topic], data, t_ns)
                (self._subscribed.add if listened else self._subscribed.discard)(topic)
            for topic, (t_ns, payload) in pending.items():
                channel = self._channels[topic]
                if channel.has_sinks():
                    self._log(topic, channel, _encode(t_ns, payload, topic), t_ns)

    # -- FlightLog's recording methods (what TeeLog forwards) -----------------------------
    def samples(self, t_ns: np.ndarray, *, position_m, velocity_m_s, euler_rad, omega_rad_s,
                thrust_n, reference, rotor_speed_rad_s, rotor_command_rad_s) -> None:
        """The newest of n samples on the per-sample topics (arguments of ``FlightLog.samples``)."""
        t = np.asarray(t_ns).reshape(-1)
        if t.size == 0 or self._server is None:
            return
        last = slice(-1, None)
        vals, topics = sample_values(
            *(np.asarray(a, dtype=float)[last] for a in (position_m, velocity_m_s, euler_rad,
                                                         omega_rad_s)),
            np.reshape(thrust_n, (-1,))[last].astype(float),
            np.asarray(reference, dtype=float)[last], np.asarray(rotor_speed_rad_s, float)[last],
            np.asarray(rotor_command_rad_s, float)[last], self.frame)
        t_last = t[last].astype(np.int64)
        k = 0
        for topic in topics:
            doc = rows(topic.template, t_last, vals[:, k:k + topic.n_values],
                       nullable=topic.nullable)[0]
            k += topic.n_values
            if doc is not None:  # a non-finite pose is skipped, as in the log
                self._put(topic.topic, int(t_last[0]), doc)

    def block_extrema(self, t_ns, *, max_rotor_speed_rad_s, min_rotor_speed_rad_s,
                      max_tracking_error_m) -> None:
        """/safety/extrema over the blocks given (coalesced with those not yet sent)."""
        t = np.atleast_1d(np.asarray(t_ns)).reshape(-1)
        if t.size == 0:
            return
        smax, smin, err = (np.broadcast_to(np.asarray(v, float).reshape(-1), t.shape)
                           for v in (max_rotor_speed_rad_s, min_rotor_speed_rad_s,
                                     max_tracking_error_m))
        self._put(EXTREMA_TOPIC.topic, int(t[-1]), np.array(
            [np.fmax.reduce(smax), np.fmin.reduce(smin), np.fmax.reduce(err)]))

    def mavlink(self, t_ns: int, direction: str, msg: Any) -> None:
        """A pymavlink message on /mavlink/<in|out>/<NAME> (encoded only when sent)."""
        topic = f"/mavlink/{direction}/{msg.get_type()}"
        self._put(topic, int(t_ns), msg,
                  None if topic in self._channels else mavlink_schema(msg))

    def event(self, t_ns: int, event: str, *, seq: int | None = None, mode: str = "",
              text: str = "") -> None:
        """A /mission/events message (never dropped)."""
        record = MissionEventRecord(event, None if seq is None else int(seq), str(mode),
                                    str(text))
        self._put(record.TOPIC, int(t_ns), dataclasses.asdict(record))

    def violation(self, t_ns: int, kind: str, value: float, limit: float) -> None:
        """A /safety/violations message (never dropped)."""
        record = SafetyViolationRecord(str(kind), float(value), float(limit))
        self._put(record.TOPIC, int(t_ns), dataclasses.asdict(record))

    def plan(self, t_ns: int, plan: MissionPlanRecord | Mapping[str, Any]) -> None:
        """The /mission/plan message (never dropped; re-sent to a first subscriber)."""
        payload = plan.to_payload() if isinstance(plan, MissionPlanRecord) else dict(plan)
        payload.setdefault("mission_start_ns", int(t_ns))
        payload.setdefault("leg_durations_s", [])
        payload.setdefault("parameters", {})
        self._put(MissionPlanRecord.TOPIC, int(t_ns), payload)

    def text(self, t_ns: int, level: str, message: str) -> None:
        """A /log line (foxglove.Log; never dropped)."""
        self._put("/log", int(t_ns), {"level": _LOG_LEVELS.get(str(level).lower(), 0),
                                      "message": str(message), "name": "qpsfly",
                                      "file": "", "line": 0})

    def scene_line(self, t_ns: int, topic: str, entity_id: str, points_m: Any,
                   rgba: tuple[float, float, float, float], thickness_px: float = 3.0) -> None:
        """A /scene/... line (foxglove.SceneUpdate), the log's document (rate-limited)."""
        from qpsfly.telemetry.writer import scene_line_document

        doc = scene_line_document(int(t_ns), entity_id, points_m, rgba, thickness_px)
        self._put(topic, int(t_ns), dumps(doc))

    def fence(self, t_ns: int, payload: Mapping[str, Any] | None) -> None:
        """The /mission/fence message (never dropped)."""
        from qpsfly.telemetry.writer import fence_payload

        self._put(MissionFenceRecord.TOPIC, int(t_ns), fence_payload(payload))

    def terrain_grid(self, t_ns: int, elevation_map: Any) -> None:
        """The DSM as /terrain/grid (foxglove.Grid), the log's message (re-sent to a first
        subscriber)."""
        from qpsfly.telemetry.writer import terrain_grid_payload

        self._put("/terrain/grid", int(t_ns), terrain_grid_payload(elevation_map))


def _coalesce_extrema(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    """[max rotor speed, min rotor speed, max tracking error] over both rows; a row's NaN
    (a block without extrema, e.g. disarmed) does not hide the other row's values."""
    return np.array([np.fmax(old[0], new[0]), np.fmin(old[1], new[1]),
                     np.fmax(old[2], new[2])])


def _encode(t_ns: int, payload: Any, topic: str = "") -> bytes:
    """The JSON document of a pending or event message, as the log writes it."""
    if isinstance(payload, bytes):
        return payload
    if isinstance(payload, Mapping):
        return dumps({"timestamp": stamp(t_ns), **payload})
    if topic == EXTREMA_TOPIC.topic:
        return rows(EXTREMA_TOPIC.template, np.array([t_ns], dtype=np.int64),
                    np.asarray(payload, float).reshape(1, -1), nullable=True)[0]
    return dumps(payload.to_dict())  # a pymavlink message, as FlightLog.mavlink


class _MessageType:
    """A pymavlink message class seen as a message (what :func:`mavlink_schema` reads)."""

    def __init__(self, cls: Any) -> None:
        self._cls = cls
        for name in ("fieldnames", "fieldtypes", "ordered_fieldnames", "array_lengths"):
            setattr(self, name, getattr(cls, name))

    def get_type(self) -> str:
        return str(self._cls.msgname)


class TeeLog:
    """Hands each record to a FlightLog (or None) and to a LiveView; ``close`` closes both.

    Only the log's errors propagate: a viewer problem must not stop the flight's log.
    """

    def __init__(self, log: Any | None, live: LiveView) -> None:
        self.log = log
        self.live = live
        self.live_errors = 0  # records the view refused (counted, never raised)
        self.last_live_error = ""

    def _tee(self, name: str, *args: Any, **kwargs: Any) -> None:
        try:
            if self.log is not None:
                getattr(self.log, name)(*args, **kwargs)
        finally:
            try:
                getattr(self.live, name)(*args, **kwargs)
            except Exception as exc:  # noqa: BLE001 - see the class docstring
                self.live_errors += 1
                self.last_live_error = f"{name}: {type(exc).__name__}: {exc}"

    def samples(self, *args: Any, **kwargs: Any) -> None:
        self._tee("samples", *args, **kwargs)

    def block_extrema(self, *args: Any, **kwargs: Any) -> None:
        self._tee("block_extrema", *args, **kwargs)

    def mavlink(self, *args: Any, **kwargs: Any) -> None:
        self._tee("mavlink", *args, **kwargs)

    def event(self, *args: Any, **kwargs: Any) -> None:
        self._tee("event", *args, **kwargs)

    def violation(self, *args: Any, **kwargs: Any) -> None:
        self._tee("violation", *args, **kwargs)

    def plan(self, *args: Any, **kwargs: Any) -> None:
        self._tee("plan", *args, **kwargs)

    def text(self, *args: Any, **kwargs: Any) -> None:
        self._tee("text", *args, **kwargs)

    def terrain_grid(self, *args: Any, **kwargs: Any) -> None:
        self._tee("terrain_grid", *args, **kwargs)

    def scene_line(self, *args: Any, **kwargs: Any) -> None:
        self._tee("scene_line", *args, **kwargs)

    def fence(self, *args: Any, **kwargs: Any) -> None:
        self._tee("fence", *args, **kwargs)

    def take_failure(self) -> str | None:
        """The log's write failure, once (None without a log or a failure)."""
        return None if self.log is None else self.log.take_failure()

    @property
    def failure_reason(self) -> str | None:
        return None if self.log is None else self.log.failure_reason

    def close(self) -> None:
        try:
            if self.log is not None:
                self.log.close()
        finally:
            self.live.stop()
