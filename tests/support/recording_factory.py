"""Realistic teleop recordings written with the real writers, plus the truth behind them.

`write_teleop_recording(path, fmt)` writes a ROS 2 Panda-style teleop rig (the topics of
pipelines/teleop_ros2_panda.yaml) as MCAP (mcap_ros2 Writer), a ROS 1 bag (rosbags
rosbag1 Writer) or a ROS 2 bag folder (rosbags rosbag2 Writer, sqlite3 or mcap storage):

- two cameras at 30 Hz with acquisition jitter, a constant driver lag (log time minus
  header stamp) and occasional dropped frames: `front` JPEG CompressedImage, `wrist` raw
  bgr8 Image; each frame is a flat colour encoding its frame number (`frame_id_of`);
- joint states (7 Panda joints) at `joint_hz` (100-500 Hz), gripper finger joint states at
  100 Hz, TwistStamped teleop commands at 50 Hz, a Float64 gripper command at 10 Hz (no
  header), the task on /task, start/stop markers on /episode_event.

It returns the truth: for every topic the header stamps, log times and values actually
written, so tests compute expected aligned values independently of the reader.
`defects` injects bad input (see DEFECTS).
"""
from __future__ import annotations

import heapq
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from rosbags.typesys import Stores, get_typestore

T0_NS = 1_700_000_000 * 10**9          # recordings start at a realistic epoch
JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
FINGER = ["panda_finger_joint1"]
GRIP_OPEN, GRIP_CLOSED = 0.04, 0.0
TOPICS = {
    "front": "/cam_front/image_raw/compressed",
    "wrist": "/cam_wrist/image_raw",
    "joints": "/joint_states",
    "gripper": "/gripper/joint_states",
    "twist": "/teleop/twist",
    "gripper_cmd": "/teleop/gripper",
    "task": "/task",
    "marker": "/episode_event",
}
TYPES = {
    "front": "sensor_msgs/msg/CompressedImage",
    "wrist": "sensor_msgs/msg/Image",
    "joints": "sensor_msgs/msg/JointState",
    "gripper": "sensor_msgs/msg/JointState",
    "twist": "geometry_msgs/msg/TwistStamped",
    "gripper_cmd": "std_msgs/msg/Float64",
    "task": "std_msgs/msg/String",
    "marker": "std_msgs/msg/String",
}
# defects={...}: key -> meaning
DEFECTS = {
    "drop_frames": "fraction of camera frames never published (default 0.03)",
    "missing_topic": "a topic (TOPICS key) that is not recorded",
    "type_change": "TOPICS key whose second half is published as another type",
    "non_monotonic": "TOPICS key whose header stamps of two messages mid-way are swapped",
    "negative_stamp": "TOPICS key with one message stamped before 1970",
    "size_change": "camera key whose second half has another image size",
    "nan": "TOPICS key (a JointState) with one NaN position",
    "empty": "True: a recording with no messages",
    "truncate": "fraction of the file's bytes kept (mcap / rosbag1)",
    "bad_crc": "True: flip a byte inside a chunk (mcap, written uncompressed)",
}


PANDA_READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


