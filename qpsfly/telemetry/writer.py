"""The flight-log writer: one MCAP file per run (the MCAP section of the README lists the topics).

File layout
-----------
mcap ``Writer``, zstd-compressed chunks of ``chunk_size`` bytes (default 256 KiB, so a
process killed mid-flight loses at most the chunk being built; zstd settings of
:func:`~qpsfly.telemetry.mcap_compat.fast_zstd_compressor`), JSON messages with
``jsonschema`` schemas (:mod:`qpsfly.telemetry.schemas`, generated from the record
declarations of :mod:`qpsfly.telemetry.records`), ``log_time == publish_time ==``
integer nanoseconds of *simulated* time, index types CHUNK | MESSAGE | METADATA, profile
``"qpsfly"``. File metadata records: ``mission``, ``parameters``, ``limits``, ``run`` (each a
string-to-string map; non-string values are stored as compact JSON) and ``qpsfly_log``.

Crash safety
------------
The file is written at its final path (recovery needs the partial file). Every finished
chunk goes straight to the operating system (no user-space buffer), so after SIGKILL the
file holds every chunk but the one being built (and what is queued for it: the
/safety/extrema blocks and up to 128 single messages since the last ``samples()`` call,
see below); ``qpsfly check --recover`` reads it.
:meth:`FlightLog.close` (idempotent; also run by ``with``, on exceptions, and at interpreter
exit) writes the summary and footer. Writes after ``close()`` are dropped silently (a signal
handler may close the log while the simulation loop is still stepping) and counted in
:attr:`FlightLog.dropped_after_close`.

A write the operating system refuses (disk full, file size limit, I/O error) does not
raise: the log stops by itself -- the file is closed as it is (every chunk written before
stays readable with ``qpsfly check --recover``), later calls are dropped and counted like
writes after ``close()``, and :attr:`FlightLog.failure` says why (:meth:`take_failure`
hands it to the caller once, e.g. for the SITL's STATUSTEXT). The flight goes on.

Numbers
-------
The per-sample topics are encoded in bulk by :mod:`qpsfly.telemetry.fastjson`: every float
as a fixed-width ``[-]III.FFFFFFFFF`` (9 decimals, absolute resolution 1e-9, left-padded with
JSON whitespace), so a block of samples is one compiled pass. A block holding a value with
|v| >= 1e7 is written with ``%.12g`` (12 significant digits) instead. Integer ns times are
exact everywhere.

Speed
-----
Schemas and channels are registered once. ``samples()`` gathers its n samples' values in
one matrix (:func:`~qpsfly.telemetry.encoding.sample_values`), encodes them for the 7 (8
with /safety/extrema) topics in one compiled pass
(:class:`~qpsfly.telemetry.fastjson.SampleRecordEncoder`) and hands the finished Message
records to :class:`~qpsfly.telemetry.mcap_compat.BatchWriter`, which keeps mcap's chunk,
index and statistics bookkeeping byte-identical to ``Writer.add_message``.
``block_extrema()`` calls (scalars once per SITL block, or arrays) are queued
(:mod:`qpsfly.telemetry.batching`) and encoded with the next ``samples()`` call of as many
samples; single messages (MAVLink, events, ...) are queued too and written, in call order,
before anything else. The /mission/plan validator and the encoder kernel are loaded when
the log is opened, not mid-flight.

NaN and infinity
----------------
Never written as such (``allow_nan=False`` everywhere): on custom topics a non-finite float
becomes ``null`` (the schemas allow it; the reader turns it back into NaN and the checker
fails on it). Foxglove topics (/vehicle/pose, /tf, /vehicle/gps) skip a sample with a
non-finite pose, since Foxglove's schemas require numbers.
"""

from __future__ import annotations

import atexit
import base64
import dataclasses
import json
import threading
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from jsonschema import Draft202012Validator
from mcap.writer import CompressionType, IndexType

from qpsfly import __version__
from qpsfly.errors import LogError
from qpsfly.telemetry.batching import ExtremaQueue, MessageQueue
from qpsfly.telemetry.encoding import (
    EXTREMA_TOPIC,
    dumps,
    euler_to_quaternion,
    finite_or_none,
    metadata_record,
    rows,
    sample_values,
    stamp,
)
from qpsfly.telemetry.fastjson import SampleRecordEncoder, warm_up
from qpsfly.telemetry.mcap_compat import BatchWriter, fast_zstd_compressor
from qpsfly.telemetry.records import (
    MissionEventRecord,
    MissionFenceRecord,
    MissionPlanRecord,
    SafetyViolationRecord,
)
from qpsfly.telemetry.schemas import SCHEMAS, TOPIC_SCHEMA, mavlink_schema, schema_bytes

