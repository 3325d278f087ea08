"""Every qpsfly log record, declared once.

Each custom topic's message is a frozen dataclass below; its fields, in order, are the JSON
keys of the message after ``timestamp``. From these declarations come

* the ``jsonschema`` schemas of the custom topics (:func:`json_schema`, used by
  :mod:`qpsfly.telemetry.schemas`);
* the writer's per-sample layout: which value columns each field occupies
  (:func:`value_columns`) and the %-template of a message (:func:`sample_template`, rendered
  in bulk by :mod:`qpsfly.telemetry.fastjson`);
* the field names the reader and ``qpsfly check`` use (:data:`NAN_CHECKED_FIELDS`, the
  attribute names of the classes).

The field metadata (:func:`number`, :func:`vector`, ...) says how a field is encoded.
Foxglove's well-known schemas are Foxglove's contract, not ours: they stay literal in
:mod:`qpsfly.telemetry.schemas`.

:class:`MissionPlanRecord` is the typed ``/mission/plan`` message;
:func:`mission_plan_record` is the one builder of it (ground side and vehicle side).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from types import SimpleNamespace
from typing import Any, ClassVar

import numpy as np

from qpsfly.errors import LogError

__all__ = [
    "CUSTOM_RECORDS",
    "NAN_CHECKED_FIELDS",
    "SAMPLE_RECORDS",
    "FenceCircleEnu",
    "FencePolygonEnu",
    "FieldKind",
    "MissionEventRecord",
    "MissionFenceRecord",
    "MissionPlanRecord",
    "PlanWaypoint",
    "RotorSpeedsRecord",
    "SafetyExtremaRecord",
    "SafetyViolationRecord",
    "SetpointStateRecord",
    "TrackingErrorRecord",
    "VehicleStateRecord",
    "field_names",
    "json_schema",
    "mission_plan_record",
    "record_fields",
    "sample_template",
    "value_columns",
]


class FieldKind(Enum):
    """How a record field is written in JSON."""

    NUMBER = "number"  # float; a non-finite value is null
    VECTOR = "vector"  # fixed-length list of NUMBER
    STRICT_NUMBER = "strict_number"  # float, never null
    NUMBER_LIST = "number_list"  # list of STRICT_NUMBER, any length
    INTEGER = "integer"
    OPTIONAL_INTEGER = "optional_integer"  # integer or null
    STRING = "string"
    OBJECT = "object"  # free-form JSON object
    RECORD_LIST = "record_list"  # list of a nested record (``item``)


_META = "qpsfly"


@dataclass(frozen=True)
class FieldSpec:
    """The encoding of one record field (dataclass field metadata)."""

    kind: FieldKind
    size: int = 0  # VECTOR length
    description: str = ""
    required: bool = True
    nan_checked: bool = True  # part of check's "no NaN" row (sample records)
    item: type | None = None  # RECORD_LIST element type
    min_items: int = 0


def _field(kind: FieldKind, default: Any = dataclasses.MISSING, **spec: Any) -> Any:
    meta = {_META: FieldSpec(kind, **spec)}
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def number(description: str = "") -> Any:
    """A float field (unit in the name); non-finite -> null."""
    return _field(FieldKind.NUMBER, description=description)


def vector(size: int, description: str = "", *, nan_checked: bool = True) -> Any:
    """A fixed-length float array field."""
    return _field(FieldKind.VECTOR, size=size, description=description, nan_checked=nan_checked)


# -- the per-sample records (written in bulk by FlightLog.samples / block_extrema) --------
@dataclass(frozen=True)
class VehicleStateRecord:
    """/vehicle/state: the flown state at a sample."""

    TOPIC: ClassVar[str] = "/vehicle/state"
    SCHEMA: ClassVar[str] = "qpsfly.VehicleState"
    DESCRIPTION: ClassVar[str] = ""
    position_m: tuple[float, float, float] = vector(3, "local ENU, z AMSL")
    velocity_m_s: tuple[float, float, float] = vector(3)
    euler_rad: tuple[float, float, float] = vector(3, "[phi, theta, psi], 3-2-1")
    angular_velocity_rad_s: tuple[float, float, float] = vector(3, "body axes")
    thrust_n: float = number()


@dataclass(frozen=True)
class SetpointStateRecord:
    """/setpoint/state: the reference and its derivatives at a sample."""

    TOPIC: ClassVar[str] = "/setpoint/state"
    SCHEMA: ClassVar[str] = "qpsfly.SetpointState"
    DESCRIPTION: ClassVar[str] = ""
    position_m: tuple[float, float, float] = vector(3)
    velocity_m_s: tuple[float, float, float] = vector(3)
    acceleration_m_s2: tuple[float, float, float] = vector(3)
    jerk_m_s3: tuple[float, float, float] = vector(3)
    # the snap feed-forward has never been part of the "no NaN" row; kept so the verdicts
    # of qpsfly check do not change with this declaration
    snap_m_s4: tuple[float, float, float] = vector(3, nan_checked=False)


@dataclass(frozen=True)
class TrackingErrorRecord:
    """/control/tracking_error: position minus reference, and its norm."""

    TOPIC: ClassVar[str] = "/control/tracking_error"
    SCHEMA: ClassVar[str] = "qpsfly.TrackingError"
    DESCRIPTION: ClassVar[str] = ""
    error_m: tuple[float, float, float] = vector(3, "position minus reference")
    norm_m: float = number()


@dataclass(frozen=True)
class RotorSpeedsRecord:
    """/actuators/rotor_speeds: applied and commanded rotor speeds."""

    TOPIC: ClassVar[str] = "/actuators/rotor_speeds"
    SCHEMA: ClassVar[str] = "qpsfly.RotorSpeeds"
    DESCRIPTION: ClassVar[str] = ""
    speeds_rad_s: tuple[float, float, float, float] = vector(
        4, "applied (after the plant's clip)")
    commanded_rad_s: tuple[float, float, float, float] = vector(
        4, "commanded; negative = -sqrt|s^2| of an infeasible s^2")


@dataclass(frozen=True)
class SafetyExtremaRecord:
    """/safety/extrema: extrema over every physics step of a block."""

    TOPIC: ClassVar[str] = "/safety/extrema"
    SCHEMA: ClassVar[str] = "qpsfly.SafetyExtrema"
    DESCRIPTION: ClassVar[str] = (
        "extrema over every physics step of the block ending at this time")
    max_rotor_speed_rad_s: float = number()
    min_rotor_speed_rad_s: float = number()
    max_tracking_error_m: float = number()


# -- occasional records --------------------------------------------------------------------
@dataclass(frozen=True)
class MissionEventRecord:
    """/mission/events: armed, mode, mission_start, waypoint_reached, ..."""

    TOPIC: ClassVar[str] = "/mission/events"
    SCHEMA: ClassVar[str] = "qpsfly.MissionEvent"
    DESCRIPTION: ClassVar[str] = ""
    event: str = _field(FieldKind.STRING)
    seq: int | None = _field(FieldKind.OPTIONAL_INTEGER, None)
    mode: str = _field(FieldKind.STRING, "")
    text: str = _field(FieldKind.STRING, "")


@dataclass(frozen=True)
class SafetyViolationRecord:
    """/safety/violations: a bound the vehicle's monitor saw violated."""

    TOPIC: ClassVar[str] = "/safety/violations"
    SCHEMA: ClassVar[str] = "qpsfly.SafetyViolation"
    DESCRIPTION: ClassVar[str] = ""
    kind: str = _field(FieldKind.STRING)
    value: float = number()
    limit: float = number()


