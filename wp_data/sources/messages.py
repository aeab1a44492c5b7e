"""ROS messages -> numpy: type names, vectors, text and header stamps, without ROS.

Works on decoded messages from any of our readers: mcap_ros2 dynamic classes, rosbags
dataclasses (ROS 1 and ROS 2) and JSON messages (dicts, read by `get_field`); Foxglove /
protobuf messages arrive converted to their ROS type's fields (sources/foxglove.py). Type
names are compared in their ROS 1 spelling (`sensor_msgs/Image`), so `sensor_msgs/msg/Image`
and `sensor_msgs/Image` are the same type, and so is `foxglove.RawImage as sensor_msgs/Image`.
Images stay encoded (wp_data.sources.payloads) until alignment has chosen the frames it needs
(wp_data.sources.image_decode).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np


IMAGE_TYPES = {"sensor_msgs/Image", "sensor_msgs/CompressedImage"}


RAW_ENCODINGS = {"rgb8", "bgr8", "rgba8", "bgra8", "mono8", "16UC1", "32FC1"}


# depth images as REP 118 has them: 16UC1 in millimetres, 32FC1 in metres (0 / NaN: no reading)
DEPTH_ENCODINGS = {"16UC1", "32FC1"}


TEXT_TYPES = {"std_msgs/String"}


# Where the numbers live in each known vector type (field paths are tried under it too).
DEFAULT_FIELD = {
    "sensor_msgs/JointState": "position",
    "geometry_msgs/PoseStamped": "pose",
    "geometry_msgs/TwistStamped": "twist",
    "geometry_msgs/Twist": "",
    "geometry_msgs/Pose": "",
    "std_msgs/Float32MultiArray": "data",
    "std_msgs/Float64MultiArray": "data",
    "std_msgs/Float32": "data",
    "std_msgs/Float64": "data",
    "sensor_msgs/Joy": "axes",
    "nav_msgs/Odometry": "pose.pose",      # a path like "position" is tried under pose.pose
}


VECTOR_TYPES = set(DEFAULT_FIELD)


# nav_msgs/Odometry's default reading ("planar"): a mobile base on the floor, its pose as
# x, y, yaw (from the quaternion) and its velocity in the base frame as linear.x, .y, angular.z
ODOMETRY = "nav_msgs/Odometry"


PLANAR_NAMES = ["base_x", "base_y", "base_yaw", "base_vx", "base_vy", "base_wz"]


def canonical_type(msgtype: str) -> str:
    """`pkg/msg/Name` and `pkg/Name` -> `pkg/Name`; `<schema> as pkg/Name` (a Foxglove or
    JSON schema read as a ROS type) -> `pkg/Name`."""
    msgtype = msgtype.rpartition(" as ")[2]
    parts = msgtype.split("/")
    return f"{parts[0]}/{parts[-1]}" if len(parts) == 3 and parts[1] == "msg" else msgtype


def kind_of(msgtype: str) -> str | None:
    """"image", "vector", "text", or None for a type we only read by field path."""
    t = canonical_type(msgtype)
    if t in IMAGE_TYPES:
        return "image"
    if t in VECTOR_TYPES:
        return "vector"
    if t in TEXT_TYPES:
        return "text"
    return None


IMAGE_WORDS = re.compile(r"image|video", re.I)


NOT_IMAGE_WORDS = re.compile(r"camera_?info|calibration|annotation", re.I)


def image_like(msgtype: str, topic: str) -> bool:
    """A topic that looks like a camera by its type or name, readable or not (an unsupported
    image type must be said, not silently left out of a profile)."""
    if kind_of(msgtype) == "image":
        return True
    said = f"{msgtype} {topic}"
    return bool(IMAGE_WORDS.search(said)) and not NOT_IMAGE_WORDS.search(said)


@dataclass
class TopicInfo:
    """One topic of a recording as its container describes it (no payload decoded)."""
    topic: str
    msgtype: str
    message_encoding: str
    schema_encoding: str
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    unsupported: str | None = None   # why its payloads cannot be decoded, if so


def get_field(obj: Any, name: str) -> Any:
    """A field of a decoded message: attribute (ROS classes) or key (JSON dicts)."""
    return obj[name] if isinstance(obj, dict) else getattr(obj, name)


def has_header(msg: Any) -> bool:
    try:
        get_field(get_field(msg, "header"), "stamp")
        return True
    except (AttributeError, KeyError, TypeError):
        return False


def header_stamp_ns(msg: Any) -> int:
    """header.stamp as int ns (ROS 1 and ROS 2 spellings of nanoseconds)."""
    stamp = get_field(get_field(msg, "header"), "stamp")
    for ns_name in ("nanosec", "nsec"):
        try:
            return int(get_field(stamp, "sec")) * 1_000_000_000 + int(get_field(stamp, ns_name))
        except (AttributeError, KeyError):
            continue
    raise AttributeError("header.stamp has neither nanosec nor nsec")


def _numbers(value: Any, where: str) -> np.ndarray:
    """A field value as a flat float64 vector (geometry types in their usual order)."""
    if isinstance(value, (int, float, np.number, bool)):
        return np.array([float(value)])
    if isinstance(value, (np.ndarray, list, tuple, bytes)):
        arr = np.asarray(list(value) if isinstance(value, bytes) else value)
        if arr.dtype.kind in "biuf":
            return arr.astype(np.float64).ravel()
        return np.concatenate([_numbers(v, where) for v in value]) if len(arr) else np.zeros(0)
    for group in (("position", "orientation"), ("linear", "angular"), ("translation", "rotation"),
                  ("force", "torque"), ("x", "y", "z", "w"), ("x", "y", "z")):
        try:
            parts = [get_field(value, g) for g in group]
        except (AttributeError, KeyError, TypeError):
            continue
        return np.concatenate([_numbers(p, where) for p in parts])
    raise ValueError(f"field {where} holds {type(value).__name__}, not numbers")


def resolve_field(msg: Any, path: str) -> Any:
    value = msg
    for name in [p for p in path.split(".") if p]:
        value = get_field(value, name)
    return value


def vector_from(msg: Any, msgtype: str, field: str | None, names: list[str] | None = None,
                index: list[int] | int | None = None) -> np.ndarray:
    """Numbers at `field` (JointState entries picked by `names`, then by `index`).

    A path that is not found at the top is tried under the type's usual root, so
    `position` works on PoseStamped (pose.position) and `linear` on TwistStamped.
    Raises KeyError/AttributeError/ValueError; callers add topic and time.
    """
    t = canonical_type(msgtype)
    if t == ODOMETRY and field in (None, "planar"):
        vec = planar_odometry(msg)
        return vec[[index] if isinstance(index, int) else list(index)] if index is not None else vec
    field = DEFAULT_FIELD.get(t, "") if field is None else field
    try:
        value = resolve_field(msg, field)
    except (AttributeError, KeyError):
        root = DEFAULT_FIELD.get(t)
        if not root:
            raise
        value = resolve_field(msg, f"{root}.{field}")
    vec = _numbers(value, field)
    if names:
        have = list(get_field(msg, "name"))
        missing = [n for n in names if n not in have]
        if missing:
            raise KeyError(f"joint names {missing} not in message (has {have})")
        vec = vec[[have.index(n) for n in names]]
    if index is not None:
        vec = vec[[index] if isinstance(index, int) else list(index)]
    return vec


def planar_odometry(msg: Any) -> np.ndarray:
    """[x, y, yaw, vx, vy, wz] of a nav_msgs/Odometry (names: PLANAR_NAMES)."""
    pose, twist = resolve_field(msg, "pose.pose"), resolve_field(msg, "twist.twist")
    p, q = get_field(pose, "position"), get_field(pose, "orientation")
    qx, qy, qz, qw = (float(get_field(q, k)) for k in ("x", "y", "z", "w"))
    yaw = np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    lin, ang = get_field(twist, "linear"), get_field(twist, "angular")
    return np.array([float(get_field(p, "x")), float(get_field(p, "y")), yaw, float(get_field(lin, "x")),
                     float(get_field(lin, "y")), float(get_field(ang, "z"))])


def vector_names(msgtype: str, field: str | None, index: list[int] | int | None = None) -> list[str] | None:
    """Names a type's reading gives its entries where the type says them (Odometry's planar
    reading); None elsewhere (JointState names come from the message)."""
    if canonical_type(msgtype) == ODOMETRY and field in (None, "planar"):
        return (PLANAR_NAMES if index is None
                else [PLANAR_NAMES[i] for i in ([index] if isinstance(index, int) else index)])
    return None


def text_from(msg: Any) -> str:
    return str(get_field(msg, "data"))
