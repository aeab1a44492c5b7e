"""MCAP without ROS: Foxglove schemas and other protobuf / JSON messages of ROS-like shapes.

A rig that does not run ROS writes MCAP through the Foxglove SDK: protobuf channels
(`protobuf` messages, a FileDescriptorSet schema) or JSON channels (`json`, a jsonschema).
A channel is recognised by the fields its schema declares, not by its type name, since a
rig names its own JSON schemas:

- `foxglove.CompressedImage` {timestamp, frame_id, data, format} and `foxglove.RawImage`
  {timestamp, frame_id, width, height, encoding, step, data}: camera images;
- {timestamp, name, position, velocity, effort} (or `foxglove.JointStates` {joints}): joint states;
- {timestamp?, data} with a number, an array or a string: a scalar, an array, a text;
  {timestamp?, text}: a text;
- `foxglove.PoseInFrame` {pose} / `foxglove.Pose` {position, orientation}: a pose;
  {linear, angular}: a twist; `foxglove.Odometry` {pose, linear_velocity, angular_velocity}.

A recognised channel is read as the ROS type of its shape: each message is converted to a
dict of that type's fields (JSON `timestamp{sec, nsec}` or a google.protobuf.Timestamp
becomes `header.stamp`), so inspect, validate and ingest read it as they read ROS. Its
msgtype says both, `"<schema name> as <pkg/Type>"`; `messages.canonical_type` reads the ROS
type after " as ".
"""
from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from mcap.records import Schema

# protobuf FieldDescriptorProto types as the kinds a shape is told by
_PROTO_KINDS = {1: "number", 2: "number", 3: "number", 4: "number", 5: "number", 6: "number", 7: "number",
                8: "number", 9: "string", 11: "object", 12: "bytes", 13: "number", 14: "number", 15: "number",
                16: "number", 17: "number", 18: "number"}
_PROTO_REPEATED = 3


@dataclass(frozen=True)
class Reading:
    """How a channel is read: its msgtype ("<schema> as <ROS type>") and the conversion of
    each decoded message (a protobuf object or a JSON dict) to that type's fields."""
    msgtype: str
    convert: Callable[[Any], dict]


def reading_for(message_encoding: str, schema: Schema | None) -> Reading | None:
    """The ROS reading of a protobuf or JSON channel whose schema has a known shape; None for
    other channels (ROS encodings, JSON schemas named as ROS types, unknown shapes)."""
    if schema is None or not schema.name or message_encoding not in ("protobuf", "json"):
        return None
    if message_encoding == "json" and "/" in schema.name:
        return None        # a ROS type spelled as JSON ("sensor_msgs/msg/Image"): read as that type
    fields = (_proto_fields(schema) if message_encoding == "protobuf" else _json_fields(schema))
    ros = _ros_type(schema.name, fields) if fields else None
    if ros is None:
        return None
    body, stamped = _BODIES[ros], "timestamp" in fields

    def convert(msg: Any) -> dict:
        out = body(msg)
        if stamped or _get(msg, "timestamp") is not None:
            out["header"] = _header(msg)
        return out
    return Reading(f"{schema.name} as {ros}", convert)


def _json_fields(schema: Schema) -> dict[str, str] | None:
    """Property name -> kind ("number", "string", "bytes", "array", "object", "") of a jsonschema."""
    try:
        spec = json.loads(schema.data)
    except ValueError:
        return None
    props = spec.get("properties") if isinstance(spec, dict) else None
    if not isinstance(props, dict):
        return None
    out = {}
    for name, p in props.items():
        p = p if isinstance(p, dict) else {}
        kind = p.get("type", "")
        if isinstance(kind, list):            # ["number", "null"]
            kind = next((k for k in kind if k != "null"), "")
        if kind == "string" and p.get("contentEncoding") == "base64":
            kind = "bytes"
        out[name] = {"integer": "number", "boolean": "number"}.get(kind, kind if isinstance(kind, str) else "")
    return out


def schema_problem(message_encoding: str, schema: Schema | None) -> str | None:
    """Why a protobuf channel's schema cannot be read, None when it can: said for the topic
    (inspect's note, ingest's refusal) rather than offering it no reading."""
    if message_encoding == "protobuf" and schema is not None and schema.encoding == "protobuf":
        try:
            _proto_message(schema)
        except ValueError as e:
            return str(e)
    return None


def _proto_message(schema: Schema):
    """The DescriptorProto of the schema's message, from its FileDescriptorSet (ValueError: none)."""
    from google.protobuf.descriptor_pb2 import FileDescriptorSet
    from google.protobuf.message import DecodeError
    try:
        fds = FileDescriptorSet.FromString(schema.data)
    except DecodeError as e:
        raise ValueError(f"protobuf schema {schema.name!r}: its FileDescriptorSet cannot be parsed ({e})") from None
    for f in fds.file:
        for msg in f.message_type:
            if f"{f.package}.{msg.name}".lstrip(".") == schema.name:
                return msg
    raise ValueError(f"protobuf schema {schema.name!r}: its FileDescriptorSet does not define {schema.name}")