@dataclass(frozen=True)
class PlanWaypoint:
    """One planned waypoint of /mission/plan: ENU metres, ``t`` s after mission start."""

    seq: int | None = _field(FieldKind.OPTIONAL_INTEGER, required=False)
    x: float = _field(FieldKind.STRICT_NUMBER)
    y: float = _field(FieldKind.STRICT_NUMBER)
    z: float = _field(FieldKind.STRICT_NUMBER)
    t: float = _field(FieldKind.STRICT_NUMBER, description="planned arrival, s after mission start")


@dataclass(frozen=True)
class MissionPlanRecord:
    """/mission/plan: the plan flown from a mission start.

    Attributes
    ----------
    waypoints : tuple of PlanWaypoint
        Mission seq (or waypoint index), ENU position (m), arrival time (s after start).
    leg_durations_s : tuple of float
        Duration of each leg, s.
    parameters : dict
        Free-form JSON object (vehicle parameters, control law, delta...).
    mission_start_ns : int
        Simulated time of the mission start, ns.
    """

    TOPIC: ClassVar[str] = "/mission/plan"
    SCHEMA: ClassVar[str] = "qpsfly.MissionPlan"
    DESCRIPTION: ClassVar[str] = ""
    waypoints: tuple[PlanWaypoint, ...] = _field(FieldKind.RECORD_LIST, item=PlanWaypoint,
                                                 min_items=1)
    leg_durations_s: tuple[float, ...] = _field(FieldKind.NUMBER_LIST, required=False)
    parameters: dict[str, Any] = _field(  # noqa: RUF009 - a dataclasses.field, no default
        FieldKind.OBJECT, required=False)
    mission_start_ns: int = _field(FieldKind.INTEGER)

    def to_payload(self) -> dict[str, Any]:
        """The message's JSON object without ``timestamp`` (keys as logged since v1)."""
        return {
            "waypoints": [{"seq": w.seq, "x": w.x, "y": w.y, "z": w.z, "t": w.t}
                          for w in self.waypoints],
            "leg_durations_s": list(self.leg_durations_s),
            "parameters": dict(self.parameters),
            "mission_start_ns": self.mission_start_ns,
        }


