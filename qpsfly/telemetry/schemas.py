"""JSON schemas of every log topic (the MCAP contract in DESIGN.md).

Custom topics have ``jsonschema`` schemas named ``qpsfly.<Name>``, generated from their
declarations in :mod:`qpsfly.telemetry.records`; Foxglove's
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

from qpsfly.telemetry.records import (
    CUSTOM_RECORDS,
    TIME_SCHEMA,
    MissionEventRecord,
    MissionFenceRecord,
    MissionPlanRecord,
    RotorSpeedsRecord,
    SafetyExtremaRecord,
    SafetyViolationRecord,
    SetpointStateRecord,
    TrackingErrorRecord,
    VehicleStateRecord,
    json_schema,
)

__all__ = [
    "NUMBER",
    "SCHEMAS",
    "TOPIC_SCHEMA",
    "mavlink_schema",
    "schema_bytes",
]

NUMBER: dict[str, Any] = {"type": ["number", "null"]}
STRING: dict[str, Any] = {"type": "string"}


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
_TIME = TIME_SCHEMA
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
_COLOR = {
    "type": "object",
    "title": "foxglove.Color",
    "properties": {c: {"type": "number"} for c in "rgba"},
    "required": list("rgba"),
}
_DURATION = {
    "type": "object",
    "title": "duration",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0,
                                                       "maximum": 999999999}},
    "required": ["sec", "nsec"],
}
#: foxglove.SceneUpdate, the part this writer fills: entities of LINE_STRIP lines
#: (Foxglove's schema has more primitive lists, all optional in JSON)
FOXGLOVE_SCENE_UPDATE = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {
            "type": "object", "title": "foxglove.SceneEntityDeletion",
            "properties": {"timestamp": _TIME, "type": {"type": "integer", "enum": [0, 1]},
                           "id": STRING},
            "required": ["timestamp", "type", "id"]}},
        "entities": {"type": "array", "items": {
            "type": "object", "title": "foxglove.SceneEntity",
            "properties": {
                "timestamp": _TIME, "frame_id": STRING, "id": STRING,
                "lifetime": _DURATION, "frame_locked": {"type": "boolean"},
                "lines": {"type": "array", "items": {
                    "type": "object", "title": "foxglove.LinePrimitive",
                    "properties": {
                        "type": {"type": "integer", "enum": [0, 1, 2]},
                        "pose": _POSE, "thickness": {"type": "number"},
                        "scale_invariant": {"type": "boolean"},
                        "points": {"type": "array", "items": {
                            "type": "object", "title": "foxglove.Point3",
                            "properties": {a: {"type": "number"} for a in "xyz"},
                            "required": list("xyz")}},
                        "color": _COLOR,
                    },
                    "required": ["type", "pose", "thickness", "scale_invariant", "points",
                                 "color"]}},
            },
            "required": ["timestamp", "frame_id", "id", "lifetime", "frame_locked", "lines"]}},
    },
    "required": ["deletions", "entities"],
}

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

# -- custom topics: generated from the record declarations ------------------------------
VEHICLE_STATE = json_schema(VehicleStateRecord)
SETPOINT_STATE = json_schema(SetpointStateRecord)
TRACKING_ERROR = json_schema(TrackingErrorRecord)
ROTOR_SPEEDS = json_schema(RotorSpeedsRecord)
SAFETY_EXTREMA = json_schema(SafetyExtremaRecord)
MISSION_EVENT = json_schema(MissionEventRecord)
SAFETY_VIOLATION = json_schema(SafetyViolationRecord)
MISSION_PLAN = json_schema(MissionPlanRecord)
MISSION_FENCE = json_schema(MissionFenceRecord)

#: schema name -> schema (dict).
SCHEMAS: dict[str, dict[str, Any]] = {
    s["title"]: s
    for s in (
        FOXGLOVE_FRAME_TRANSFORM,
        FOXGLOVE_POSE_IN_FRAME,
        FOXGLOVE_LOCATION_FIX,
        FOXGLOVE_GRID,
        FOXGLOVE_LOG,
        FOXGLOVE_SCENE_UPDATE,
        VEHICLE_STATE,
        SETPOINT_STATE,
        TRACKING_ERROR,
        ROTOR_SPEEDS,
        SAFETY_EXTREMA,
        MISSION_EVENT,
        SAFETY_VIOLATION,
        MISSION_PLAN,
        MISSION_FENCE,
    )
}

#: fixed topic -> schema name.
TOPIC_SCHEMA: dict[str, str] = {
    **{r.TOPIC: r.SCHEMA for r in CUSTOM_RECORDS},
    "/vehicle/pose": "foxglove.PoseInFrame",
    "/tf": "foxglove.FrameTransform",
    "/vehicle/gps": "foxglove.LocationFix",
    "/terrain/grid": "foxglove.Grid",
    "/scene/planned_route": "foxglove.SceneUpdate",
    "/scene/flown_path": "foxglove.SceneUpdate",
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