def _proto_fields(schema: Schema) -> dict[str, str] | None:
    """Field name -> kind of the schema's message; None when the schema cannot be read."""
    try:
        msg = _proto_message(schema)
    except ValueError:
        return None          # said for the topic by schema_problem
    return {x.name: "array" if x.label == _PROTO_REPEATED else _PROTO_KINDS.get(x.type, "") for x in msg.field}


def _ros_type(name: str, f: dict[str, str]) -> str | None:
    if "video" in name.lower():
        return None          # foxglove.CompressedVideo has an image's fields; its frames are not images
    if {"data", "format"} <= f.keys():
        return "sensor_msgs/CompressedImage"
    if {"data", "width", "height", "encoding"} <= f.keys():
        return "sensor_msgs/Image"
    if "joints" in f or {"name", "position"} <= f.keys():
        return "sensor_msgs/JointState"
    if {"pose", "linear_velocity", "angular_velocity"} <= f.keys():
        return "nav_msgs/Odometry"
    if "pose" in f or {"position", "orientation"} <= f.keys():
        return "geometry_msgs/PoseStamped" if "timestamp" in f else "geometry_msgs/Pose"
    if {"linear", "angular"} <= f.keys():
        return "geometry_msgs/TwistStamped" if "timestamp" in f else "geometry_msgs/Twist"
    if "data" in f:
        return {"string": "std_msgs/String", "number": "std_msgs/Float64",
                "array": "std_msgs/Float64MultiArray"}.get(f["data"])
    return "std_msgs/String" if f.get("text") == "string" else None


# ---- conversion of one message (protobuf object or JSON dict) to its ROS type's fields ----

def _get(msg: Any, name: str, default: Any = None) -> Any:
    if isinstance(msg, dict):
        return msg.get(name, default)
    try:
        if not msg.HasField(name):
            return default   # an unset protobuf message field reads as its empty default otherwise
    except ValueError:
        pass                 # a field without presence (a number, a list): its value is all there is
    return getattr(msg, name, default)


def _header(msg: Any) -> dict:
    """`timestamp` {sec, nsec} (JSON) or google.protobuf.Timestamp as a ROS header; a declared
    but missing one is stamp 0, which the stream checks refuse naming topic and time."""
    ts = _get(msg, "timestamp")
    if ts is None:
        sec = nsec = 0
    elif isinstance(ts, dict):
        sec, nsec = ts.get("sec", 0), ts.get("nsec", ts.get("nanosec", 0))
    elif hasattr(ts, "seconds"):
        sec, nsec = ts.seconds, ts.nanos
    else:
        raise ValueError(f"timestamp {ts!r} is not {{sec, nsec}}")
    return {"stamp": {"sec": int(sec), "nanosec": int(nsec)}, "frame_id": str(_get(msg, "frame_id", "") or "")}


def _vec(v: Any, keys: str) -> dict:
    return {k: float(_get(v, k, 0.0) or 0.0) for k in keys}


def _pose(msg: Any) -> dict:
    p = _get(msg, "pose", msg)
    return {"position": _vec(_get(p, "position", {}), "xyz"), "orientation": _vec(_get(p, "orientation", {}), "xyzw")}


def _twist(msg: Any, linear: str = "linear", angular: str = "angular") -> dict:
    return {"linear": _vec(_get(msg, linear, {}), "xyz"), "angular": _vec(_get(msg, angular, {}), "xyz")}


def _joint_state(msg: Any) -> dict:
    joints = _get(msg, "joints")
    if joints is not None:                    # foxglove.JointStates: one entry per joint
        return {"name": [str(_get(j, "name", "")) for j in joints],
                **{k: [float(_get(j, k, 0.0) or 0.0) for j in joints] for k in ("position", "velocity", "effort")}}
    return {"name": [str(n) for n in _get(msg, "name", [])],
            **{k: [float(x) for x in _get(msg, k, None) or []] for k in ("position", "velocity", "effort")}}


_BODIES: dict[str, Callable[[Any], dict]] = {
    "sensor_msgs/CompressedImage": lambda m: {"format": str(_get(m, "format", "")), "data": _get(m, "data", b"")},
    "sensor_msgs/Image": lambda m: {"height": int(_get(m, "height", 0)), "width": int(_get(m, "width", 0)),
                                    "encoding": str(_get(m, "encoding", "")), "step": int(_get(m, "step", 0)),
                                    "is_bigendian": False, "data": _get(m, "data", b"")},
    "sensor_msgs/JointState": _joint_state,
    "nav_msgs/Odometry": lambda m: {"child_frame_id": str(_get(m, "body_frame_id", "")), "pose": {"pose": _pose(m)},
                                    "twist": {"twist": _twist(m, "linear_velocity", "angular_velocity")}},
    "geometry_msgs/PoseStamped": lambda m: {"pose": _pose(m)},
    "geometry_msgs/Pose": _pose,
    "geometry_msgs/TwistStamped": lambda m: {"twist": _twist(m)},
    "geometry_msgs/Twist": _twist,
    "std_msgs/String": lambda m: {"data": str(_get(m, "data", _get(m, "text", "")))},
    "std_msgs/Float64": lambda m: {"data": float(_get(m, "data"))},
    "std_msgs/Float64MultiArray": lambda m: {"data": [float(x) for x in _get(m, "data")]},
}