__all__ = ["DEFAULT_CHUNK_SIZE", "FlightLog", "FlightRecorder", "LogError",
           "euler_to_quaternion", "fence_payload", "open_log_file", "scene_line_document",
           "terrain_grid_payload"]

DEFAULT_CHUNK_SIZE = 256 * 1024
PROFILE = "qpsfly"
LOG_FORMAT_VERSION = "1"
_LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "warn": 3, "error": 4, "fatal": 5}
#: Event names the SITL emits (others are accepted and logged too).
EVENT_NAMES = (
    "armed", "disarmed", "mode", "mission_uploaded", "mission_start", "waypoint_reached",
    "mission_complete", "takeoff", "landed", "failsafe",
)


class _WriteFailed(Exception):
    """The operating system refused a write (disk full, file size limit): raised through
    mcap's writer to the :class:`FlightLog` call that caused it, which stops logging."""

    def __init__(self, error: OSError) -> None:
        super().__init__(str(error))
        self.error = error


class _UnbufferedFile:
    """A write-through file for mcap's Writer: each record group reaches the OS at once.

    mcap wraps a ``RawIOBase`` in a ``BufferedWriter`` (whose tail a SIGKILL would lose), so
    this deliberately is *not* a ``RawIOBase``.
    """

    def __init__(self, path: Path) -> None:
        self._raw = open(path, "wb", buffering=0)  # noqa: SIM115 - closed by close()
        self._pos = 0

    def write(self, data: bytes) -> int:
        if not data:
            return 0
        view = memoryview(data)
        while view:
            try:
                n = self._raw.write(view)
            except OSError as exc:  # ENOSPC, EFBIG (RLIMIT_FSIZE), EIO...
                self._pos += len(data) - len(view)
                raise _WriteFailed(exc) from exc
            view = view[n:]
        self._pos += len(data)
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self._raw.close()



def open_log_file(path: Path) -> _UnbufferedFile:
    """Create (or truncate) a log file for writing; LogError naming it if that fails."""
    try:
        return _UnbufferedFile(path)
    except OSError as exc:
        raise LogError(f"{path}: cannot create log ({exc.strerror or exc})") from None


_SCALARS = (int, float, np.integer, np.floating)
_PLAN_VALIDATOR = Draft202012Validator(SCHEMAS[MissionPlanRecord.SCHEMA])