def frame_id_of(img: np.ndarray) -> int:
    """Frame number encoded in a decoded RGB frame (robust to JPEG and to resizing)."""
    r, g = (float(img[: max(1, img.shape[0] // 4), :, c].mean()) for c in (0, 1))
    return int(round(r / 8)) + 32 * int(round(g / 8))


def frame_image(k: int, size: tuple[int, int], texture: np.ndarray | None = None) -> np.ndarray:
    """RGB frame k: flat colour (R, G encode k in steps of 8), optional texture below the top quarter."""
    h, w = size
    img = np.empty((h, w, 3), np.uint8)
    img[..., 0], img[..., 1], img[..., 2] = 8 * (k % 32), 8 * ((k // 32) % 32), 128
    if texture is not None:
        img[h // 4:] = np.roll(texture, 3 * k, axis=1)[h // 4: h]
    return img


def joint_positions(t_s: np.ndarray) -> np.ndarray:
    """Smooth 7-joint trajectory at header time t (s since recording start), around the
    Panda's ready pose and inside its joint limits (the shipped profile declares them)."""
    j = np.arange(7)
    return PANDA_READY + 0.5 * np.sin(2 * np.pi * 0.3 * (j + 1) * t_s[:, None] + j)


def finger_position(t_s: np.ndarray, seconds: float) -> np.ndarray:
    """Open, closes over 0.3 s at 40% of each episode, opens again at 80%."""
    phase = (t_s % (seconds + 0.5)) / seconds
    closing = np.clip((phase - 0.4) / (0.3 / seconds), 0, 1) * (1 - np.clip((phase - 0.8) / (0.3 / seconds), 0, 1))
    return GRIP_OPEN + (GRIP_CLOSED - GRIP_OPEN) * closing


def twist_values(t_s: np.ndarray) -> np.ndarray:
    return np.stack([0.1 * np.sin(t_s), 0.1 * np.cos(t_s), 0.05 * np.sin(2 * t_s),
                     0.02 * np.cos(3 * t_s), 0.0 * t_s, 0.3 * np.sin(0.5 * t_s)], axis=1)


def _stamp(ns: int) -> dict:
    sec, nsec = divmod(int(ns), 10**9)
    return {"sec": sec, "nanosec": nsec}


def _header(ns: int, frame: str) -> dict:
    return {"stamp": _stamp(ns), "frame_id": frame}


class _Plan:
    """All messages of a recording as per-topic arrays: times first, payloads built lazily."""

    def __init__(self, seconds: float, episodes: int, joint_hz: float, size: tuple[int, int],
                 defects: dict, rng: np.random.Generator, texture: bool, jpeg_quality: int,
                 wrist_jpeg: bool = False, unique_frames: int | None = None,
                 camera_hz: dict[str, float] | None = None):
        self.seconds, self.size, self.defects, self.rng = seconds, size, defects, rng
        self.jpeg_quality, self.unique_frames = jpeg_quality, unique_frames
        self.types = dict(TYPES)
        if wrist_jpeg:
            self.types["wrist"] = "sensor_msgs/msg/CompressedImage"
        self._jpeg_cache: dict[tuple, bytes] = {}
        self.texture = None
        if texture:
            noise = rng.integers(0, 256, (size[0] // 8 + 1, size[1] // 8 + 1, 3)).astype(np.uint8)
            self.texture = cv2.resize(noise, (size[1], size[0]), interpolation=cv2.INTER_CUBIC)
        gap = 0.5
        self.spans = [(T0_NS + int(e * (seconds + gap) * 1e9), T0_NS + int((e * (seconds + gap) + seconds) * 1e9))
                      for e in range(episodes)]
        self.truth: dict[str, dict] = {}
        lag = {"front": 33e6, "wrist": 21e6}
        # the rig publishes continuously; episodes are spans of it
        first, last = self.spans[0][0], self.spans[-1][1]
        for cam in ("front", "wrist"):
            header = self._ticks(first, last, (camera_hz or {}).get(cam, 30.0), jitter_ns=2e6)
            keep = rng.random(len(header)) >= defects.get("drop_frames", 0.03)
            keep[:2] = True
            frames = np.flatnonzero(keep)
            header = header[keep]
            log = header + int(lag[cam]) + np.abs(rng.normal(0, 1e6, len(header))).astype(np.int64)
            self.truth[cam] = {"header_ns": header, "log_ns": log, "frame_ids": frames}
        for key, hz, delay in (("joints", joint_hz, 0.5e6), ("gripper", 100.0, 0.8e6), ("twist", 50.0, 2e6)):
            header = self._ticks(first - int(0.3e9), last + int(0.3e9), hz)
            log = header + int(delay) + np.abs(rng.normal(0, 0.3e6, len(header))).astype(np.int64)
            t = (header - T0_NS) / 1e9
            values = {"joints": joint_positions, "gripper": lambda s: finger_position(s, seconds)[:, None],
                      "twist": twist_values}[key](t)
            self.truth[key] = {"header_ns": header, "log_ns": log, "values": values}
        cmd_log = self._ticks(first, last, 10.0) + 1_000_000
        cmd = finger_position((cmd_log - T0_NS) / 1e9 + 0.2, seconds)[:, None]   # command leads the fingers
        self.truth["gripper_cmd"] = {"header_ns": cmd_log, "log_ns": cmd_log, "values": cmd}
        task_log = np.array([a - int(0.2e9) for a, _ in self.spans], np.int64)
        self.truth["task"] = {"header_ns": task_log, "log_ns": task_log, "values": None}
        if episodes > 1:
            marks = np.array([t for span in self.spans for t in span], np.int64)
            self.truth["marker"] = {"header_ns": marks, "log_ns": marks,
                                    "values": ["start", "stop"] * episodes}
        self._apply_defects()

    def _ticks(self, a: int, b: int, hz: float, jitter_ns: float = 0.0) -> np.ndarray:
        t = np.arange(a, b, 1e9 / hz).astype(np.int64)
        if jitter_ns:
            t = t + self.rng.normal(0, jitter_ns, len(t)).astype(np.int64)
        return t

    def _apply_defects(self) -> None:
        d = self.defects
        if key := d.get("missing_topic"):
            del self.truth[key]
        if key := d.get("non_monotonic"):
            h = self.truth[key]["header_ns"]
            k = len(h) // 2
            h[k], h[k + 1] = h[k + 1], h[k]
        if key := d.get("negative_stamp"):
            self.truth[key]["header_ns"][len(self.truth[key]["header_ns"]) // 2] = -5 * 10**9
        if key := d.get("nan"):
            self.truth[key]["values"][len(self.truth[key]["values"]) // 2, 0] = np.nan
        if d.get("empty"):
            self.truth = {}

    def message(self, key: str, k: int, task: str) -> tuple[str, dict]:
        """(msgtype, message as a dict) for message k of a topic."""
        tr = self.truth[key]
        header_ns = int(tr["header_ns"][k])
        msgtype = self.types[key]
        second_half = k >= len(tr["header_ns"]) // 2
        if key in ("front", "wrist"):
            size = self.size
            if self.defects.get("size_change") == key and second_half:
                size = (size[0] // 2, size[1] // 2)
            frame = int(tr["frame_ids"][k])
            if self.unique_frames:   # long benchmark recordings reuse a few distinct frames
                frame %= self.unique_frames
            img = frame_image(frame, size, self.texture if size == self.size else None)
            if msgtype.endswith("CompressedImage"):
                cache_key = (key, frame, size)
                jpg = self._jpeg_cache.get(cache_key) if self.unique_frames else None
                if jpg is None:
                    jpg = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])[1].tobytes()
                    if self.unique_frames:
                        self._jpeg_cache[cache_key] = jpg
                return msgtype, {"header": _header(header_ns, f"cam_{key}"), "format": "jpeg", "data": jpg}
            return msgtype, {"header": _header(header_ns, "cam_wrist"), "height": size[0], "width": size[1],
                             "encoding": "bgr8", "is_bigendian": 0, "step": size[1] * 3,
                             "data": np.ascontiguousarray(img[..., ::-1]).tobytes()}
        if key in ("joints", "gripper"):
            names = JOINTS if key == "joints" else FINGER
            n = len(names)
            return msgtype, {"header": _header(header_ns, ""), "name": names,
                             "position": [float(x) for x in tr["values"][k]],
                             "velocity": [0.0] * n, "effort": [0.0] * n}
        if key == "twist":
            v = tr["values"][k]
            if self.defects.get("type_change") == key and second_half:
                return "geometry_msgs/msg/Twist", {"linear": dict(zip("xyz", map(float, v[:3]))),
                                                   "angular": dict(zip("xyz", map(float, v[3:])))}
            return msgtype, {"header": _header(header_ns, "teleop"),
                             "twist": {"linear": dict(zip("xyz", map(float, v[:3]))),
                                       "angular": dict(zip("xyz", map(float, v[3:])))}}
        if key == "gripper_cmd":
            if self.defects.get("type_change") == key and second_half:
                return "std_msgs/msg/Float32", {"data": float(tr["values"][k, 0])}
            return msgtype, {"data": float(tr["values"][k, 0])}
        if key == "task":
            return msgtype, {"data": task}
        return msgtype, {"data": tr["values"][k]}

    def stream(self, task: str) -> Iterator[tuple[int, str, str, dict]]:
        """(log_ns, topic, msgtype, message) of every topic, merged in log-time order."""
        def one(key: str):
            for k, log_ns in enumerate(self.truth[key]["log_ns"]):
                yield int(log_ns), key, k
        for log_ns, key, k in heapq.merge(*(one(key) for key in self.truth)):
            msgtype, msg = self.message(key, k, task)
            yield log_ns, TOPICS[key], msgtype, msg


def ros_message(ts, msgtype: str, d: dict) -> Any:
    """A dict message -> the typestore's dataclass (unset fields take zero values)."""
    _, fields = ts.fielddefs[msgtype]
    kw = {}
    for name, (nodetype, detail) in fields:
        v = d.get(name)
        if nodetype == 2:        # a nested message
            kw[name] = ros_message(ts, detail, v or {})
        elif nodetype == 1:      # a base type
            kind = detail[0]
            kw[name] = ("" if kind == "string" else False if kind == "bool" else 0) if v is None else v
        else:                    # array / sequence
            (sub_type, sub), _ = detail
            v = [] if v is None else v
            if sub_type == 2:
                kw[name] = [ros_message(ts, sub, x) for x in v]
            elif sub[0] == "string":
                kw[name] = list(v)
            elif isinstance(v, bytes):
                kw[name] = np.frombuffer(v, np.uint8)
            else:
                kw[name] = np.asarray(v, dtype={"float64": np.float64, "float32": np.float32}.get(sub[0], sub[0]))
    return ts.types[msgtype](**kw)


def _write_mcap(path: Path, plan: _Plan, task: str, compress: bool) -> None:
    from mcap.writer import CompressionType
    from mcap_ros2._dynamic import serialize_dynamic
    from mcap_ros2.writer import Writer
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=256 * 1024,
                   compression=CompressionType.ZSTD if compress else CompressionType.NONE)
        schemas, extra_channels = {}, {}
        for log_ns, topic, msgtype, msg in plan.stream(task):
            if msgtype not in schemas:
                schemas[msgtype] = w.register_msgdef(msgtype, ts.generate_msgdef(msgtype, ros_version=2)[0])
            schema = schemas[msgtype]
            if msgtype != plan.types[_key(topic)]:
                # mcap_ros2's Writer keeps one channel per topic; a type change needs a second
                # channel on the same topic, registered on the underlying mcap writer.
                if topic not in extra_channels:
                    enc = serialize_dynamic(msgtype, schema.data.decode())[msgtype]
                    extra_channels[topic] = (w._writer.register_channel(topic, "cdr", schema.id), enc)
                channel, enc = extra_channels[topic]
                w._writer.add_message(channel, log_ns, enc(msg), log_ns)
                continue
            w.write_message(topic, schema, msg, log_time=log_ns, publish_time=log_ns)
        w.finish()


def _key(topic: str) -> str:
    return next(k for k, t in TOPICS.items() if t == topic)


def write_rosbag(path: Path, stream, fmt: str) -> None:
    """Write (log_ns, topic, msgtype, msg-dict) tuples as a ROS 1 bag or a ROS 2 bag folder
    (fmt rosbag1 / rosbag2_sqlite3 / rosbag2_mcap) with rosbags' own writers."""
    if fmt == "rosbag1":
        from rosbags.rosbag1 import Writer
        ts = get_typestore(Stores.ROS1_NOETIC)
        writer, serialize = Writer(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        ts = get_typestore(Stores.ROS2_HUMBLE)
        plugin = StoragePlugin.MCAP if fmt == "rosbag2_mcap" else StoragePlugin.SQLITE3
        writer, serialize = Writer(path, version=9, storage_plugin=plugin), ts.serialize_cdr
    with writer:
        conns = {}
        for log_ns, topic, msgtype, msg in stream:
            if (topic, msgtype) not in conns:   # a topic whose type changes gets a second connection
                conns[topic, msgtype] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(conns[topic, msgtype], log_ns, serialize(ros_message(ts, msgtype, msg), msgtype))


FORMATS = ("mcap", "rosbag1", "rosbag2_sqlite3", "rosbag2_mcap")


def write_teleop_recording(path: str | Path, fmt: str = "mcap", seconds: float = 3.0, *,
                           episodes: int = 1, size: tuple[int, int] = (64, 80), joint_hz: float = 200.0,
                           task: str = "pick up the red block", seed: int = 0,
                           defects: dict | None = None, texture: bool = False,
                           jpeg_quality: int = 90, wrist_jpeg: bool = False,
                           unique_frames: int | None = None, camera_hz: dict[str, float] | None = None) -> dict:
    """Write a teleop recording; returns the truth (see the module docstring).

    `path`: a .mcap / .bag file or a ROS 2 bag folder (must not exist). Each of
    `episodes` lasts `seconds` (0.5 s apart, /episode_event marks them when > 1).
    `texture` fills the lower frame with moving noise (realistic JPEG sizes),
    `wrist_jpeg` publishes the wrist camera as JPEG too, `unique_frames` reuses that many
    distinct (pre-encoded) frames so long recordings are quick to write. `camera_hz` sets
    a camera's rate ({"wrist": 15.0}; 30 Hz otherwise).
    Returns {"path", "fmt", "topics": {topic: {"type", "header_ns", "log_ns", "values" |
    "frame_ids"}}, "episodes": [(start_ns, stop_ns)], "task", "size", "joint_names"}.
    """
    if fmt not in FORMATS:
        raise ValueError(f"fmt must be one of {FORMATS}")
    defects = dict(defects or {})
    path = Path(path)
    plan = _Plan(seconds, episodes, joint_hz, tuple(size), defects, np.random.default_rng(seed),
                 texture, jpeg_quality, wrist_jpeg, unique_frames, camera_hz)
    if fmt == "mcap":
        _write_mcap(path, plan, task, compress=not defects.get("bad_crc"))
    else:
        write_rosbag(path, plan.stream(task), fmt)
    if defects.get("bad_crc"):
        _flip_chunk_byte(path)
    if frac := defects.get("truncate"):
        size_bytes = os.path.getsize(path)
        with open(path, "r+b") as f:
            f.truncate(int(size_bytes * frac))
    topics = {TOPICS[k]: {"type": plan.types[k], **v} for k, v in plan.truth.items()}
    return {"path": str(path), "fmt": fmt, "topics": topics, "episodes": plan.spans, "task": task,
            "size": tuple(size), "joint_names": JOINTS, "seconds": seconds}


def _flip_chunk_byte(path: Path) -> None:
    """Corrupt one payload byte of the first chunk, so only its CRC can tell."""
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    chunk = summary.chunk_indexes[0]
    offset = chunk.chunk_start_offset + chunk.chunk_length // 2
    with open(path, "r+b") as f:
        f.seek(offset)
        b = f.read(1)
        f.seek(offset)
        f.write(bytes([b[0] ^ 0xFF]))