@dataclass(frozen=True)
class FenceCircleEnu:
    """One fence circle of /mission/fence: zone, centre (ENU m), radius (m)."""

    zone: str = _field(FieldKind.STRING, description="inclusion or exclusion")
    x: float = _field(FieldKind.STRICT_NUMBER)
    y: float = _field(FieldKind.STRICT_NUMBER)
    radius_m: float = _field(FieldKind.STRICT_NUMBER)


@dataclass(frozen=True)
class FencePolygonEnu:
    """One fence polygon of /mission/fence: zone, vertices x0, y0, x1, y1, ... (ENU m)."""

    zone: str = _field(FieldKind.STRING, description="inclusion or exclusion")
    vertices: tuple[float, ...] = _field(FieldKind.NUMBER_LIST,
                                         description="x0, y0, x1, y1, ... ENU m")


@dataclass(frozen=True)
class MissionFenceRecord:
    """/mission/fence: the fence the vehicle enforces from this message on (local ENU m,
    z AMSL); no circle, polygon or ceiling: no fence."""

    TOPIC: ClassVar[str] = "/mission/fence"
    SCHEMA: ClassVar[str] = "qpsfly.MissionFence"
    DESCRIPTION: ClassVar[str] = ""
    circles: tuple[FenceCircleEnu, ...] = _field(FieldKind.RECORD_LIST, item=FenceCircleEnu)
    polygons: tuple[FencePolygonEnu, ...] = _field(FieldKind.RECORD_LIST, item=FencePolygonEnu)
    ceiling_m: float | None = number("m AMSL, null: no ceiling")


def mission_plan_record(
    seqs: Sequence[int | None],
    positions_m: Any,
    arrival_times_s: Sequence[float],
    leg_durations_s: Sequence[float | None],
    parameters: Mapping[str, Any] | None,
    mission_start_ns: int,
) -> MissionPlanRecord:
    """The one builder of the /mission/plan record (ground station and vehicle).

    Parameters
    ----------
    seqs : sequence of int or None, (n,)
        Mission seq of each waypoint (home 0, then the NAV items), or the waypoint index
        when there is no mission (offboard).
    positions_m : array-like, (n, 3)
        Waypoint positions, local ENU metres (z AMSL).
    arrival_times_s : sequence of float, (n,)
        Planned arrival at each waypoint, s after the mission start.
    leg_durations_s : sequence of float or None
        Leg durations, s; ``None`` entries (legs without a recovered duration) are dropped.
    parameters : mapping or None
        JSON-serialisable parameters the plan assumed (empty when None).
    mission_start_ns : int
        Simulated time of the mission start, ns.

    Returns
    -------
    MissionPlanRecord

    Raises
    ------
    LogError
        Lengths disagree, positions are not (n, 3), or a value is not a number.

    Examples
    --------
    The ground station (``qpsfly fly``), from a Plan::

        mission_plan_record([0, *route.seqs], plan.positions_enu, plan.arrival_times_s,
                            plan.durations_s, plan.parameters, start_ns)

    The vehicle at a mission start (times made relative to it)::

        mission_plan_record(seqs[first:], wps, np.asarray(arrivals_s) - t_start_s,
                            durations, {"params": ..., "law": ..., "delta_m": ...}, t_ns)
    """
    try:
        pos = np.asarray(positions_m, dtype=float).reshape(-1, 3) if len(seqs) else \
            np.zeros((0, 3))
        times = [float(t) for t in arrival_times_s]
        durations = tuple(float(d) for d in leg_durations_s if d is not None)
        start = int(mission_start_ns)
    except (TypeError, ValueError) as exc:
        raise LogError(f"mission plan: {exc}") from None
    if not (len(seqs) == pos.shape[0] == len(times)):
        raise LogError(f"mission plan: {len(seqs)} seqs, {pos.shape[0]} positions, "
                       f"{len(times)} arrival times")
    waypoints = tuple(
        PlanWaypoint(None if q is None else int(q), float(p[0]), float(p[1]), float(p[2]), t)
        for q, p, t in zip(seqs, pos, times))
    return MissionPlanRecord(waypoints, durations, dict(parameters or {}), start)


