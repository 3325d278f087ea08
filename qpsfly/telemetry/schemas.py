"""JSON schemas of every log topic (the MCAP contract in DESIGN.md).

Custom topics have hand-written ``jsonschema`` schemas named ``qpsfly.<Name>``; Foxglove's
well-known schemas (``foxglove.FrameTransform``, ``PoseInFrame``, ``LocationFix``, ``Grid``,
``Log``) follow Foxglove's published JSON schemas, so Foxglove's panels (3D, Map, Log, Plot)
understand them. MAVLink topics get one schema per message type, derived from pymavlink's
field list (:func:`mavlink_schema`).

Non-finite numbers
------------------
The writer never emits NaN or infinity (``json.dumps(allow_nan=False)`` is not bypassed):
a non-finite float is written as JSON ``null``. Every float field of the custom schemas
therefore has type ``["number", "null"]``; the reader turns ``null`` back into NaN and
``qpsfly check`` fails its "no NaN" row on it. A diverged simulation thus still leaves a
complete, valid log that says where it diverged.
"""

from __future__ import annotations

import json
from functools import cache
from typing import Any

__all__ = [
    "NUMBER",
    "SCHEMAS",
    "TOPIC_SCHEMA",
    "mavlink_schema",
    "schema_bytes",
]

NUMBER: dict[str, Any] = {"type": ["number", "null"]}
INTEGER: dict[str, Any] = {"type": "integer"}
STRING: dict[str, Any] = {"type": "string"}


def _vec(n: int, description: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {"type": "array", "items": NUMBER, "minItems": n, "maxItems": n}
    if description:
        out["description"] = description
    return out


def _obj(properties: dict[str, Any], *, title: str, description: str = "") -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": list(properties),
    }


# -- Foxglove building blocks (as in foxglove/schemas' JSON schemas) ---------------------
_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
    "required": ["sec", "nsec"],
}
_VECTOR3 = {
    "type": "object",
    "title": "foxglove.Vector3",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
    "required": ["x", "y", "z"],
}
_VECTOR2 = {
    "type": "object",
    "title": "foxglove.Vector2",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}},
    "required": ["x", "y"],
}
_QUATERNION = {
    "type": "object",
    "title": "foxglove.Quaternion",
    "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")},
    "required": ["x", "y", "z", "w"],
}
_POSE = {
    "type": "object",
    "title": "foxglove.Pose",
    "properties": {"position": _VECTOR3, "orientation": _QUATERNION},
    "required": ["position", "orientation"],
}

FOXGLOVE_FRAME_TRANSFORM = _obj(
    {
        "timestamp": _TIME,
        "parent_frame_id": STRING,
        "child_frame_id": STRING,
        "translation": _VECTOR3,
        "rotation": _QUATERNION,
    },
    title="foxglove.FrameTransform",
    description="A transform between two reference frames in 3D space",
)
FOXGLOVE_POSE_IN_FRAME = _obj(
    {"timestamp": _TIME, "frame_id": STRING, "pose": _POSE},
    title="foxglove.PoseInFrame",
    description="A timestamped pose for an object or reference frame in 3D space",
)
FOXGLOVE_LOCATION_FIX = _obj(
    {
        "timestamp": _TIME,
        "frame_id": STRING,
        "latitude": {"type": "number"},
        "longitude": {"type": "number"},
        "altitude": {"type": "number"},
        "position_covariance": {
            "type": "array",
            "items": {"type": "number"},
            "minItems": 9,
            "maxItems": 9,
        },
        "position_covariance_type": {"type": "integer", "enum": [0, 1, 2, 3]},
    },
    title="foxglove.LocationFix",
    description="A navigation satellite fix for any Global Navigation Satellite System",
)
FOXGLOVE_GRID = _obj(
    {
        "timestamp": _TIME,
        "frame_id": STRING,
        "pose": _POSE,
        "column_count": {"type": "integer", "minimum": 0},
        "cell_size": _VECTOR2,
        "row_stride": {"type": "integer", "minimum": 0},
        "cell_stride": {"type": "integer", "minimum": 0},
        "fields": {
            "type": "array",
            "items": {
                "type": "object",
                "title": "foxglove.PackedElementField",
                "properties": {
                    "name": STRING,
                    "offset": {"type": "integer", "minimum": 0},
                    "type": {"type": "integer", "enum": list(range(9))},
                },
                "required": ["name", "offset", "type"],
            },
        },
        "data": {"type": "string", "contentEncoding": "base64"},
    },
    title="foxglove.Grid",
    description="A 2D grid of data (here: the DSM, float32 metres AMSL)",
)
FOXGLOVE_LOG = _obj(
    {
        "timestamp": _TIME,
        "level": {"type": "integer", "enum": [0, 1, 2, 3, 4, 5]},
        "message": STRING,
        "name": STRING,
        "file": STRING,
        "line": {"type": "integer", "minimum": 0},
    },
    title="foxglove.Log",
    description="A log message",
)

