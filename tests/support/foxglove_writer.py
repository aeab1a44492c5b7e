"""MCAP as a rig without ROS writes it: Foxglove schemas, protobuf or JSON.

`write_foxglove_mcap(path, messages, encoding)` takes the messages of tests/support/rigs.py's
`_Plan.stream()`, `(log_ns, topic, ros_msgtype, ros_dict)`, and writes each as a Foxglove-SDK
rig would: header stamps become `timestamp{sec, nsec}` (messages with no header get none),
images become `foxglove.CompressedImage` / `foxglove.RawImage`, joint states
{timestamp, name, position, velocity, effort}, scalars and arrays {timestamp?, data}, texts
{timestamp?, text}, twists {timestamp?, frame_id, linear, angular}, odometry `foxglove.Odometry`,
poses `foxglove.PoseInFrame`. `encoding` "protobuf": images as protobuf (foxglove_schemas_protobuf,
a FileDescriptorSet schema registered by mcap_protobuf), every other topic JSON with a jsonschema,
as the Foxglove SDK mixes them; "json": every topic JSON, image data base64.

The protobuf channels go through mcap's own Writer with `mcap_protobuf.schema.register_schema`
(what `mcap_protobuf.writer.Writer` does inside): that Writer writes only protobuf channels, and
a Foxglove rig's file holds JSON channels beside them.

`write_rig_b(path, seconds)` writes Rig B of the issue "Any rig by construction" and returns its truth.
"""
from __future__ import annotations

import base64
import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np

NUM, STR, B64 = {"type": "number"}, {"type": "string"}, {"type": "string", "contentEncoding": "base64"}
TIME = {"type": "object", "title": "time",
        "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}}}
VEC3 = {"type": "object", "properties": {k: NUM for k in "xyz"}}
QUAT = {"type": "object", "properties": {k: NUM for k in "xyzw"}}
POSE = {"type": "object", "properties": {"position": VEC3, "orientation": QUAT}}


def _array(items: dict) -> dict:
    return {"type": "array", "items": items}


def _timestamp(d: dict) -> dict:
    if "header" not in d:
        return {}
    s = d["header"]["stamp"]
    return {"timestamp": {"sec": int(s["sec"]), "nsec": int(s.get("nanosec", s.get("nsec", 0)))},
            "frame_id": d["header"].get("frame_id", "")}


def _b64(data) -> str:
    return base64.b64encode(bytes(data)).decode()


def _json_message(msgtype: str, d: dict) -> tuple[str, dict, dict]:
    """(schema name, jsonschema properties, message) of one ROS-shaped message as JSON."""
    t = msgtype.replace("/msg/", "/")
    if t == "sensor_msgs/CompressedImage":
        return "foxglove.CompressedImage", {"format": STR, "data": B64}, {"format": d["format"], "data": _b64(d["data"])}
    if t == "sensor_msgs/Image":
        return ("foxglove.RawImage", {"width": NUM, "height": NUM, "encoding": STR, "step": NUM, "data": B64},
                {k: d[k] for k in ("width", "height", "encoding", "step")} | {"data": _b64(d["data"])})
    if t == "sensor_msgs/JointState":
        return ("rig.JointState", {"name": _array(STR), **{k: _array(NUM) for k in ("position", "velocity", "effort")}},
                {k: list(d.get(k, [])) for k in ("name", "position", "velocity", "effort")})
    if t in ("std_msgs/Float32", "std_msgs/Float64"):
        return "rig.Scalar", {"data": NUM}, {"data": float(d["data"])}
    if t in ("std_msgs/Float32MultiArray", "std_msgs/Float64MultiArray"):
        return "rig.Array", {"data": _array(NUM)}, {"data": [float(x) for x in d["data"]]}
    if t == "std_msgs/String":
        return "rig.Text", {"text": STR}, {"text": str(d["data"])}
    if t in ("geometry_msgs/TwistStamped", "geometry_msgs/Twist"):
        tw = d.get("twist", d)
        return "rig.Twist", {"linear": VEC3, "angular": VEC3}, {"linear": tw["linear"], "angular": tw["angular"]}
    if t == "geometry_msgs/PoseStamped":
        return "foxglove.PoseInFrame", {"pose": POSE}, {"pose": d["pose"]}
    if t == "nav_msgs/Odometry":
        tw = d["twist"]["twist"]
        return ("foxglove.Odometry", {"body_frame_id": STR, "pose": POSE, "linear_velocity": VEC3,
                                      "angular_velocity": VEC3},
                {"body_frame_id": d.get("child_frame_id", ""), "pose": d["pose"]["pose"],
                 "linear_velocity": tw["linear"], "angular_velocity": tw["angular"]})
    raise ValueError(f"foxglove_writer: no Foxglove/JSON shape for {msgtype}")


def _proto_image(msgtype: str, d: dict):
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from google.protobuf.timestamp_pb2 import Timestamp
    s = d["header"]["stamp"]
    ts = Timestamp(seconds=int(s["sec"]), nanos=int(s["nanosec"]))
    frame = d["header"].get("frame_id", "")
    if msgtype.endswith("CompressedImage"):
        return CompressedImage(timestamp=ts, frame_id=frame, format=d["format"], data=bytes(d["data"]))
    return RawImage(timestamp=ts, frame_id=frame, width=d["width"], height=d["height"], encoding=d["encoding"],
                    step=d["step"], data=bytes(d["data"]))


def write_foxglove_mcap(path: str | Path, messages: Iterable[tuple[int, str, str, dict]], encoding: str) -> Path:
    """Write `messages` (log_ns, topic, ros_msgtype, ros_dict) as Foxglove-schema MCAP at `path`."""
    from mcap.writer import CompressionType, Writer
    from mcap_protobuf.schema import register_schema
    if encoding not in ("protobuf", "json"):
        raise ValueError("encoding must be 'protobuf' or 'json'")
    path = Path(path)
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="wp_data tests/support/foxglove_writer.py")
        schemas: dict[str, int] = {}       # schema key -> id
        channels: dict[str, int] = {}      # topic -> id
        for log_ns, topic, msgtype, d in messages:
            if encoding == "protobuf" and msgtype.split("/")[-1] in ("CompressedImage", "Image"):
                msg = _proto_image(msgtype, d)
                key = msg.DESCRIPTOR.full_name
                if key not in schemas:
                    schemas[key] = register_schema(w, type(msg))
                data, enc = msg.SerializeToString(), "protobuf"
            else:
                name, props, body = _json_message(msgtype, d)
                stamp = _timestamp(d)
                if stamp:
                    props = {"timestamp": TIME, "frame_id": STR, **props}
                schema = {"title": name, "type": "object", "properties": props}
                key = json.dumps(schema, sort_keys=True)
                if key not in schemas:
                    schemas[key] = w.register_schema(name, "jsonschema", key.encode())
                data, enc = json.dumps({**stamp, **body}).encode(), "json"
            if topic not in channels:
                channels[topic] = w.register_channel(topic, enc, schemas[key])
            w.add_message(channels[topic], log_time=log_ns, data=data, publish_time=log_ns)
        w.finish()
    return path


