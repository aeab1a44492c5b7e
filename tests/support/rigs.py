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
camera's latency): each arm drawn as a two-link chain of its joints 1-3 with its gripper's
opening at the hand, over a fixed texture per camera (plus sensor noise), so image motion follows the arm and
motion-based latency checks have signal. The arms move like teleop: eased moves between
random poses, with pauses. The task is on /task, latched before each episode.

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

from support.recording_factory import T0_NS, write_rosbag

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
    mount: str = "world"          # world | base | wrist[:arm]: where it sits (every view is drawn alike)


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
    # the gripper's raw values fully open / closed, in the rig's own units (a finger width in
    # metres by default; 0..100, 0..255, radians, or inverted, for drawn rigs)
    gripper_open: float = 0.085
    gripper_closed: float = 0.0
    # the gripper command's own open / closed values; None: the same as the state's
    cmd_open: float | None = None
    cmd_closed: float | None = None
    finger_names: dict[str, str] | None = None    # arm -> its finger joint's name (finger_in_joints)
    task_topic: str = "/task"

    def closing_to_state(self, c: np.ndarray) -> np.ndarray:
        return self.gripper_open + (self.gripper_closed - self.gripper_open) * c

    def closing_to_command(self, c: np.ndarray) -> np.ndarray:
        o = self.gripper_open if self.cmd_open is None else self.cmd_open
        k = self.gripper_closed if self.cmd_closed is None else self.cmd_closed
        return o + (k - o) * c

    def finger_name(self, arm: str) -> str:
        if self.finger_names and arm in self.finger_names:
            return self.finger_names[arm]
        return f"{arm}_finger_joint"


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