class FlightRecorder:
    """The recording methods of a flight log: they check and encode; a subclass writes.

    :class:`FlightLog` writes in this process; :class:`~qpsfly.telemetry.log_process.
    LogProcess` hands what is encoded here to a FlightLog in a writer process. Either way
    a bad argument raises :class:`~qpsfly.errors.LogError` in the caller at once, and the
    file holds the same bytes for the same calls. Subclasses implement ``_write`` (one
    encoded message), ``_has_channel``, ``_write_samples``, ``_write_extrema_row``,
    ``_write_extrema_block`` and ``_write_scene_line``, and may replace
    ``_write_mavlink_frame`` (a MAVLink frame, decoded here by default); they set ``frame``.
    """

    frame: Any | None
    _closed: bool

    def __enter__(self) -> FlightRecorder:  # noqa: PYI034 - typing.Self needs Python 3.11
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        """True once no more writes are taken: after ``close()``, or once the log stopped."""
        return self._closed

    def close(self) -> None:
        raise NotImplementedError

    def _write(self, topic: str, t: int, data: bytes,
               schema: dict[str, Any] | None = None) -> None:
        """Write one encoded message (``schema``: needed when the topic has no channel yet
        and is not one of the declared topics)."""
        raise NotImplementedError

    def _has_channel(self, topic: str) -> bool:
        raise NotImplementedError

    def _write_samples(self, t: np.ndarray, pos: np.ndarray, vel: np.ndarray,
                       eul: np.ndarray, omg: np.ndarray, thr: np.ndarray, ref: np.ndarray,
                       rot: np.ndarray, cmd: np.ndarray) -> None:
        raise NotImplementedError

    def _write_extrema_row(self, t: int, values: tuple[float, float, float]) -> None:
        raise NotImplementedError

    def _write_extrema_block(self, t: np.ndarray, vals: np.ndarray) -> None:
        raise NotImplementedError

    def _write_scene_line(self, topic: str, t: int, entity_id: str, points: np.ndarray,
                          rgba: tuple[float, ...], thickness_px: float) -> None:
        raise NotImplementedError

    def _one(self, topic: str, t_ns: Any, payload: dict[str, Any],
             schema: dict[str, Any] | None = None) -> None:
        t = _time_ns(t_ns)
        self._write(topic, t, dumps({"timestamp": stamp(t), **payload}), schema)

    # -- the per-sample topics ------------------------------------------------------------
    def samples(
        self,
        t_ns: np.ndarray,
        *,
        position_m: np.ndarray,
        velocity_m_s: np.ndarray,
        euler_rad: np.ndarray,
        omega_rad_s: np.ndarray,
        thrust_n: np.ndarray,
        reference: np.ndarray,
        rotor_speed_rad_s: np.ndarray,
        rotor_command_rad_s: np.ndarray,
    ) -> None:
        """Log n samples to the per-sample topics, interleaved in time order.

        Parameters
        ----------
        t_ns : int array (n,)
            Simulated time, ns. Floats are refused (no silent rounding).
        position_m, velocity_m_s, euler_rad, omega_rad_s : (n, 3)
            State, local ENU; ``omega_rad_s`` in body axes.
        thrust_n : (n,)
        reference : (n, 5, 3)
            [position, velocity, acceleration, jerk, snap] of the reference.
        rotor_speed_rad_s, rotor_command_rad_s : (n, 4)
            Applied and commanded rotor speeds.
        """
        t = np.asarray(t_ns)
        if t.dtype.kind not in "iu":
            raise LogError(f"sample times must be integer ns, got dtype {t.dtype}")
        t = t.astype(np.int64).reshape(-1)
        n = t.size
        if n == 0:
            return
        if t.min() < 0:
            raise LogError("sample times must be >= 0 ns")

        def arr(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
            a = np.asarray(value, dtype=float)
            if a.shape != (n, *shape):
                raise LogError(f"samples: {name} has shape {a.shape}, expected {(n, *shape)}")
            return a

        pos = arr("position_m", position_m, (3,))
        vel = arr("velocity_m_s", velocity_m_s, (3,))
        eul = arr("euler_rad", euler_rad, (3,))
        omg = arr("omega_rad_s", omega_rad_s, (3,))
        thr = arr("thrust_n", np.reshape(thrust_n, (-1,)), ())
        ref = arr("reference", reference, (5, 3))
        rot = arr("rotor_speed_rad_s", rotor_speed_rad_s, (4,))
        cmd = arr("rotor_command_rad_s", rotor_command_rad_s, (4,))
        self._write_samples(t, pos, vel, eul, omg, thr, ref, rot, cmd)

    def block_extrema(
        self,
        t_ns: Any,
        *,
        max_rotor_speed_rad_s: Any,
        min_rotor_speed_rad_s: Any,
        max_tracking_error_m: Any,
    ) -> None:
        """Extrema over every physics step of a block (/safety/extrema); scalars or (k,).

        Queued, then written with the next ``samples()`` call (interleaved with its rows
        when it has as many samples, as the SITL calls it), when 1024 are queued, or on
        close.
        """
        values = (max_rotor_speed_rad_s, min_rotor_speed_rad_s, max_tracking_error_m)
        if isinstance(t_ns, _SCALARS) and all(isinstance(v, _SCALARS) for v in values):
            self._write_extrema_row(_time_ns(t_ns), tuple(map(float, values)))
            return
        t = np.atleast_1d(np.asarray(t_ns))
        if t.dtype.kind not in "iu":
            raise LogError(f"block_extrema times must be integer ns, got dtype {t.dtype}")
        t = t.astype(np.int64).reshape(-1)
        vals = np.stack(
            [np.broadcast_to(np.asarray(v, dtype=float).reshape(-1), t.shape)
             for v in (max_rotor_speed_rad_s, min_rotor_speed_rad_s, max_tracking_error_m)],
            axis=1,
        )
        if t.size and t.min() < 0:
            raise LogError("block_extrema times must be >= 0 ns")
        self._write_extrema_block(t, vals)

    # -- occasional topics ----------------------------------------------------------------
    def mavlink(self, t_ns: Any, direction: str, msg: Any) -> None:
        """A pymavlink message -> /mavlink/<in|out>/<NAME>, fields as ``to_dict()``.

        A message that went over the link (packed or parsed: it has its frame) is logged
        as its frame decodes, so a float field is the float32 that was sent; the decoding
        is done where the file is written (:meth:`_write_mavlink_frame`). A message never
        packed is logged as ``msg.to_dict()``.
        """
        if direction not in ("in", "out"):
            raise LogError(f"mavlink direction must be 'in' or 'out', got {direction!r}")
        t = _time_ns(t_ns)
        packet = _packet_of(msg)
        if packet is not None:
            self._write_mavlink_frame(direction, t, packet)
            return
        self._write_mavlink_message(direction, t, msg)

    def _write_mavlink_frame(self, direction: str, t: int, packet: bytes) -> None:
        """Log one MAVLink frame (whole, as on the wire) by its decoded fields."""
        decoder = self.__dict__.get("_mavlink_decoder")
        if decoder is None:
            # ardupilotmega, MAVLink 2: reads MAVLink 1 frames and every common message too
            from pymavlink.dialects.v20 import ardupilotmega

            decoder = self.__dict__["_mavlink_decoder"] = ardupilotmega.MAVLink(None)
        try:
            msg = decoder.decode(bytearray(packet))
        except Exception as exc:  # noqa: BLE001 - pymavlink raises MAVError, struct errors
            # the frame was packed or parsed by pymavlink already: this is not traffic
            raise LogError(f"/mavlink/{direction}: a frame that does not decode ({exc})") \
                from None
        self._write_mavlink_message(direction, t, msg)

    def _write_mavlink_message(self, direction: str, t: int, msg: Any) -> None:
        topic = f"/mavlink/{direction}/{msg.get_type()}"
        self._write(topic, t, dumps(msg.to_dict()),
                    None if self._has_channel(topic) else mavlink_schema(msg))

    def event(self, t_ns: Any, event: str, *, seq: int | None = None, mode: str = "",
              text: str = "") -> None:
        """A mission event (/mission/events); the checker reads ``mission_start``,
        ``waypoint_reached`` (with ``seq``) and ``mission_complete``."""
        if not isinstance(event, str) or not event:
            raise LogError(f"event name must be a non-empty string, got {event!r}")
        record = MissionEventRecord(event, None if seq is None else int(seq), str(mode),
                                    str(text))
        self._one(record.TOPIC, t_ns, dataclasses.asdict(record))

    def fence(self, t_ns: Any, payload: Mapping[str, Any] | None) -> None:
        """The fence enforced from ``t_ns`` on (/mission/fence; :func:`fence_payload`)."""
        self._one(MissionFenceRecord.TOPIC, t_ns, fence_payload(payload))

    def violation(self, t_ns: Any, kind: str, value: float, limit: float) -> None:
        """A safety-bound violation seen by the monitor (/safety/violations)."""
        record = SafetyViolationRecord(str(kind), float(value), float(limit))
        self._one(record.TOPIC, t_ns, dataclasses.asdict(record))

    def plan(self, t_ns: Any, plan: MissionPlanRecord | Mapping[str, Any]) -> None:
        """The plan flown from this mission start (/mission/plan).

        A :class:`~qpsfly.telemetry.records.MissionPlanRecord` (built by
        :func:`~qpsfly.telemetry.records.mission_plan_record`), or its payload as a dict:
        ``{"waypoints": [{"seq", "x", "y", "z", "t"}, ...], "leg_durations_s": [...],
        "parameters": {...}, "mission_start_ns": int}``; ENU metres, ``t`` seconds after
        mission start.
        """
        if isinstance(plan, MissionPlanRecord):
            plan = plan.to_payload()
        if not isinstance(plan, Mapping):
            raise LogError(f"plan must be a dict, got {type(plan).__name__}")
        payload = finite_or_none(dict(plan))
        payload.setdefault("mission_start_ns", _time_ns(t_ns))
        payload.setdefault("leg_durations_s", [])
        payload.setdefault("parameters", {})
        doc = {"timestamp": stamp(_time_ns(t_ns)), **payload}
        errors = sorted(_PLAN_VALIDATOR.iter_errors(json.loads(dumps(doc))),
                        key=lambda e: list(e.path))
        if errors:
            where = "/".join(str(p) for p in errors[0].path) or "plan"
            raise LogError(f"plan message invalid at {where}: {errors[0].message}")
        self._one(MissionPlanRecord.TOPIC, t_ns, payload)

    def terrain_grid(self, t_ns: Any, elevation_map: Any) -> None:
        """The DSM M of an ElevationMap as foxglove.Grid (/terrain/grid), float32 LE
        (:func:`terrain_grid_payload`)."""
        self._one("/terrain/grid", t_ns, terrain_grid_payload(elevation_map))

    def scene_line(self, t_ns: Any, topic: str, entity_id: str, points_m: Any,
                   rgba: tuple[float, float, float, float], thickness_px: float = 3.0) -> None:
        """A polyline as foxglove.SceneUpdate (``/scene/planned_route``,
        ``/scene/flown_path``; :func:`scene_line_document`)."""
        t = _time_ns(t_ns)
        # a copy: a writer process sends it later
        points = np.array(points_m, dtype=float).reshape(-1, 3)
        self._write_scene_line(topic, t, str(entity_id), points,
                               tuple(float(c) for c in rgba), float(thickness_px))

    def text(self, t_ns: Any, level: str, message: str) -> None:
        """A log line (/log, foxglove.Log); level debug|info|warning|error|fatal."""
        self._one(
            "/log",
            t_ns,
            {"level": _LOG_LEVELS.get(str(level).lower(), 0), "message": str(message),
             "name": "qpsfly", "file": "", "line": 0},
        )


class FlightLog(FlightRecorder):
    """Write one run's MCAP log. Use as a context manager; ``close()`` always finishes it.

    Parameters
    ----------
    path : str or Path
        Output file; created or truncated, written in place (see module notes).
    metadata : dict, optional
        ``{"mission": {...}, "parameters": {...}, "limits": {...}, "run": {...}}``; each value
        a dict whose non-string values are stored as JSON. ``limits`` keys the checker reads:
        ``rotor_speed_max_rad_s``, ``tracking_error_max_m``, ``epsilon_m``,
        ``sample_period_s``. ``run.qpsfly_version`` is filled in when absent.
    frame : LocalFrame, optional
        Needed for /vehicle/gps (ENU -> WGS84); without it that topic is not written.
    chunk_size : int
        Uncompressed bytes per chunk (the most a SIGKILL can lose).
    file : optional
        ``path`` already created by :func:`open_log_file` (a writer process is handed the
        file its parent created); by default the log creates it.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: Mapping[str, Any] | None = None,
        frame: Any | None = None,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        file: _UnbufferedFile | None = None,
    ) -> None:
        self.path = Path(path)
        self.frame = frame
        self.dropped_after_close = 0
        self.message_count = 0
        self.failure: str | None = None  # why logging stopped, if a write failed
        self.failure_reason: str | None = None  # the same, short: the OS's error text
        self._failure_taken = False
        self._lock = threading.RLock()
        self._closed = True
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._encoders: dict[tuple, SampleRecordEncoder] = {}
        # /safety/extrema queued for the next samples() call: scalar rows, and arrays
        self._extrema = ExtremaQueue()
        self._singles = MessageQueue()
        metadata = dict(metadata or {})
        records = {name: metadata_record(value) for name, value in metadata.items()}
        run = records.setdefault("run", {})
        run.setdefault("qpsfly_version", __version__)
        records["qpsfly_log"] = {
            "format_version": LOG_FORMAT_VERSION,
            "time": "log_time = publish_time = simulated time, integer ns",
            "frame_id": "world = local ENU (x east, y north from the UTM origin, z AMSL)",
            "nonfinite": "null on custom topics; sample skipped on foxglove topics",
        }
        self._file = file if file is not None else open_log_file(self.path)
        self._writer = BatchWriter(
            self._file,
            chunk_size=int(chunk_size),
            compression=CompressionType.ZSTD,
            index_types=IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA,
            enable_data_crcs=True,
            compressor=fast_zstd_compressor(),
        )
        try:
            self._writer.start(profile=PROFILE, library=f"qpsfly {__version__}")
            warm_up()  # load the encoder kernel now, not at the first samples() mid-flight
            for name, record in records.items():
                self._writer.add_metadata(str(name), record)
        except _WriteFailed as exc:
            self._file.close()
            raise LogError(f"{self.path}: cannot write log "
                           f"({exc.error.strerror or exc.error})") from None
        self._closed = False
        atexit.register(self.close)

    # -- lifecycle ------------------------------------------------------------------------
    def close(self) -> None:
        """Write summary and footer and close the file. Idempotent, thread-safe."""
        with self._lock, self._stop_on_write_failure():
            if self._closed:
                return
            try:
                self._flush_singles()
                self._flush_extrema()
            finally:
                self._closed = True
            try:
                self._writer.finish()
            finally:
                self._file.close()
                atexit.unregister(self.close)

    finish = close

    @contextmanager
    def _stop_on_write_failure(self) -> Iterator[None]:
        """Turn a refused write into a stopped log (module notes); lock held."""
        try:
            yield
        except _WriteFailed as exc:
            err = exc.error
            self.failure_reason = str(err.strerror or err)
            self.failure = (f"{self.path}: logging stopped, {err.strerror or err} after "
                            f"{self._file.tell()} bytes (qpsfly check --recover reads them)")
            self._closed = True
            try:
                self._file.close()
            except OSError:
                pass  # nothing more can be written anyway
            atexit.unregister(self.close)

    def take_failure(self) -> str | None:
        """:attr:`failure` the first time it is asked for after a write failed, else None."""
        with self._lock:
            if self.failure is None or self._failure_taken:
                return None
            self._failure_taken = True
            return self.failure

    # -- channels -------------------------------------------------------------------------
    def _channel(self, topic: str, schema: dict[str, Any] | None = None) -> int:
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        self._flush_singles()  # the new channel's record goes after the queued messages
        if schema is None:
            schema = SCHEMAS[TOPIC_SCHEMA[topic]]
        name = schema["title"]
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._writer.register_schema(
                name=name, encoding="jsonschema", data=schema_bytes(schema)
            )
            self._schemas[name] = sid
        cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self._channels[topic] = cid
        return cid

    def _add(self, cid: int, t_ns: int, data: bytes) -> None:
        """Queue one message; queued ones are written, in order, before anything else is
        (one ``add_messages`` call for many MAVLink messages)."""
        self.message_count += 1
        if self._singles.add(cid, t_ns, data):
            self._flush_singles()

    def _flush_singles(self) -> None:
        if len(self._singles):
            self._writer.add_messages(*self._singles.take())

    def _write(self, topic: str, t: int, data: bytes,
               schema: dict[str, Any] | None = None) -> None:
        with self._lock, self._stop_on_write_failure():
            if self._closed:
                self.dropped_after_close += 1
                return
            self._add(self._channel(topic, schema), t, data)

    def _has_channel(self, topic: str) -> bool:
        return topic in self._channels

    def _write_samples(self, t: np.ndarray, pos: np.ndarray, vel: np.ndarray,
                       eul: np.ndarray, omg: np.ndarray, thr: np.ndarray, ref: np.ndarray,
                       rot: np.ndarray, cmd: np.ndarray) -> None:
        n = t.size
        # every value of a sample in one (n, columns) matrix, topic after topic (the
        # encoder's layout), then 3 columns for /safety/extrema; the blocks are views of it
        vals, topics = sample_values(pos, vel, eul, omg, thr, ref, rot, cmd, self.frame)
        blocks: list[tuple[str, str, np.ndarray, bool]] = []
        k = 0
        for topic in topics:
            blocks.append((topic.topic, topic.template, vals[:, k:k + topic.n_values],
                           topic.nullable))
            k += topic.n_values
        n_topic_values = k
        with self._lock, self._stop_on_write_failure():
            if self._closed:
                self.dropped_after_close += n * len(blocks)
                return
            self._flush_singles()
            # the SITL queues one /safety/extrema block per sample: encode them together
            merged = len(self._extrema) == n
            if merged:
                ext_t, ext = self._extrema.take()
                vals[:, n_topic_values:] = ext
            else:
                self._flush_extrema()
            cids = [self._channel(topic) for topic, *_ in blocks]
            key = (*cids, "+extrema" if merged else "")
            encoder = self._encoders.get(key)
            if encoder is None:
                templates = [template for _, template, _, _ in blocks]
                nullable = [flag for *_, flag in blocks]
                columns = [0] * len(blocks)
                if merged:
                    templates.append(EXTREMA_TOPIC.template)
                    nullable.append(True)
                    columns.append(1)
                encoder = self._encoders[key] = SampleRecordEncoder(
                    templates, cids + ([self._channel(EXTREMA_TOPIC.topic)] if merged else []),
                    nullable=nullable, time_columns=columns)
            if merged:
                records = encoder.encode([t, ext_t], [vals])
                if records is None:
                    self._write_extrema(ext_t, ext)
                    merged = False
                    encoder = None
            if not merged:
                encoder = self._encoders.get((*cids, ""))
                if encoder is None:
                    encoder = self._encoders[(*cids, "")] = SampleRecordEncoder(
                        [template for _, template, _, _ in blocks], cids,
                        nullable=[flag for *_, flag in blocks])
                records = encoder.encode(t, [vals[:, :n_topic_values]])
            if records is not None:
                if merged:
                    all_cids = [*cids, self._channel(EXTREMA_TOPIC.topic)]
                    stamps = np.concatenate([np.repeat(t[:, None], len(cids), axis=1),
                                             ext_t[:, None]], axis=1)
                    self._writer.add_record_block(all_cids, stamps, records,
                                                  encoder.record_lengths)
                    self.message_count += n * len(all_cids)
                else:
                    self._writer.add_record_block(cids, t, records, encoder.record_lengths)
                    self.message_count += n * len(blocks)
                return
            streams = [rows(template, t, values, nullable=nullable)
                       for _, template, values, nullable in blocks]
            ids: list[int] = []
            stamps: list[int] = []
            payloads: list[bytes] = []
            for i, ti in enumerate(t.tolist()):
                for cid, stream in zip(cids, streams):
                    data = stream[i]
                    if data is not None:
                        ids.append(cid)
                        stamps.append(ti)
                        payloads.append(data)
            self._writer.add_messages(ids, stamps, payloads)
            self.message_count += len(payloads)

    def _write_extrema_row(self, t: int, values: tuple[float, float, float]) -> None:
        with self._lock, self._stop_on_write_failure():
            if self._closed:
                self.dropped_after_close += 1
                return
            self._extrema.add_row(t, *values)
            if self._extrema.full:
                self._flush_extrema()

    def _write_extrema_block(self, t: np.ndarray, vals: np.ndarray) -> None:
        with self._lock, self._stop_on_write_failure():
            if self._closed:
                self.dropped_after_close += t.size
                return
            if not t.size:
                return
            self._extrema.add_block(t, vals)
            if self._extrema.full:
                self._flush_extrema()

    def _write_scene_line(self, topic: str, t: int, entity_id: str, points: np.ndarray,
                          rgba: tuple[float, ...], thickness_px: float) -> None:
        # SceneUpdate has no top-level timestamp: the entity carries it
        doc = scene_line_document(t, entity_id, points, rgba, thickness_px)
        self._write(topic, t, dumps(doc))

    def _flush_extrema(self) -> None:
        if len(self._extrema):
            self._write_extrema(*self._extrema.take())

    def _write_extrema(self, t: np.ndarray, vals: np.ndarray) -> None:
        """Write (n,) times and (n, 3) extrema to /safety/extrema; lock held."""
        if not t.size:
            return
        cid = self._channel(EXTREMA_TOPIC.topic)
        self._flush_singles()
        encoder = self._encoders.get(("extrema", cid))
        if encoder is None:
            encoder = self._encoders[("extrema", cid)] = SampleRecordEncoder(
                [EXTREMA_TOPIC.template], [cid], nullable=[True])
        records = encoder.encode(t, [vals])
        if records is not None:
            self._writer.add_record_block([cid], t, records, encoder.record_lengths)
        else:
            data = rows(EXTREMA_TOPIC.template, t, vals, nullable=True)
            self._writer.add_messages([cid] * t.size, t.tolist(), data)
        self.message_count += int(t.size)


def scene_line_document(t_ns: int, entity_id: str, points_m: Any,
                        rgba: tuple[float, float, float, float],
                        thickness_px: float = 3.0) -> dict[str, Any]:
    """A foxglove.SceneUpdate document: one entity ``entity_id`` in "world" (local ENU, z
    AMSL, the vehicle's and the grid's frame) holding one LINE_STRIP through ``points_m``
    (n, 3), replacing the entity's previous line; non-finite points are left out."""
    pts = np.asarray(points_m, dtype=float).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    return {"deletions": [], "entities": [{
        "timestamp": stamp(int(t_ns)), "frame_id": "world", "id": str(entity_id),
        "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
        "lines": [{
            "type": 0,  # LINE_STRIP
            "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
            "thickness": float(thickness_px), "scale_invariant": True,
            "points": [{"x": float(x), "y": float(y), "z": float(z)} for x, y, z in pts],
            "color": dict(zip("rgba", (float(c) for c in rgba))),
        }],
    }]}


def fence_payload(payload: Mapping[str, Any] | None) -> dict[str, Any]:
    """The /mission/fence message body: ``circles``, ``polygons`` and ``ceiling_m`` in local
    ENU (m, z AMSL), as :meth:`qpsfly.protocol.local_fence.LocalFence.to_payload` writes
    them; None: no fence (from now on)."""
    p = dict(payload or {})
    return {"circles": [dict(c) for c in p.get("circles", ())],
            "polygons": [dict(q) for q in p.get("polygons", ())],
            "ceiling_m": p.get("ceiling_m")}


def terrain_grid_payload(elevation_map: Any) -> dict[str, Any]:
    """The /terrain/grid message (foxglove.Grid, without ``timestamp``) of an ElevationMap.

    The DSM M as float32 LE: row r, column c is cell (i0 + c, j0 + r), the box centred at
    ((i0+c)D, (j0+r)D); the grid's pose is the corner ((i0 - 1/2) D, (j0 - 1/2) D, z_min) of
    cell (i0, j0), in "world" (local ENU, z AMSL) like the vehicle: Foxglove draws a Grid as
    a flat plane at its pose, coloured by the cell values, so the plane lies at the DSM's
    lowest return (m AMSL) under the vehicle instead of at 0 m, hundreds of metres below it.
    The cell values stay the DSM heights, m AMSL (the colour, and what ``qpsfly check`` reads
    back).
    """
    try:
        elevation = np.ascontiguousarray(elevation_map.elevation, dtype="<f4")
        i0, j0 = int(elevation_map.i0), int(elevation_map.j0)
        res = float(elevation_map.resolution)
    except AttributeError as exc:
        raise LogError(f"terrain_grid needs an ElevationMap ({exc})") from None
    if elevation.ndim != 2 or not res > 0:
        raise LogError(f"terrain_grid: bad map shape {elevation.shape} / resolution {res}")
    nx = elevation.shape[1]
    return {
        "frame_id": "world",
        "pose": {
            "position": {"x": (i0 - 0.5) * res, "y": (j0 - 0.5) * res,
                         "z": float(np.min(elevation))},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        },
        "column_count": int(nx),
        "cell_size": {"x": res, "y": res},
        "row_stride": int(nx * 4),
        "cell_stride": 4,
        "fields": [{"name": "elevation", "offset": 0, "type": 7}],
        "data": base64.b64encode(elevation.tobytes()).decode("ascii"),
    }


def _packet_of(msg: Any) -> bytes | None:
    """The MAVLink frame ``msg`` was packed into or parsed from; None if it has none or its
    message id is one the log's dialect does not know (then it is logged by ``to_dict()``)."""
    try:
        if msg.get_type().startswith("UNKNOWN"):
            return None
        packet = msg.get_msgbuf()
    except (AttributeError, TypeError):  # never packed: pymavlink has no buffer for it
        return None
    return bytes(packet) if packet else None


def _time_ns(t_ns: Any) -> int:
    if isinstance(t_ns, (bool, float)) or (
        isinstance(t_ns, np.generic) and t_ns.dtype.kind not in "iu"
    ):
        raise LogError(f"log times must be integer ns, got {t_ns!r}")
    try:
        t = int(t_ns)
    except (TypeError, ValueError):
        raise LogError(f"log times must be integer ns, got {t_ns!r}") from None
    if t < 0:
        raise LogError(f"log times must be >= 0 ns, got {t}")
    return t