# ---- Rig B: a non-ROS arm, Foxglove images, JSON everything else ----

RIG_B_LATENCY_MS = 40.0


def rig_b():
    """The rig: front camera 30 Hz stamped 40 ms after its exposure, wrist 15 Hz; a 6-joint
    arm, a gripper width in metres, joint and gripper commands, the task."""
    from support.rigs import ARM6_JOINTS, Camera, Rig
    return Rig("rig_b", {"arm": ARM6_JOINTS},
               [Camera("front", "/front/image", 30.0, latency_ms=RIG_B_LATENCY_MS),
                Camera("wrist", "/wrist/image", 15.0, mount="wrist:arm")],
               {"arm": "/arm/joint_states"}, gripper_topic="/gripper/width", gripper_type="std_msgs/msg/Float32",
               gripper_cmd_topic="/gripper/command", array_cmd_topic="/arm/joint_command",
               cmd_open=0.0, cmd_closed=1.0)      # a 0..1 command beside a width in metres


def write_rig_b(path: str | Path, seconds: float = 3.0, encoding: str = "protobuf", *, size: tuple[int, int] = (48, 64),
                seed: int = 0, task: str = "put the part in the bin") -> dict:
    """Write Rig B as Foxglove MCAP; every message carries a `timestamp` (the plan's messages
    without a header are stamped 1 ms before their log time, as a rig stamping at the source
    would). Returns the truth: cameras (name -> topic, hz, latency_ms), joint names, the gripper
    topic and its open/closed in metres, the task and the topics' types and times."""
    from support.rigs import GRIP_CLOSED, GRIP_OPEN, _Plan
    rig = rig_b()
    plan = _Plan(rig, seconds, 1, tuple(size), seed, task, 100.0, 90)
    added: set[str] = set()      # topics the plan writes without a header

    def stamped():
        for log_ns, topic, msgtype, d in plan.stream():
            if "header" not in d:
                added.add(topic)
                ns = log_ns - 1_000_000
                d = {"header": {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": ""}, **d}
            yield log_ns, topic, msgtype, d
    write_foxglove_mcap(path, stamped(), encoding)
    return {"path": str(path), "encoding": encoding, "seconds": seconds, "task": task, "task_topic": "/task",
            "cameras": {c.name: {"topic": c.topic, "hz": c.hz, "latency_ms": c.latency_ms} for c in rig.cameras},
            "joint_names": list(rig.arms["arm"]), "joint_topic": "/arm/joint_states",
            "gripper_topic": rig.gripper_topic, "gripper_open": GRIP_OPEN, "gripper_closed": GRIP_CLOSED,
            "topics": {t: {"type": s.msgtype, "hz": s.hz,
                           "header_ns": np.asarray(s.log_ns) - 1_000_000 if t in added else np.asarray(s.header_ns),
                           "log_ns": np.asarray(s.log_ns)} for t, s in plan.streams.items()}}