# -- custom topics ------------------------------------------------------------------------
VEHICLE_STATE = _obj(
    {
        "timestamp": _TIME,
        "position_m": _vec(3, "local ENU, z AMSL"),
        "velocity_m_s": _vec(3),
        "euler_rad": _vec(3, "[phi, theta, psi], 3-2-1"),
        "angular_velocity_rad_s": _vec(3, "body axes"),
        "thrust_n": NUMBER,
    },
    title="qpsfly.VehicleState",
)
SETPOINT_STATE = _obj(
    {
        "timestamp": _TIME,
        "position_m": _vec(3),
        "velocity_m_s": _vec(3),
        "acceleration_m_s2": _vec(3),
        "jerk_m_s3": _vec(3),
        "snap_m_s4": _vec(3),
    },
    title="qpsfly.SetpointState",
)
TRACKING_ERROR = _obj(
    {"timestamp": _TIME, "error_m": _vec(3, "position minus reference"), "norm_m": NUMBER},
    title="qpsfly.TrackingError",
)
ROTOR_SPEEDS = _obj(
    {
        "timestamp": _TIME,
        "speeds_rad_s": _vec(4, "applied (after the plant's clip)"),
        "commanded_rad_s": _vec(4, "commanded; negative = -sqrt|s^2| of an infeasible s^2"),
    },
    title="qpsfly.RotorSpeeds",
)
SAFETY_EXTREMA = _obj(
    {
        "timestamp": _TIME,
        "max_rotor_speed_rad_s": NUMBER,
        "min_rotor_speed_rad_s": NUMBER,
        "max_tracking_error_m": NUMBER,
    },
    title="qpsfly.SafetyExtrema",
    description="extrema over every physics step of the block ending at this time",
)
MISSION_EVENT = _obj(
    {
        "timestamp": _TIME,
        "event": STRING,
        "seq": {"type": ["integer", "null"]},
        "mode": STRING,
        "text": STRING,
    },
    title="qpsfly.MissionEvent",
)
SAFETY_VIOLATION = _obj(
    {"timestamp": _TIME, "kind": STRING, "value": NUMBER, "limit": NUMBER},
    title="qpsfly.SafetyViolation",
)
_WAYPOINT = {
    "type": "object",
    "properties": {
        "seq": {"type": ["integer", "null"]},
        "x": {"type": "number"},
        "y": {"type": "number"},
        "z": {"type": "number"},
        "t": {"type": "number", "description": "planned arrival, s after mission start"},
    },
    "required": ["x", "y", "z", "t"],
}
MISSION_PLAN = {
    **_obj(
        {
            "timestamp": _TIME,
            "waypoints": {"type": "array", "items": _WAYPOINT, "minItems": 1},
            "leg_durations_s": {"type": "array", "items": {"type": "number"}},
            "parameters": {"type": "object"},
            "mission_start_ns": {"type": "integer"},
        },
        title="qpsfly.MissionPlan",
    ),
    "required": ["timestamp", "waypoints", "mission_start_ns"],
}

