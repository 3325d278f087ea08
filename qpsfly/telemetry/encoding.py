"""JSON encoding of log messages: the per-sample layout, templates, and the general encoder.

The per-sample topics are encoded in bulk by :mod:`qpsfly.telemetry.fastjson` from one
value matrix per block of samples (:func:`sample_values`); its columns, topic by topic, are
the fields of the record declarations (:mod:`qpsfly.telemetry.records`), and the
message templates of the custom topics are generated from the same declarations. Foxglove's
topics (pose, transform, fix) have fixed templates following Foxglove's schemas.

Blocks the bulk encoder cannot take (a value with |v| >= 1e7) are formatted row by row
with ``%.12g`` (:func:`rows`). Every other message goes through :func:`dumps` (compact
JSON, ``allow_nan=False``, non-finite floats as ``null``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from qpsfly.errors import LogError
from qpsfly.telemetry.records import (
    RotorSpeedsRecord,
    SafetyExtremaRecord,
    SetpointStateRecord,
    TrackingErrorRecord,
    VehicleStateRecord,
    n_values,
    sample_template,
    value_columns,
)

__all__ = [
    "EXTREMA_TOPIC",
    "GPS_TOPIC",
    "SAMPLE_TOPICS",
    "SampleTopic",
    "dumps",
    "euler_to_quaternion",
    "finite_or_none",
    "metadata_record",
    "rows",
    "sample_values",
    "stamp",
]

NS = 1_000_000_000


def stamp(t_ns: int) -> dict[str, int]:
    """Integer ns -> Foxglove ``time`` ``{"sec", "nsec"}``."""
    return {"sec": t_ns // NS, "nsec": t_ns % NS}


# -- general messages ---------------------------------------------------------------------
def _json_default(obj: Any) -> Any:
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return list(bytes(obj))
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def finite_or_none(obj: Any) -> Any:
    """Recursively replace non-finite floats with None (JSON null)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite_or_none(obj.tolist())
    if isinstance(obj, np.floating):
        return finite_or_none(float(obj))
    return obj


_JSON = json.JSONEncoder(separators=(",", ":"), allow_nan=False, default=_json_default)


def dumps(obj: Any) -> bytes:
    """Compact JSON with ``allow_nan=False``; non-finite floats become null."""
    try:
        text = _JSON.encode(obj)
    except ValueError:
        text = _JSON.encode(finite_or_none(obj))
    return text.encode()


def metadata_record(value: Any) -> dict[str, str]:
    """A metadata value as MCAP wants it: str -> str, non-strings as compact JSON."""
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise LogError(f"log metadata must map names to dicts, got {type(value).__name__}")
    out = {}
    for key, v in value.items():
        out[str(key)] = v if isinstance(v, str) else dumps(finite_or_none(v)).decode()
    return out


# -- the per-sample topics ----------------------------------------------------------------
_TS = '{"timestamp":{"sec":%d,"nsec":%d},'
# Foxglove's topics: their schemas are Foxglove's, so their templates are written out here
POSE_T = (
    _TS + '"frame_id":"world","pose":{"position":{"x":%s,"y":%s,"z":%s},'
    '"orientation":{"x":%s,"y":%s,"z":%s,"w":%s}}}'
)
TF_T = (
    _TS + '"parent_frame_id":"world","child_frame_id":"base_link",'
    '"translation":{"x":%s,"y":%s,"z":%s},"rotation":{"x":%s,"y":%s,"z":%s,"w":%s}}'
)
GPS_T = (
    _TS + '"frame_id":"gps","latitude":%s,"longitude":%s,"altitude":%s,'
    '"position_covariance":[0,0,0,0,0,0,0,0,0],"position_covariance_type":0}'
)
STATE_T = sample_template(VehicleStateRecord)
SETPOINT_T = sample_template(SetpointStateRecord)
ERROR_T = sample_template(TrackingErrorRecord)
ROTOR_T = sample_template(RotorSpeedsRecord)
EXTREMA_T = sample_template(SafetyExtremaRecord)


@dataclass(frozen=True)
class SampleTopic:
    """One per-sample topic: its template, how many values, and non-finite handling.

    ``nullable``: a non-finite value is written as ``null`` (custom topics); otherwise the
    whole sample is skipped on that topic (Foxglove's schemas require numbers).
    """

    topic: str
    template: str
    n_values: int
    nullable: bool


SAMPLE_TOPICS: tuple[SampleTopic, ...] = (
    *(SampleTopic(r.TOPIC, sample_template(r), n_values(r), True) for r in (
        VehicleStateRecord, SetpointStateRecord, TrackingErrorRecord, RotorSpeedsRecord)),
    SampleTopic("/vehicle/pose", POSE_T, 7, False),
    SampleTopic("/tf", TF_T, 7, False),
)
GPS_TOPIC = SampleTopic("/vehicle/gps", GPS_T, 3, False)
EXTREMA_TOPIC = SampleTopic(SafetyExtremaRecord.TOPIC, EXTREMA_T, n_values(SafetyExtremaRecord),
                            True)

_STATE = value_columns(VehicleStateRecord)
_ERROR = value_columns(TrackingErrorRecord)
_ROTOR = value_columns(RotorSpeedsRecord)
# the reference (n, 5, 3) is the setpoint record's five fields in order
assert list(value_columns(SetpointStateRecord).values()) == [
    slice(3 * k, 3 * k + 3) for k in range(5)]


