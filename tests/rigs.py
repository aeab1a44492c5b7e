"""Rigs unlike the Panda, written with the real writers, each with the truth behind it.

`write_rig(path, rig, fmt, ...)` writes one recording of a rig as a ROS 2 bag folder
(rosbags rosbag2 Writer, sqlite3 or mcap storage), a ROS 1 bag (rosbags rosbag1 Writer)
or an MCAP file (mcap_ros2 Writer). `write_episode_bags(folder, rig, n)` writes one ROS 2
bag per episode; `write_session_bag(path, rig, n)` one ROS 1 bag holding `n` episodes between
start/stop markers on /episode_event. The rigs (RIGS):

- `arm6`: a 6-joint industrial arm (`/joint_states`, 6 names, 100 Hz), the gripper as a
  bare `std_msgs/Float32` on `/gripper/state` (no header, 50 Hz), delta-twist commands
  (`/servo/delta_twist`, TwistStamped, 50 Hz), a gripper command (`/gripper/command`,
  Float64, 10 Hz), three cameras: `front` JPEG and `side` raw at 30 Hz, `wrist` JPEG at
  15 Hz; `side` is stamped 40 ms after its exposure (its image shows the scene 40 ms
  before its header stamp).
- `bimanual`: two 6-joint arms, each arm's JointState carrying its finger joint as 7th
  name (`/left/joint_states`, `/right/joint_states`: 14-D state), 14-D joint-position
  commands on `/bimanual/command` (Float64MultiArray: 2 x (6 joints + gripper)), four
  cameras (`top`, `front` at 30 Hz, `left_wrist`, `right_wrist` at 30 Hz).
- `mobile`: a 6-joint arm on a mobile base: `/joint_states`, base odometry `/odom`
  (nav_msgs/Odometry, 50 Hz), arm twist commands `/arm/delta_twist` (TwistStamped) and base
  velocity commands `/cmd_vel` (geometry_msgs/Twist, no header, 20 Hz), a gripper
  (`/gripper/joint_states`), two cameras (`front` on the base, `wrist`, 30 Hz).

Every image is rendered from the rig's pose at exposure time (header stamp minus the
camera's latency): a textured blob per end effector (planar kinematics of the joints) over
a textured background that moves with the camera (the wrist cameras with their arm, the
base cameras with the base), so image motion follows the arm and motion-based latency
checks have signal. The task is on /task, latched before each episode.

Each writer returns the truth: {"rig", "path", "fmt", "topics": {topic: {"type", "hz",
"header_ns", "log_ns", "values" | "frame_ids"}}, "cameras": {name: {"topic", "type", "hz",
"latency_ms"}}, "episodes": [(start_ns, stop_ns)], "state_dim", "action_dim", "state_names",
"action_names", "joint_names", "gripper_topic", "task", "size", "seconds"}.
"""
from __future__ import annotations

import heapq
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from rosbags.typesys import Stores, get_typestore

from recording_factory import T0_NS, ros_message

ARM6_JOINTS = [f"joint_{i}" for i in range(1, 7)]
ARM6_HOME = np.array([0.0, -0.9, 1.2, 0.0, 0.8, 0.0])
GRIP_OPEN, GRIP_CLOSED = 0.085, 0.0          # a parallel gripper's width (m)
EPISODE_GAP_S = 0.5
LATENCY_MS = 40.0                             # arm6's `side` camera


@dataclass(frozen=True)
class Camera:
    name: str
    topic: str
    hz: float
    jpeg: bool = True
    latency_ms: float = 0.0       # the image shows the scene this long before its header stamp
    driver_ms: float = 8.0        # log time minus header stamp
    mount: str = "world"          # world | base | wrist[:arm]


@dataclass(frozen=True)
class Rig:
    name: str
    arms: dict[str, list[str]]                    # arm -> joint names (6 each)
    cameras: list[Camera]
    joint_topics: dict[str, str]                  # arm -> JointState topic
    finger_in_joints: bool = False                # each arm's finger joint is its JointState's 7th name
    gripper_topic: str | None = None
    gripper_type: str = "sensor_msgs/msg/JointState"
    twist_topic: str | None = None                # arm delta twist (TwistStamped)
    gripper_cmd_topic: str | None = None          # Float64, no header
    array_cmd_topic: str | None = None            # Float64MultiArray joint targets (bimanual)
    base: bool = False                            # /odom + /cmd_vel
    extra: dict = field(default_factory=dict)


