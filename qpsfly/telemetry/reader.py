"""Read a flight log back: per-topic numpy arrays on simulated time, with CRC validation.

``open_log(path)`` reads a complete file through mcap's seeking reader
(``make_reader(..., validate_crcs=True)``); ``open_log(path, recover=True)`` reads a file
whose writer was killed (no summary, no footer) record by record up to the end of the last
complete, CRC-valid record, and reports what was lost in :class:`RecoveryInfo`.
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from zstandard import ZstdError  # the decompressor mcap uses: its errors are LogErrors too

from qpsfly.errors import LogError
from qpsfly.telemetry.records import MissionEventRecord, field_names

__all__ = ["FlightLogData", "LogEvent", "RecoveryInfo", "Series", "TopicData", "open_log"]

_EVENT = field_names(MissionEventRecord)
_READ_ERRORS = (McapError, CRCValidationError, struct.error, ZstdError, ValueError,
                UnicodeDecodeError, EOFError, KeyError)


@dataclass(frozen=True)
class LogEvent:
    """One /mission/events record (fields of
    :class:`~qpsfly.telemetry.records.MissionEventRecord`)."""

    t_ns: int
    event: str
    seq: int | None = None
    mode: str = ""
    text: str = ""


@dataclass(frozen=True)
class RecoveryInfo:
    """What a recovering read found and lost.

    Attributes
    ----------
    file_size_bytes : int
    good_bytes : int
        Offset just past the last complete, CRC-valid record read.
    lost_bytes : int
        ``file_size_bytes - good_bytes``: the partial record at the tail.
    summary_missing, footer_missing : bool
    chunks_read, messages_read : int
    stop_reason : str
        Why reading stopped ("end of file", "truncated Chunk record", "chunk CRC mismatch"...).
    """

    file_size_bytes: int
    good_bytes: int
    lost_bytes: int
    summary_missing: bool
    footer_missing: bool
    chunks_read: int
    messages_read: int
    stop_reason: str
    last_log_time_ns: int | None = None

    def describe(self) -> str:
        if not self.footer_missing and self.lost_bytes == 0:
            return (f"complete file: {self.messages_read} messages in {self.chunks_read} "
                    "chunks, nothing lost")
        last = ("none" if self.last_log_time_ns is None
                else f"{self.last_log_time_ns / 1e9:.3f} s")
        return (
            f"recovered {self.messages_read} messages from {self.chunks_read} complete chunks "
            f"({self.good_bytes} of {self.file_size_bytes} bytes); lost {self.lost_bytes} "
            f"bytes after the last good record ({self.stop_reason}); summary "
            f"{'missing' if self.summary_missing else 'present'}, footer "
            f"{'missing' if self.footer_missing else 'present'}; last message at {last}"
        )

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _get(doc: Any, path: tuple[str, ...]) -> Any:
    for key in path:
        doc = doc[key]
    return doc


@dataclass(frozen=True, eq=False)
class TopicData:
    """All messages of one topic, in file order.

    Attributes
    ----------
    topic, schema_name : str
    t_ns : ndarray of int64, shape (n,)
        log_time of each message (simulated ns).
    raw : tuple of bytes
        The JSON payloads (decoded lazily by :attr:`messages`).
    """

    topic: str
    schema_name: str
    t_ns: np.ndarray
    raw: tuple[bytes, ...] = ()

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def t_s(self) -> np.ndarray:
        """Time in seconds, float (n,)."""
        return self.t_ns / 1e9

    @cached_property
    def messages(self) -> list[dict[str, Any]]:
        """Decoded JSON documents, (n,)."""
        try:
            return [json.loads(b) for b in self.raw]
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise LogError(f"{self.topic}: a message is not valid JSON ({exc})") from None

    def values(self, name: str) -> list[Any]:
        """The raw JSON values of a field (dotted path for nested fields)."""
        path = tuple(name.split("."))
        try:
            return [_get(m, path) for m in self.messages]
        except (KeyError, TypeError, IndexError):
            raise LogError(f"{self.topic}: messages have no field {name!r}") from None

    def field(self, name: str) -> np.ndarray:
        """A numeric field as float64 array (n, ...); JSON null -> NaN.

        ``log.topic("/vehicle/state").field("position_m")`` -> (n, 3).
        """
        vals = self.values(name)
        if not vals:
            return np.zeros((0,), dtype=float)
        try:
            return np.array(vals, dtype=float)
        except (TypeError, ValueError):
            raise LogError(f"{self.topic}: field {name!r} is not numeric / not rectangular") \
                from None


class Series(NamedTuple):
    """A numeric field over simulated time (:meth:`FlightLogData.series`)."""

    t_s: np.ndarray
    values: np.ndarray


@dataclass(frozen=True, eq=False)
class FlightLogData:
    """A flight log read back.

    Attributes
    ----------
    path : Path
    profile, library : str
        From the MCAP header.
    metadata : dict[str, dict[str, str]]
        The file's metadata records by name (mission, parameters, limits, run, qpsfly_log).
    schemas : dict[str, dict]
        Topic -> its channel's JSON schema (decoded).
    order_violations : dict[str, int]
        Topic -> number of messages whose log_time is smaller than the previous one's in
        file order (0 for a well-formed log).
    recovery : RecoveryInfo or None
        Set when read with ``recover=True``.
    """

    path: Path
    profile: str
    library: str
    metadata: dict[str, dict[str, str]]
    schemas: dict[str, dict[str, Any]]
    order_violations: dict[str, int]
    _topics: dict[str, TopicData] = field(repr=False, default_factory=dict)
    recovery: RecoveryInfo | None = None

    @property
    def topics(self) -> list[str]:
        """Topic names present, sorted."""
        return sorted(self._topics)

    def has_topic(self, name: str) -> bool:
        return name in self._topics

    def topic(self, name: str) -> TopicData:
        """Messages of one topic; a LogError naming the topics present if absent."""
        try:
            return self._topics[name]
        except KeyError:
            raise LogError(
                f"{self.path}: no topic {name!r} (present: {', '.join(self.topics) or 'none'})"
            ) from None

    def get(self, name: str) -> TopicData | None:
        return self._topics.get(name)

    def series(self, topic: str, field_name: str, *, t0: float | None = None,
               t1: float | None = None) -> Series:
        """One numeric field of a topic over simulated time.

        Parameters
        ----------
        topic : str
            e.g. ``"/vehicle/state"``; a LogError naming the topics present if absent.
        field_name : str
            e.g. ``"velocity_m_s"`` (dotted path for nested fields); JSON null -> NaN.
        t0, t1 : float, optional
            Keep samples with ``t0 <= t <= t1``, simulated seconds (log_time / 1e9).

        Returns
        -------
        Series
            ``t_s`` (n,) seconds and ``values`` (n, ...) as float64 arrays.
        """
        td = self.topic(topic)
        t = td.t_s
        values = td.field(field_name)
        keep = np.ones(t.shape, dtype=bool)
        if t0 is not None:
            keep &= t >= t0
        if t1 is not None:
            keep &= t <= t1
        return Series(t[keep], values[keep] if len(values) else values)

    @property
    def message_counts(self) -> dict[str, int]:
        return {name: len(td) for name, td in sorted(self._topics.items())}

    @cached_property
    def events(self) -> list[LogEvent]:
        """/mission/events as records, in file order."""
        td = self._topics.get(MissionEventRecord.TOPIC)
        if td is None:
            return []
        f = _EVENT
        out = []
        for t, m in zip(td.t_ns.tolist(), td.messages):
            seq = m.get(f.seq)
            out.append(LogEvent(int(t), str(m.get(f.event, "")),
                                None if seq is None else int(seq),
                                str(m.get(f.mode, "")), str(m.get(f.text, ""))))
        return out

    def limits(self) -> dict[str, float]:
        """The ``limits`` metadata record as floats (keys that do not parse are left out)."""
        out = {}
        for key, value in self.metadata.get("limits", {}).items():
            try:
                out[key] = float(value)
            except (TypeError, ValueError):
                continue
        return out

    def metadata_json(self, name: str) -> dict[str, Any]:
        """A metadata record with each value JSON-decoded where it is JSON."""
        out: dict[str, Any] = {}
        for key, value in self.metadata.get(name, {}).items():
            try:
                out[key] = json.loads(value)
            except (TypeError, ValueError):
                out[key] = value
        return out


class _Collector:
    """Accumulates messages per channel in file order."""

    def __init__(self) -> None:
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.times: dict[int, list[int]] = {}
        self.data: dict[int, list[bytes]] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.messages = 0
        self.last_time: int | None = None

    def add(self, channel_id: int, log_time: int, data: bytes) -> None:
        self.times.setdefault(channel_id, []).append(log_time)
        self.data.setdefault(channel_id, []).append(data)
        self.messages += 1
        if self.last_time is None or log_time > self.last_time:
            self.last_time = log_time

    def build(self, path: Path, profile: str, library: str,
              recovery: RecoveryInfo | None) -> FlightLogData:
        topics: dict[str, TopicData] = {}
        schemas: dict[str, dict[str, Any]] = {}
        order: dict[str, int] = {}
        for cid, channel in self.channels.items():
            schema = self.schemas.get(channel.schema_id)
            schema_name = schema.name if schema is not None else ""
            if schema is not None and schema.encoding == "jsonschema":
                try:
                    schemas[channel.topic] = json.loads(schema.data)
                except (json.JSONDecodeError, UnicodeDecodeError):
                    raise LogError(f"{path}: schema {schema_name!r} is not JSON") from None
            t = np.asarray(self.times.get(cid, []), dtype=np.int64)
            order[channel.topic] = int(np.count_nonzero(np.diff(t) < 0)) if t.size > 1 else 0
            if channel.message_encoding != "json":
                raise LogError(f"{path}: topic {channel.topic} is {channel.message_encoding!r}, "
                               "not JSON: not a qpsfly log")
            topics[channel.topic] = TopicData(channel.topic, schema_name, t,
                                              tuple(self.data.get(cid, [])))
        return FlightLogData(path, profile, library, self.metadata, schemas, order, topics,
                             recovery)


def open_log(path: str | Path, *, recover: bool = False) -> FlightLogData:
    """Read a flight log (see module docs). Every failure is a one-line :class:`LogError`.

    Parameters
    ----------
    path : str or Path
    recover : bool
        Read a file without summary/footer (writer killed) up to its last complete chunk.
    """
    path = Path(path)
    try:
        size = os.path.getsize(path)
        f = open(path, "rb")  # noqa: SIM115 - closed below
    except FileNotFoundError:
        raise LogError(f"{path}: log file not found") from None
    except IsADirectoryError:
        raise LogError(f"{path}: is a directory, not a log file") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot read log ({exc.strerror or exc})") from None
    with f:
        if size < 8 or f.read(8) != b"\x89MCAP0\r\n":
            raise LogError(f"{path}: not an MCAP file (bad magic)")
        f.seek(0)
        if recover:
            return _read_recovering(path, f, size)
        return _read_complete(path, f)


def _read_complete(path: Path, f: Any) -> FlightLogData:
    col = _Collector()
    try:
        reader = make_reader(f, validate_crcs=True)
        header = reader.get_header()
        summary = reader.get_summary()
    except _READ_ERRORS as exc:
        raise LogError(
            f"{path}: incomplete or corrupt MCAP ({_why(exc)}); "
            "if the writer was killed, read it with --recover"
        ) from None
    if summary is None:
        raise LogError(f"{path}: MCAP has no summary (writer killed?); read it with --recover")
    try:
        col.schemas.update(summary.schemas)
        col.channels.update(summary.channels)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            col.add(message.channel_id, message.log_time, message.data)
        for record in reader.iter_metadata():
            col.metadata[record.name] = dict(record.metadata)
    except _READ_ERRORS as exc:
        raise LogError(f"{path}: corrupt MCAP data ({_why(exc)})") from None
    return col.build(path, header.profile, header.library, None)


def _read_recovering(path: Path, f: Any, size: int) -> FlightLogData:
    col = _Collector()
    profile = library = ""
    good = 0
    chunks = 0
    footer = summary = False
    data_end = False
    reason = "end of file"
    reader = StreamReader(f, emit_chunks=True, validate_crcs=True)
    records = reader.records
    while True:
        try:
            record = next(records)
        except StopIteration:
            good = f.tell()  # past the closing magic
            break
        except _READ_ERRORS as exc:
            reason = _why(exc)
            break
        if isinstance(record, Chunk):
            try:
                inner = breakup_chunk(record, validate_crc=True)
            except _READ_ERRORS as exc:
                reason = f"bad chunk: {_why(exc)}"
                break
            chunks += 1
            for r in inner:
                _take(col, r)
        elif isinstance(record, DataEnd):
            data_end = True
        elif isinstance(record, Footer):
            footer = True
        elif data_end and isinstance(record, (Schema, Channel)):
            summary = True  # repeated in the summary section; already known
        else:
            if hasattr(record, "profile"):
                profile, library = record.profile, record.library
            _take(col, record)
        good = f.tell()
    info = RecoveryInfo(
        file_size_bytes=size,
        good_bytes=good,
        lost_bytes=size - good,
        summary_missing=not (data_end and (summary or footer)),
        footer_missing=not footer,
        chunks_read=chunks,
        messages_read=col.messages,
        stop_reason=reason,
        last_log_time_ns=col.last_time,
    )
    return col.build(path, profile, library, info)


def _take(col: _Collector, record: Any) -> None:
    if isinstance(record, Message):
        col.add(record.channel_id, record.log_time, record.data)
    elif isinstance(record, Schema):
        col.schemas[record.id] = record
    elif isinstance(record, Channel):
        col.channels[record.id] = record
    elif isinstance(record, Metadata):
        col.metadata[record.name] = dict(record.metadata)


def _why(exc: BaseException) -> str:
    name = type(exc).__name__
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if name == "EndOfFile":
        return "truncated record at end of file"
    return f"{name}: {text}" if text else name