def _offsets(topics: tuple[SampleTopic, ...]) -> dict[str, int]:
    out, k = {}, 0
    for topic in topics:
        out[topic.topic] = k
        k += topic.n_values
    return out


def sample_values(pos: np.ndarray, vel: np.ndarray, eul: np.ndarray, omg: np.ndarray,
                  thr: np.ndarray, ref: np.ndarray, rot: np.ndarray, cmd: np.ndarray,
                  frame: Any | None) -> tuple[np.ndarray, tuple[SampleTopic, ...]]:
    """Every value of n samples in one matrix, topic by topic, and the topics in order.

    Parameters
    ----------
    pos, vel, eul, omg : (n, 3)
        Position (m, ENU), velocity (m/s), Euler angles (rad), body rates (rad/s).
    thr : (n,)
        Thrust, N.
    ref : (n, 5, 3)
        Reference position .. snap (m, m/s, m/s^2, m/s^3, m/s^4).
    rot, cmd : (n, 4)
        Applied and commanded rotor speeds, rad/s.
    frame : LocalFrame or None
        For /vehicle/gps (WGS84 degrees, metres AMSL); without it there is no GPS topic.

    Returns
    -------
    values : (n, m + 3) float
        The topics' values, then 3 free columns for /safety/extrema (filled by the caller
        when it encodes them with the samples).
    topics : tuple of SampleTopic
        The topics whose values fill the first m columns, in order.
    """
    topics = SAMPLE_TOPICS + ((GPS_TOPIC,) if frame is not None else ())
    off = _offsets(topics)
    n = pos.shape[0]
    m = sum(t.n_values for t in topics)
    vals = np.empty((n, m + EXTREMA_TOPIC.n_values))
    s = off[VehicleStateRecord.TOPIC]
    for name, data in (("position_m", pos), ("velocity_m_s", vel), ("euler_rad", eul),
                       ("angular_velocity_rad_s", omg)):
        c = _STATE[name]
        vals[:, s + c.start:s + c.stop] = data
    vals[:, s + _STATE["thrust_n"].start] = thr
    s = off[SetpointStateRecord.TOPIC]
    vals[:, s:s + 15] = ref.reshape(n, 15)
    s = off[TrackingErrorRecord.TOPIC]
    c = _ERROR["error_m"]
    err = np.subtract(pos, ref[:, 0, :], out=vals[:, s + c.start:s + c.stop])
    with np.errstate(invalid="ignore", over="ignore"):
        vals[:, s + _ERROR["norm_m"].start] = np.sqrt(np.sum(err * err, axis=1))
    s = off[RotorSpeedsRecord.TOPIC]
    for name, data in (("speeds_rad_s", rot), ("commanded_rad_s", cmd)):
        c = _ROTOR[name]
        vals[:, s + c.start:s + c.stop] = data
    s = off["/vehicle/pose"]
    vals[:, s:s + 3] = pos
    vals[:, s + 3:s + 7] = euler_to_quaternion(eul)
    vals[:, off["/tf"]:off["/tf"] + 7] = vals[:, s:s + 7]
    if frame is not None:
        s = off[GPS_TOPIC.topic]
        with np.errstate(invalid="ignore"):
            lat, lon, alt = frame.enu_to_geodetic(pos[:, 0], pos[:, 1], pos[:, 2])
        for k, v in enumerate((lat, lon, alt)):
            vals[:, s + k] = np.asarray(v, float).reshape(n)
    return vals, topics


def euler_to_quaternion(euler_rad: np.ndarray) -> np.ndarray:
    """3-2-1 Euler angles [phi, theta, psi] (..., 3) -> unit quaternion [x, y, z, w] (..., 4).

    The body-to-world rotation R = Rz(psi) Ry(theta) Rx(phi) of the paper's bases.
    """
    e = np.asarray(euler_rad, dtype=float)
    cr, sr = np.cos(e[..., 0] / 2), np.sin(e[..., 0] / 2)
    cp, sp = np.cos(e[..., 1] / 2), np.sin(e[..., 1] / 2)
    cy, sy = np.cos(e[..., 2] / 2), np.sin(e[..., 2] / 2)
    return np.stack(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ],
        axis=-1,
    )


_F = "%.12g"


def rows(template: str, t_ns: np.ndarray, values: np.ndarray, *, nullable: bool) -> list:
    """One JSON document per row with floats as ``%.12g`` (the bulk encoder's fallback);
    None where a row of a non-nullable topic is not finite."""
    sec = (t_ns // NS).tolist()
    nsec = (t_ns % NS).tolist()
    finite = np.isfinite(values).all(axis=1)
    cells = values.tolist()
    fast = template.replace("%s", _F)  # the two timestamp %d stay
    if finite.all():
        return [(fast % (s, ns, *row)).encode() for s, ns, row in zip(sec, nsec, cells)]
    out: list[bytes | None] = []
    for s, ns, row, ok in zip(sec, nsec, cells, finite.tolist()):
        if ok:
            out.append((fast % (s, ns, *row)).encode())
        elif nullable:
            text = [_F % v if math.isfinite(v) else "null" for v in row]
            out.append((template % (s, ns, *text)).encode())
        else:
            out.append(None)
    return out