RIGS = {
    "arm6": Rig(
        "arm6", {"arm": ARM6_JOINTS},
        [Camera("front", "/cam_front/image_raw/compressed", 30.0),
         Camera("side", "/cam_side/image_raw", 30.0, jpeg=False, latency_ms=LATENCY_MS),
         Camera("wrist", "/cam_wrist/image_raw/compressed", 15.0, mount="wrist:arm")],
        {"arm": "/joint_states"}, gripper_topic="/gripper/state", gripper_type="std_msgs/msg/Float32",
        twist_topic="/servo/delta_twist", gripper_cmd_topic="/gripper/command"),
    "bimanual": Rig(
        "bimanual", {"left": [f"left_joint_{i}" for i in range(1, 7)],
                     "right": [f"right_joint_{i}" for i in range(1, 7)]},
        [Camera("top", "/cam_top/image_raw/compressed", 30.0),
         Camera("front", "/cam_front/image_raw/compressed", 30.0),
         Camera("left_wrist", "/left/cam_wrist/image_raw/compressed", 30.0, mount="wrist:left"),
         Camera("right_wrist", "/right/cam_wrist/image_raw/compressed", 30.0, mount="wrist:right")],
        {"left": "/left/joint_states", "right": "/right/joint_states"}, finger_in_joints=True,
        array_cmd_topic="/bimanual/command"),
    "mobile": Rig(
        "mobile", {"arm": ARM6_JOINTS},
        [Camera("front", "/base/cam_front/image_raw/compressed", 30.0, mount="base"),
         Camera("wrist", "/cam_wrist/image_raw/compressed", 30.0, mount="wrist:arm")],
        {"arm": "/joint_states"}, gripper_topic="/gripper/joint_states",
        twist_topic="/arm/delta_twist", gripper_cmd_topic="/gripper/command", base=True),
}


# ---- the rig's motion: smooth, non-periodic within an episode, speed that varies ----

def joint_positions(t_s: np.ndarray, arm: int = 0) -> np.ndarray:
    """[N, 6] joint angles (rad) at t: two sines per joint at unrelated frequencies, so the
    speed rises and falls (a frame-difference fit needs varying motion)."""
    j = np.arange(6)
    f1, f2 = 0.23 + 0.07 * j + 0.05 * arm, 0.61 + 0.11 * j
    return (ARM6_HOME + 0.45 * np.sin(2 * np.pi * f1 * t_s[:, None] + j + arm)
            + 0.2 * np.sin(2 * np.pi * f2 * t_s[:, None] + 2 * j))


def finger_position(t_s: np.ndarray, seconds: float, arm: int = 0) -> np.ndarray:
    """[N] gripper width: open, closes over 0.3 s at 40% of each episode, opens at 80%."""
    phase = (t_s % (seconds + EPISODE_GAP_S)) / seconds - 0.05 * arm
    ramp = 0.3 / seconds
    closing = np.clip((phase - 0.4) / ramp, 0, 1) * (1 - np.clip((phase - 0.8) / ramp, 0, 1))
    return GRIP_OPEN + (GRIP_CLOSED - GRIP_OPEN) * closing


def base_pose(t_s: np.ndarray) -> np.ndarray:
    """[N, 3] base x, y (m), yaw (rad): drives forward and turns slowly."""
    return np.stack([0.3 * t_s + 0.2 * np.sin(0.7 * t_s), 0.15 * np.sin(0.4 * t_s), 0.3 * np.sin(0.25 * t_s)], 1)


def base_velocity(t_s: np.ndarray) -> np.ndarray:
    """[N, 3] the base's commanded vx, vy, wz: the derivative of base_pose."""
    return np.stack([0.3 + 0.14 * np.cos(0.7 * t_s), 0.06 * np.cos(0.4 * t_s), 0.075 * np.cos(0.25 * t_s)], 1)


def end_effector(q: np.ndarray) -> np.ndarray:
    """[N, 2] planar end-effector position (m) of joints 1-3 (links 0.4, 0.35, 0.2)."""
    a = np.cumsum(q[:, :3] * np.array([1.0, 1.0, 1.0]), axis=1)
    links = np.array([0.4, 0.35, 0.2])
    return np.stack([(links * np.cos(a)).sum(1), (links * np.sin(a)).sum(1)], 1)