_KNOTS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _knots(arm: int, until: float) -> tuple[np.ndarray, np.ndarray]:
    """Arm `arm`'s teleop-like plan (knot times from -10 s, poses [K, 6]): moves of 0.8-1.6 s
    between random poses within 0.5 rad of home (joint rates up to ~1.9 rad/s), a quarter of them pauses (the pose is held); one plan
    per arm for the whole clock, extended as far as asked, the same whatever was asked first."""
    times, poses = _KNOTS.get(arm, (np.array([-10.0]), ARM6_HOME[None].copy()))
    while times[-1] < until + 2:         # in chunks of 64 knots, each seeded by its index
        rng = np.random.default_rng([arm, len(times) // 64])
        new_t = times[-1] + np.cumsum(rng.uniform(0.8, 1.6, 64))
        new_p = ARM6_HOME + rng.uniform(-0.5, 0.5, (64, 6))
        hold = rng.random(64) < 0.25
        for i in range(64):
            if hold[i]:
                new_p[i] = new_p[i - 1] if i else poses[-1]
        times, poses = np.concatenate([times, new_t]), np.concatenate([poses, new_p])
    _KNOTS[arm] = (times, poses)
    return times, poses


def joint_positions(t_s: np.ndarray, arm: int = 0, n: int = 6) -> np.ndarray:
    """[N, n] joint angles (rad) at t: eased moves between the plan's poses, with pauses,
    so the speed rises, falls and stops (a frame-difference fit needs varying motion).
    Joints past the sixth come from a plan of their own (the first six stay as they are)."""
    if n != 6:
        q = joint_positions(t_s, arm)
        return q[:, :n] if n < 6 else np.concatenate([q, joint_positions(t_s, arm + 50)[:, :n - 6]], 1)
    t_s = np.asarray(t_s, dtype=float)
    knots, poses = _knots(arm, float(t_s.max()) if t_s.size else 0.0)
    i = np.clip(np.searchsorted(knots, t_s, side="right") - 1, 0, len(knots) - 2)
    u = np.clip((t_s - knots[i]) / (knots[i + 1] - knots[i]), 0, 1)
    ease = (3 * u ** 2 - 2 * u ** 3)[:, None]
    return poses[i] * (1 - ease) + poses[i + 1] * ease


def closing(t_s: np.ndarray, seconds: float, arm: int = 0) -> np.ndarray:
    """[N] how closed the gripper is, 0 open .. 1 closed: closes over 0.3 s at 40% of each
    episode, opens at 80%."""
    phase = (t_s % (seconds + EPISODE_GAP_S)) / seconds - 0.05 * arm
    ramp = 0.3 / seconds
    return np.clip((phase - 0.4) / ramp, 0, 1) * (1 - np.clip((phase - 0.8) / ramp, 0, 1))


def finger_position(t_s: np.ndarray, seconds: float, arm: int = 0) -> np.ndarray:
    """[N] gripper width (m) of the shipped rigs."""
    return GRIP_OPEN + (GRIP_CLOSED - GRIP_OPEN) * closing(t_s, seconds, arm)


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
    """Renders a camera's view of the rig at given times (seconds since T0): each arm as a
    two-link planar chain from its joints 1-3 (a thick link, a thinner one) with its
    gripper's opening as a bar at the hand, over a fixed random texture per camera, with sensor noise; each
    camera sees the rig from its own place (the arms' bases shift with the view). A camera on a
    mobile base sees the texture slide by the base pose."""

    def __init__(self, rig: Rig, size: tuple[int, int], rng: np.random.Generator):
        self.rig, self.size, self.rng = rig, size, np.random.default_rng(rng.integers(2**32))
        self.textures = {c.name: rng.integers(40, 120, tuple(size) + (3,), dtype=np.uint8) for c in rig.cameras}
        for c in rig.cameras:       # a world that slides past at sub-pixel steps: smooth, as a lens sees it
            if rig.base and c.mount == "base":
                self.textures[c.name] = cv2.GaussianBlur(self.textures[c.name], (0, 0), 1.0)
        self.view = {c.name: i for i, c in enumerate(rig.cameras)}
        self.seconds = None           # set by the plan: the gripper's open/close phase

    def render(self, cam: Camera, t_s: float) -> np.ndarray:
        h, w = self.size
        img = self.textures[cam.name].copy()
        t = np.array([t_s])
        arms = list(self.rig.arms)
        view = self.view[cam.name] % 3
        scale = h / 48
        if self.rig.base and cam.mount == "base":
            # a camera on a mobile base sees the world slide past as the base moves (the
            # texture shifts by the base pose, wrapping round); the arm rides with the camera
            x, y, yaw = base_pose(t)[0]
            dx, dy = scale * (20 * x + 30 * yaw) % w, scale * 20 * y % h
            img = cv2.warpAffine(img, np.float32([[1, 0, -dx], [0, 1, -dy]]), (w, h), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_WRAP)
        for i in range(len(arms)):
            q = joint_positions(t, i)[0] - ARM6_HOME
            g = 1 - closing(t, self.seconds, i)[0]
            x0 = 0.3 + 0.2 * view if len(arms) == 1 else 0.2 + 0.6 * i + 0.05 * (view - 1)
            base = np.array([w * x0, h * 0.9])
            a1, a2 = -np.pi / 2 + 1.6 * q[0], 1.8 * q[1] + 0.6 * q[2]
            elbow = base + 22 * scale * np.array([np.cos(a1), np.sin(a1)])
            hand = elbow + 18 * scale * np.array([np.cos(a1 + a2), np.sin(a1 + a2)])
            pts = [tuple(int(round(v)) for v in x) for x in (base, elbow, hand)]
            cv2.line(img, pts[0], pts[1], (230, 200, 40), max(1, round(4 * scale)))
            cv2.line(img, pts[1], pts[2], (40, 200, 230), max(1, round(3 * scale)))
            half = int(2 + 6 * g)
            cv2.rectangle(img, (pts[2][0] - half, pts[2][1] - 2), (pts[2][0] + half, pts[2][1] + 2),
                          (250, 250, 250), -1)
        # sensor noise: no two images are identical, even while the arm pauses
        noise = self.rng.normal(0, 2.0, img.shape)
        return np.clip(img + noise, 0, 255).astype(np.uint8)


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
        self.scene.seconds = seconds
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
        self.streams[rig.task_topic] = _Stream(rig.task_topic, "std_msgs/msg/String", 0.0, task_ns, task_ns, None,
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
        values = joint_positions(t, arm, len(names))
        names = list(names)
        if self.rig.finger_in_joints:
            g = self.rig.closing_to_state(closing(t, self.seconds, arm))
            values = np.concatenate([values, g[:, None]], 1)
            names = names + [self.rig.finger_name(list(self.rig.arms)[arm])]
        n = len(names)
        self.streams[topic] = _Stream(topic, "sensor_msgs/msg/JointState", hz, header, self._log(header, 0.5), values,
                                      lambda k: {"header": _header(header[k]), "name": names,
                                                 "position": [float(x) for x in values[k]],
                                                 "velocity": [0.0] * n, "effort": [0.0] * n})

    def _gripper(self, a: int, b: int) -> None:
        topic, msgtype = self.rig.gripper_topic, self.rig.gripper_type
        if msgtype == "std_msgs/msg/Float32":         # no header: its log time is all there is
            log = self._ticks(a, b, 50.0) + 1_000_000
            values = self.rig.closing_to_state(closing(self._s(log), self.seconds))[:, None]
            self.streams[topic] = _Stream(topic, msgtype, 50.0, log, log, values,
                                          lambda k: {"data": float(values[k, 0])})
            return
        header = self._ticks(a, b, 100.0)
        values = self.rig.closing_to_state(closing(self._s(header), self.seconds))[:, None]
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
        values = self.rig.closing_to_command(closing(self._s(log) + 0.2, self.seconds))[:, None]   # leads the fingers
        self.streams[topic] = _Stream(topic, "std_msgs/msg/Float64", 10.0, log, log, values,
                                      lambda k: {"data": float(values[k, 0])})

    def _array_cmd(self, a: int, b: int) -> None:
        topic = self.rig.array_cmd_topic
        log = self._ticks(a, b, 50.0) + 1_500_000
        t = self._s(log) + 0.05                           # joint targets 50 ms ahead
        values = np.concatenate([np.concatenate([joint_positions(t, i, len(names)),
                                                 self.rig.closing_to_command(closing(t, self.seconds, i))[:, None]], 1)
                                 for i, names in enumerate(self.rig.arms.values())], 1)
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


FORMATS = ("mcap", "rosbag1", "rosbag2_sqlite3", "rosbag2_mcap", "foxglove_protobuf", "foxglove_json")


def write_rig(path: str | Path, rig: str | Rig = "arm6", fmt: str = "rosbag2_sqlite3", seconds: float = 3.0, *,
              episodes: int = 1, size: tuple[int, int] = (48, 64), seed: int = 0,
              task: str = "put the part in the bin", joint_hz: float = 100.0, jpeg_quality: int = 90) -> dict:
    """Write one recording of `rig` (a name in RIGS, or a drawn `Rig`) and return its truth
    (see the module docstring).

    `path`: a .mcap / .bag file or a ROS 2 bag folder (must not exist); `size` (h, w) of
    every camera; `episodes` > 1 adds start/stop markers on /episode_event. The foxglove_*
    formats write the same messages as Foxglove-schema MCAP (tests/support/foxglove_writer.py).
    """
    if fmt not in FORMATS:
        raise ValueError(f"fmt must be one of {FORMATS}")
    spec = RIGS[rig] if isinstance(rig, str) else rig
    path = Path(path)
    plan = _Plan(spec, seconds, episodes, tuple(size), seed, task, joint_hz, jpeg_quality)
    if fmt == "mcap":
        _write_mcap(path, plan)
    elif fmt.startswith("foxglove_"):
        from support.foxglove_writer import write_foxglove_mcap
        write_foxglove_mcap(path, plan.stream(), fmt.split("_", 1)[1])
    else:
        write_rosbag(path, plan.stream(), fmt)
    return {"rig": spec.name, "path": str(path), "fmt": fmt, "episodes": plan.spans, "task": task,
            "size": tuple(size), "seconds": seconds, **rig_dims(rig),
            "topics": {t: {"type": s.msgtype, "hz": s.hz, "header_ns": s.header_ns, "log_ns": s.log_ns,
                           **({"frame_ids": s.frame_ids} if s.frame_ids is not None else {"values": s.values})}
                       for t, s in plan.streams.items()}}


def rig_dims(rig: str | Rig) -> dict:
    """What a correct ingest of the rig gives: state/action dims and names, the cameras."""
    spec = RIGS[rig] if isinstance(rig, str) else rig
    joints = [n for names in spec.arms.values() for n in names]
    if spec.finger_in_joints:
        state = [n for arm, names in spec.arms.items() for n in [*names, spec.finger_name(arm)]]
    else:
        state = [*joints, *(["gripper"] if spec.gripper_topic else [])]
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