# -- the declarations as data --------------------------------------------------------------
SAMPLE_RECORDS: tuple[type, ...] = (VehicleStateRecord, SetpointStateRecord,
                                    TrackingErrorRecord, RotorSpeedsRecord)
CUSTOM_RECORDS: tuple[type, ...] = (*SAMPLE_RECORDS, SafetyExtremaRecord, MissionEventRecord,
                                    SafetyViolationRecord, MissionPlanRecord,
                                    MissionFenceRecord)


def record_fields(record: type) -> list[tuple[str, FieldSpec]]:
    """(name, spec) of each JSON field of a record class, in message order."""
    return [(f.name, f.metadata[_META]) for f in dataclasses.fields(record)]


def field_names(record: type) -> SimpleNamespace:
    """The record's JSON field names as attributes (``field_names(R).norm_m == "norm_m"``),
    so that users of a field name it through its declaration: a typo is an AttributeError."""
    return SimpleNamespace(**{name: name for name, _ in record_fields(record)})


def value_columns(record: type) -> dict[str, slice]:
    """Field name -> its columns in the writer's value row of a numeric record."""
    out: dict[str, slice] = {}
    k = 0
    for name, spec in record_fields(record):
        if spec.kind is FieldKind.VECTOR:
            out[name] = slice(k, k + spec.size)
            k += spec.size
        elif spec.kind is FieldKind.NUMBER:
            out[name] = slice(k, k + 1)
            k += 1
        else:
            raise LogError(f"{record.__name__}.{name} is not a numeric field")
    return out


def n_values(record: type) -> int:
    """Number of float values of a numeric record."""
    return sum(s.stop - s.start for s in value_columns(record).values())


def sample_template(record: type) -> str:
    """The message's %-template: ``%d`` sec, ``%d`` nsec, then one ``%s`` per value."""
    parts = ['{"timestamp":{"sec":%d,"nsec":%d}']
    for name, spec in record_fields(record):
        cell = "[" + ",".join(["%s"] * spec.size) + "]" if spec.kind is FieldKind.VECTOR \
            else "%s"
        value_columns(record)  # refuses a non-numeric record
        parts.append(f'"{name}":{cell}')
    return ",".join(parts) + "}"


#: topic -> the fields ``qpsfly check`` requires to be finite (its "no NaN" row).
NAN_CHECKED_FIELDS: dict[str, tuple[str, ...]] = {
    r.TOPIC: tuple(name for name, spec in record_fields(r) if spec.nan_checked)
    for r in SAMPLE_RECORDS
}

_NUMBER_OR_NULL = {"type": ["number", "null"]}


def _property(spec: FieldSpec) -> dict[str, Any]:
    kind = spec.kind
    if kind is FieldKind.NUMBER:
        out: dict[str, Any] = dict(_NUMBER_OR_NULL)
    elif kind is FieldKind.VECTOR:
        out = {"type": "array", "items": dict(_NUMBER_OR_NULL), "minItems": spec.size,
               "maxItems": spec.size}
    elif kind is FieldKind.STRICT_NUMBER:
        out = {"type": "number"}
    elif kind is FieldKind.NUMBER_LIST:
        out = {"type": "array", "items": {"type": "number"}}
    elif kind is FieldKind.INTEGER:
        out = {"type": "integer"}
    elif kind is FieldKind.OPTIONAL_INTEGER:
        out = {"type": ["integer", "null"]}
    elif kind is FieldKind.STRING:
        out = {"type": "string"}
    elif kind is FieldKind.OBJECT:
        out = {"type": "object"}
    else:  # RECORD_LIST
        out = {"type": "array", "items": _object_schema(spec.item)}
        if spec.min_items:
            out["minItems"] = spec.min_items
    if spec.description:
        out["description"] = spec.description
    return out


def _object_schema(record: type) -> dict[str, Any]:
    fields = record_fields(record)
    return {"type": "object",
            "properties": {name: _property(spec) for name, spec in fields},
            "required": [name for name, spec in fields if spec.required]}


#: Foxglove's ``time`` (a message's ``timestamp``), as in Foxglove's JSON schemas.
TIME_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
    "required": ["sec", "nsec"],
}


def json_schema(record: type) -> dict[str, Any]:
    """The jsonschema (draft 2020-12) of a record class's messages, titled ``SCHEMA``."""
    body = _object_schema(record)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": record.SCHEMA,
        "description": record.DESCRIPTION,
        "type": "object",
        "properties": {"timestamp": TIME_SCHEMA, **body["properties"]},
        "required": ["timestamp", *body["required"]],
    }