def twist_of(t_s: np.ndarray, arm: int = 0) -> np.ndarray:
    """[N, 6] the arm's delta twist: the end effector's velocity (finite difference) plus
    the wrist joints' rates, as a servo command would carry."""
    dt = 1e-3
    v = (end_effector(joint_positions(t_s + dt, arm)) - end_effector(joint_positions(t_s - dt, arm))) / (2 * dt)
    w = (joint_positions(t_s + dt, arm) - joint_positions(t_s - dt, arm))[:, 3:] / (2 * dt)
    return np.concatenate([v, np.zeros((len(t_s), 1)), w], 1)


# ---- images ----

class Scene:
    """Renders a camera's view of the rig at given times (seconds since T0)."""

    def __init__(self, rig: Rig, size: tuple[int, int], rng: np.random.Generator):
        self.rig, self.size = rig, size
        h, w = size
        noise = rng.integers(0, 256, (h // 4 + 2, w // 4 + 2, 3)).astype(np.uint8)
        self.world = cv2.resize(noise, (3 * w, 3 * h), interpolation=cv2.INTER_CUBIC)   # room to pan
        blob = rng.integers(0, 256, (6, 6, 3)).astype(np.uint8)
        self.blob = cv2.resize(blob, (w // 3, w // 3), interpolation=cv2.INTER_CUBIC)
        yy, xx = np.mgrid[: w // 3, : w // 3] - (w // 3 - 1) / 2
        self.mask = np.clip(1.2 - np.hypot(yy, xx) / (w // 6), 0, 1)[..., None]

    def render(self, cam: Camera, t_s: float) -> np.ndarray:
        h, w = self.size
        t = np.array([t_s])
        arms = list(self.rig.arms)
        ee = {a: end_effector(joint_positions(t, i))[0] for i, a in enumerate(arms)}
        px = w / 1.2                                     # pixels per metre
        pan = np.zeros(2)
        if cam.mount == "base" or self.rig.base:
            b = base_pose(t)[0]
            pan += np.array([b[0] * px * 0.5 + b[2] * w * 0.5, b[1] * px * 0.5])
        if cam.mount.startswith("wrist"):
            arm = cam.mount.split(":")[1]
            pan += ee[arm] * px * 0.8
        m = np.float32([[1, 0, -w - pan[0] % w], [0, 1, -h - pan[1] % h]])
        img = cv2.warpAffine(self.world, m, (w, h), flags=cv2.INTER_LINEAR).astype(np.float32)
        if not cam.mount.startswith("wrist"):
            for i, a in enumerate(arms):
                cx = w / 2 + (ee[a][0] - 0.4) * px + (i - (len(arms) - 1) / 2) * w / 3
                cy = h / 2 - ee[a][1] * px * 0.6
                self._blob(img, cx, cy)
        return np.clip(img, 0, 255).astype(np.uint8)

    def _blob(self, img: np.ndarray, cx: float, cy: float) -> None:
        h, w = img.shape[:2]
        s = self.blob.shape[0]
        m = np.float32([[1, 0, cx - s / 2], [0, 1, cy - s / 2]])
        blob = cv2.warpAffine(self.blob, m, (w, h), flags=cv2.INTER_LINEAR).astype(np.float32)
        mask = cv2.warpAffine(self.mask.astype(np.float32), m, (w, h), flags=cv2.INTER_LINEAR)[..., None]
        img[:] = img * (1 - mask) + blob * mask


# ---- the plan: every message's times and values ----

def _stamp(ns: int) -> dict:
    sec, nsec = divmod(int(ns), 10**9)
    return {"sec": sec, "nanosec": nsec}


def _header(ns: int, frame: str = "") -> dict:
    return {"stamp": _stamp(ns), "frame_id": frame}


def _vec3(v) -> dict:
    return dict(zip("xyz", map(float, v)))


@dataclass
class _Stream:
    topic: str
    msgtype: str
    hz: float
    header_ns: np.ndarray
    log_ns: np.ndarray
    values: np.ndarray | list | None
    build: Callable[[int], dict]
    frame_ids: np.ndarray | None = None


class _Plan:
    def __init__(self, rig: Rig, seconds: float, episodes: int, size: tuple[int, int], seed: int,
                 task: str, joint_hz: float, jpeg_quality: int):
        self.rig, self.seconds, self.size, self.task = rig, seconds, size, task
        self.rng = np.random.default_rng(seed)
        self.jpeg_quality = jpeg_quality
        self.scene = Scene(rig, size, self.rng)
        # seed offsets the clock so different episodes show different motion
        t0 = T0_NS + int(seed * 97.3e9)
        self.t0 = t0
        self.spans = [(t0 + int(e * (seconds + EPISODE_GAP_S) * 1e9),
                       t0 + int((e * (seconds + EPISODE_GAP_S) + seconds) * 1e9)) for e in range(episodes)]
        first, last = self.spans[0][0], self.spans[-1][1]
        self.streams: dict[str, _Stream] = {}
        for cam in rig.cameras:
            self._camera(cam, first, last)
        pad = int(0.3e9)
        for i, (arm, names) in enumerate(rig.arms.items()):
            self._joints(rig.joint_topics[arm], names, i, first - pad, last + pad, joint_hz)
        if rig.gripper_topic:
            self._gripper(first - pad, last + pad)
        if rig.twist_topic:
            self._twist(first - pad, last + pad)
        if rig.gripper_cmd_topic:
            self._gripper_cmd(first, last)
        if rig.array_cmd_topic:
            self._array_cmd(first - pad, last + pad)
        if rig.base:
            self._base(first - pad, last + pad)
        task_ns = np.array([a - int(0.2e9) for a, _ in self.spans], np.int64)
        self.streams["/task"] = _Stream("/task", "std_msgs/msg/String", 0.0, task_ns, task_ns, None,
                                        lambda k: {"data": task})
        if episodes > 1:
            marks = np.array([t for span in self.spans for t in span], np.int64)
            words = ["start", "stop"] * episodes
            self.streams["/episode_event"] = _Stream("/episode_event", "std_msgs/msg/String", 0.0, marks, marks,
                                                     words, lambda k: {"data": words[k]})

    def _ticks(self, a: int, b: int, hz: float, jitter_ns: float = 0.0) -> np.ndarray:
        t = np.arange(a, b, 1e9 / hz).astype(np.int64)
        if jitter_ns:
            t = t + self.rng.normal(0, jitter_ns, len(t)).astype(np.int64)
        return t

    def _log(self, header: np.ndarray, delay_ms: float, spread_ms: float = 0.3) -> np.ndarray:
        return header + int(delay_ms * 1e6) + np.abs(self.rng.normal(0, spread_ms * 1e6, len(header))).astype(np.int64)

    def _s(self, ns: np.ndarray) -> np.ndarray:
        return (np.asarray(ns) - T0_NS) / 1e9

    def _camera(self, cam: Camera, first: int, last: int) -> None:
        header = self._ticks(first, last, cam.hz, jitter_ns=1e6)
        log = self._log(header, cam.driver_ms, 1.0)
        exposure = self._s(header) - cam.latency_ms / 1e3
        msgtype = "sensor_msgs/msg/CompressedImage" if cam.jpeg else "sensor_msgs/msg/Image"

        def build(k: int) -> dict:
            img = self.scene.render(cam, float(exposure[k]))
            if cam.jpeg:
                jpg = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])[1]
                return {"header": _header(header[k], f"cam_{cam.name}"), "format": "jpeg", "data": jpg.tobytes()}
            h, w = self.size
            return {"header": _header(header[k], f"cam_{cam.name}"), "height": h, "width": w, "encoding": "bgr8",
                    "is_bigendian": 0, "step": w * 3, "data": np.ascontiguousarray(img[..., ::-1]).tobytes()}
        self.streams[cam.topic] = _Stream(cam.topic, msgtype, cam.hz, header, log, None, build,
                                          frame_ids=np.arange(len(header)))

    def _joints(self, topic: str, names: list[str], arm: int, a: int, b: int, hz: float) -> None:
        header = self._ticks(a, b, hz)
        t = self._s(header)
        values = joint_positions(t, arm)
        names = list(names)
        if self.rig.finger_in_joints:
            values = np.concatenate([values, finger_position(t, self.seconds, arm)[:, None]], 1)
            names = names + [names[0].rsplit("_joint", 1)[0] + "_finger_joint"]
        n = len(names)
        self.streams[topic] = _Stream(topic, "sensor_msgs/msg/JointState", hz, header, self._log(header, 0.5), values,
                                      lambda k: {"header": _header(header[k]), "name": names,
                                                 "position": [float(x) for x in values[k]],
                                                 "velocity": [0.0] * n, "effort": [0.0] * n})

    def _gripper(self, a: int, b: int) -> None:
        topic, msgtype = self.rig.gripper_topic, self.rig.gripper_type
        if msgtype == "std_msgs/msg/Float32":         # no header: its log time is all there is
            log = self._ticks(a, b, 50.0) + 1_000_000
            values = finger_position(self._s(log), self.seconds)[:, None]
            self.streams[topic] = _Stream(topic, msgtype, 50.0, log, log, values,
                                          lambda k: {"data": float(values[k, 0])})
            return
        header = self._ticks(a, b, 100.0)
        values = finger_position(self._s(header), self.seconds)[:, None]
        self.streams[topic] = _Stream(topic, msgtype, 100.0, header, self._log(header, 0.8), values,
                                      lambda k: {"header": _header(header[k]), "name": ["gripper_finger_joint"],
                                                 "position": [float(values[k, 0])], "velocity": [0.0],
                                                 "effort": [0.0]})

    def _twist(self, a: int, b: int) -> None:
        topic = self.rig.twist_topic
        header = self._ticks(a, b, 50.0)
        values = twist_of(self._s(header) + 0.05)           # the command leads the arm by 50 ms
        self.streams[topic] = _Stream(topic, "geometry_msgs/msg/TwistStamped", 50.0, header, self._log(header, 2.0),
                                      values, lambda k: {"header": _header(header[k], "tool0"),
                                                         "twist": {"linear": _vec3(values[k, :3]),
                                                                   "angular": _vec3(values[k, 3:])}})

    def _gripper_cmd(self, a: int, b: int) -> None:
        topic = self.rig.gripper_cmd_topic
        log = self._ticks(a, b, 10.0) + 1_000_000
        values = finger_position(self._s(log) + 0.2, self.seconds)[:, None]   # leads the fingers
        self.streams[topic] = _Stream(topic, "std_msgs/msg/Float64", 10.0, log, log, values,
                                      lambda k: {"data": float(values[k, 0])})

    def _array_cmd(self, a: int, b: int) -> None:
        topic = self.rig.array_cmd_topic
        log = self._ticks(a, b, 50.0) + 1_500_000
        t = self._s(log) + 0.05                           # joint targets 50 ms ahead
        values = np.concatenate([np.concatenate([joint_positions(t, i), finger_position(t, self.seconds, i)[:, None]], 1)
                                 for i in range(len(self.rig.arms))], 1)
        self.streams[topic] = _Stream(topic, "std_msgs/msg/Float64MultiArray", 50.0, log, log, values,
                                      lambda k: {"layout": {"dim": [], "data_offset": 0},
                                                 "data": [float(x) for x in values[k]]})

    def _base(self, a: int, b: int) -> None:
        header = self._ticks(a, b, 50.0)
        t = self._s(header)
        pose, vel = base_pose(t), base_velocity(t)
        values = np.concatenate([pose, vel], 1)          # x, y, yaw, vx, vy, wz

        def odom(k: int) -> dict:
            x, y, yaw = pose[k]
            return {"header": _header(header[k], "odom"), "child_frame_id": "base_link",
                    "pose": {"pose": {"position": _vec3([x, y, 0.0]),
                                      "orientation": {"x": 0.0, "y": 0.0, "z": float(np.sin(yaw / 2)),
                                                      "w": float(np.cos(yaw / 2))}},
                             "covariance": [0.0] * 36},
                    "twist": {"twist": {"linear": _vec3([vel[k, 0], vel[k, 1], 0.0]),
                                        "angular": _vec3([0.0, 0.0, vel[k, 2]])},
                              "covariance": [0.0] * 36}}
        self.streams["/odom"] = _Stream("/odom", "nav_msgs/msg/Odometry", 50.0, header, self._log(header, 1.0),
                                        values, odom)
        log = self._ticks(a, b, 20.0) + 2_000_000
        cmd = base_velocity(self._s(log) + 0.1)
        self.streams["/cmd_vel"] = _Stream("/cmd_vel", "geometry_msgs/msg/Twist", 20.0, log, log, cmd,
                                           lambda k: {"linear": _vec3([cmd[k, 0], cmd[k, 1], 0.0]),
                                                      "angular": _vec3([0.0, 0.0, cmd[k, 2]])})

    def stream(self) -> Iterator[tuple[int, str, str, dict]]:
        """(log_ns, topic, msgtype, message) of every topic, merged in log-time order."""
        def one(s: _Stream):
            for k, log_ns in enumerate(s.log_ns):
                yield int(log_ns), s.topic, k
        for log_ns, topic, k in heapq.merge(*(one(s) for s in self.streams.values())):
            s = self.streams[topic]
            yield log_ns, topic, s.msgtype, s.build(k)


# ---- writers ----

def _write_mcap(path: Path, plan: _Plan) -> None:
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        schemas = {}
        for log_ns, topic, msgtype, msg in plan.stream():
            if msgtype not in schemas:
                schemas[msgtype] = w.register_msgdef(msgtype, ts.generate_msgdef(msgtype, ros_version=2)[0])
            w.write_message(topic, schemas[msgtype], msg, log_time=log_ns, publish_time=log_ns)
        w.finish()


def _write_rosbag(path: Path, plan: _Plan, fmt: str) -> None:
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
        for log_ns, topic, msgtype, msg in plan.stream():
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(conns[topic], log_ns, serialize(ros_message(ts, msgtype, msg), msgtype))


FORMATS = ("mcap", "rosbag1", "rosbag2_sqlite3", "rosbag2_mcap")


def write_rig(path: str | Path, rig: str = "arm6", fmt: str = "rosbag2_sqlite3", seconds: float = 3.0, *,
              episodes: int = 1, size: tuple[int, int] = (48, 64), seed: int = 0,
              task: str = "put the part in the bin", joint_hz: float = 100.0, jpeg_quality: int = 90) -> dict:
    """Write one recording of `rig` (RIGS) and return its truth (see the module docstring).

    `path`: a .mcap / .bag file or a ROS 2 bag folder (must not exist); `size` (h, w) of
    every camera; `episodes` > 1 adds start/stop markers on /episode_event.
    """
    if fmt not in FORMATS:
        raise ValueError(f"fmt must be one of {FORMATS}")
    spec = RIGS[rig]
    path = Path(path)
    plan = _Plan(spec, seconds, episodes, tuple(size), seed, task, joint_hz, jpeg_quality)
    if fmt == "mcap":
        _write_mcap(path, plan)
    else:
        _write_rosbag(path, plan, fmt)
    return {"rig": rig, "path": str(path), "fmt": fmt, "episodes": plan.spans, "task": task,
            "size": tuple(size), "seconds": seconds, **rig_dims(rig),
            "topics": {t: {"type": s.msgtype, "hz": s.hz, "header_ns": s.header_ns, "log_ns": s.log_ns,
                           **({"frame_ids": s.frame_ids} if s.frame_ids is not None else {"values": s.values})}
                       for t, s in plan.streams.items()}}


def rig_dims(rig: str) -> dict:
    """What a correct ingest of the rig gives: state/action dims and names, the cameras."""
    spec = RIGS[rig]
    joints = [n for names in spec.arms.values() for n in names]
    if spec.finger_in_joints:
        state = [n for arm, names in spec.arms.items() for n in [*names, f"{arm}_finger_joint"]]
    else:
        state = [*joints, "gripper"]
    if spec.base:
        state += ["base_x", "base_y", "base_yaw", "base_vx", "base_vy", "base_wz"]
    if spec.array_cmd_topic:
        action = [f"{n}_target" for n in state]
    else:
        action = ["vx", "vy", "vz", "wx", "wy", "wz", "gripper"]
        if spec.base:
            action += ["base_vx", "base_vy", "base_wz"]
    return {"state_dim": len(state), "action_dim": len(action), "state_names": state, "action_names": action,
            "joint_names": joints, "gripper_topic": spec.gripper_topic,
            "cameras": {c.name: {"topic": c.topic, "hz": c.hz, "latency_ms": c.latency_ms,
                                 "type": "sensor_msgs/msg/CompressedImage" if c.jpeg else "sensor_msgs/msg/Image"}
                        for c in spec.cameras}}


def write_episode_bags(folder: str | Path, rig: str = "arm6", n: int = 2, seconds: float = 3.0,
                       fmt: str = "rosbag2_sqlite3", **kw) -> list[dict]:
    """`n` ROS 2 bag folders `episode_000`..., one episode each (the rig's clock runs on
    between them: each is a new take); returns their truths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return [write_rig(folder / f"episode_{i:03d}", rig, fmt, seconds, seed=i, **kw) for i in range(n)]


def write_session_bag(path: str | Path, rig: str = "arm6", n: int = 3, seconds: float = 3.0, **kw) -> dict:
    """One ROS 1 bag holding `n` episodes between start/stop markers on /episode_event."""
    return write_rig(path, rig, "rosbag1", seconds, episodes=n, **kw)