#: schema name -> schema (dict).
SCHEMAS: dict[str, dict[str, Any]] = {
    s["title"]: s
    for s in (
        FOXGLOVE_FRAME_TRANSFORM,
        FOXGLOVE_POSE_IN_FRAME,
        FOXGLOVE_LOCATION_FIX,
        FOXGLOVE_GRID,
        FOXGLOVE_LOG,
        VEHICLE_STATE,
        SETPOINT_STATE,
        TRACKING_ERROR,
        ROTOR_SPEEDS,
        SAFETY_EXTREMA,
        MISSION_EVENT,
        SAFETY_VIOLATION,
        MISSION_PLAN,
    )
}

#: fixed topic -> schema name.
TOPIC_SCHEMA: dict[str, str] = {
    "/vehicle/state": "qpsfly.VehicleState",
    "/setpoint/state": "qpsfly.SetpointState",
    "/control/tracking_error": "qpsfly.TrackingError",
    "/actuators/rotor_speeds": "qpsfly.RotorSpeeds",
    "/vehicle/pose": "foxglove.PoseInFrame",
    "/tf": "foxglove.FrameTransform",
    "/vehicle/gps": "foxglove.LocationFix",
    "/safety/extrema": "qpsfly.SafetyExtrema",
    "/safety/violations": "qpsfly.SafetyViolation",
    "/mission/events": "qpsfly.MissionEvent",
    "/mission/plan": "qpsfly.MissionPlan",
    "/terrain/grid": "foxglove.Grid",
    "/log": "foxglove.Log",
}


def schema_bytes(schema: dict[str, Any]) -> bytes:
    """The schema as stored in the MCAP Schema record (compact UTF-8 JSON)."""
    return json.dumps(schema, separators=(",", ":"), allow_nan=False).encode()


_MAV_INT_TYPES = {"int8_t", "uint8_t", "int16_t", "uint16_t", "int32_t", "uint32_t",
                  "int64_t", "uint64_t"}
_MAV_FLOAT_TYPES = {"float", "double"}


@cache
def _mavlink_schema_cached(name: str, fields: tuple[tuple[str, str, int], ...]) -> str:
    props: dict[str, Any] = {"mavpackettype": {"const": name}}
    for field_name, ftype, length in fields:
        if ftype == "char":
            props[field_name] = STRING
            continue
        if ftype in _MAV_FLOAT_TYPES:
            scalar: dict[str, Any] = NUMBER
        elif ftype in _MAV_INT_TYPES:
            scalar = {"type": "integer"}
        else:  # unknown wire type: accept any JSON value rather than refuse to log
            scalar = {}
        if length:
            # uint8_t arrays may come out of pymavlink as bytes -> written as a list of ints
            props[field_name] = {"type": "array", "items": scalar, "maxItems": length}
        else:
            props[field_name] = scalar
    schema = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"mavlink.{name}",
        "description": "pymavlink to_dict() of a MAVLink 2 common-dialect message",
        "type": "object",
        "properties": props,
        "required": ["mavpackettype"],
    }
    return json.dumps(schema, separators=(",", ":"))


def mavlink_schema(msg: Any) -> dict[str, Any]:
    """JSON schema for a pymavlink message's ``to_dict()``, from its field definitions."""
    name = msg.get_type()
    fieldnames = list(getattr(msg, "fieldnames", []) or [])
    # pymavlink: fieldtypes follow fieldnames; array_lengths follow ordered_fieldnames (wire)
    ftypes = dict(zip(fieldnames, getattr(msg, "fieldtypes", []) or []))
    ordered = list(getattr(msg, "ordered_fieldnames", fieldnames) or fieldnames)
    lengths = dict(zip(ordered, getattr(msg, "array_lengths", []) or []))
    fields = tuple((f, str(ftypes.get(f, "")), int(lengths.get(f, 0))) for f in fieldnames)
    return json.loads(_mavlink_schema_cached(name, fields))
