"""A 6-joint arm rig recorded one ROS 2 bag per episode, with cameras that see the arm.

Written by rosbags' rosbag2 Writer (sqlite3): joint states (6 joints, 100 Hz, header
stamps), a gripper state as std_msgs/Float32 (50 Hz, no header), a TwistStamped command
(50 Hz), and three raw Image cameras: `front` and `side` at 30 Hz, `wrist` at 15 Hz. Each
image draws the arm (two links of a planar chain from joints 0-2) and the gripper's
opening over a fixed texture, at the scene time stamp - lag: `lags_ms` gives a camera
stamped after its exposure. Motion is teleop-like: moves between random poses with pauses.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.typesys import Stores, get_typestore

from recording_factory import T0_NS, ros_message

JOINTS = [f"joint{i}" for i in range(1, 7)]
CAMERAS = {"front": 30.0, "side": 30.0, "wrist": 15.0}
SIZE = (48, 64)


def _arm(seed: int, seconds: float):
    """q(t) [6] and gripper(t) functions: smooth moves between random targets, with pauses."""
    rng = np.random.default_rng(seed)
    knots, t = [0.0], 0.0
    while t < seconds + 1:
        t += rng.uniform(0.6, 1.6)
        knots.append(t)
    knots = np.array(knots)
    poses = rng.uniform(-1.0, 1.0, (len(knots), 6))
    poses[1:][rng.random(len(knots) - 1) < 0.25] = np.nan       # a pause: hold the previous pose
    for i in range(1, len(poses)):
        if np.isnan(poses[i]).any():
            poses[i] = poses[i - 1]
    grip = (rng.random(len(knots)) < 0.5).astype(float)

    def smooth(t_s: np.ndarray, values: np.ndarray) -> np.ndarray:
        i = np.clip(np.searchsorted(knots, t_s) - 1, 0, len(knots) - 2)
        u = np.clip((t_s - knots[i]) / (knots[i + 1] - knots[i]), 0, 1)
        s = (3 * u ** 2 - 2 * u ** 3)[..., None]           # ease in/out
        return values[i] * (1 - s) + values[i + 1] * s
    return (lambda ts: smooth(ts, poses)), (lambda ts: smooth(ts, grip[:, None])[:, 0])


def _render(q: np.ndarray, g: float, texture: np.ndarray, view: int) -> np.ndarray:
    import cv2
    h, w = SIZE
    img = texture.copy()
    base = np.array([w * (0.3 + 0.2 * view), h * 0.9])
    a1, a2 = -np.pi / 2 + 0.8 * q[0], 0.9 * q[1] + 0.3 * q[2]
    elbow = base + 22 * np.array([np.cos(a1), np.sin(a1)])
    hand = elbow + 18 * np.array([np.cos(a1 + a2), np.sin(a1 + a2)])
    p = [tuple(int(round(v)) for v in x) for x in (base, elbow, hand)]
    cv2.line(img, p[0], p[1], (230, 200, 40), 4)
    cv2.line(img, p[1], p[2], (40, 200, 230), 3)
    open_px = int(2 + 6 * g)
    cv2.rectangle(img, (p[2][0] - open_px, p[2][1] - 2), (p[2][0] + open_px, p[2][1] + 2), (250, 250, 250), -1)
    return img


def write_episode_bag(path: str | Path, seed: int, seconds: float = 15.0,
                      lags_ms: dict[str, float] | None = None) -> Path:
    """One episode's ROS 2 bag folder; `lags_ms`: camera -> ms its stamps trail its exposure."""
    path, lags = Path(path), dict(lags_ms or {})
    from rosbags.rosbag2 import StoragePlugin, Writer
    ts = get_typestore(Stores.ROS2_HUMBLE)
    q_of, g_of = _arm(seed, seconds)
    rng = np.random.default_rng(1000 + seed)
    textures = {c: rng.integers(40, 120, SIZE + (3,), dtype=np.uint8) for c in CAMERAS}
    t0 = T0_NS + seed * 100 * 10**9
    msgs = []          # (log_ns, topic, msgtype, dict)

    def hdr(ns):
        return {"stamp": {"sec": int(ns) // 10**9, "nanosec": int(ns) % 10**9}, "frame_id": ""}
    for k, t in enumerate(np.arange(0, seconds, 0.01)):
        ns = t0 + int(t * 1e9)
        msgs.append((ns + 500_000, "/arm/joint_states", "sensor_msgs/msg/JointState",
                     {"header": hdr(ns), "name": JOINTS, "position": [float(x) for x in q_of(np.array([t]))[0]],
                      "velocity": [0.0] * 6, "effort": [0.0] * 6}))
    for t in np.arange(0, seconds, 0.02):
        ns = t0 + int(t * 1e9)
        msgs.append((ns + 300_000, "/gripper/state", "std_msgs/msg/Float32", {"data": float(g_of(np.array([t]))[0])}))
        v = (q_of(np.array([t + 0.02])) - q_of(np.array([t])))[0] / 0.02
        msgs.append((ns + 200_000, "/cmd/twist", "geometry_msgs/msg/TwistStamped",
                     {"header": hdr(ns), "twist": {"linear": dict(zip("xyz", map(float, v[:3]))),
                                                   "angular": dict(zip("xyz", map(float, v[3:])))}}))
    for view, (cam, hz) in enumerate(CAMERAS.items()):
        lag = lags.get(cam, 0.0) / 1e3
        for t in np.arange(0.05, seconds, 1 / hz) + rng.normal(0, 0.001, int(np.ceil((seconds - 0.05) * hz))):
            exposure = t - lag
            img = _render(q_of(np.array([exposure]))[0], float(g_of(np.array([exposure]))[0]), textures[cam], view)
            ns = t0 + int(t * 1e9)
            msgs.append((ns + 2_000_000, f"/{cam}/image_raw", "sensor_msgs/msg/Image",
                         {"header": hdr(ns), "height": SIZE[0], "width": SIZE[1], "encoding": "rgb8",
                          "is_bigendian": 0, "step": SIZE[1] * 3, "data": img.tobytes()}))
    msgs.sort(key=lambda m: m[0])
    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        conns = {}
        for log_ns, topic, msgtype, d in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], log_ns, ts.serialize_cdr(ros_message(ts, msgtype, d), msgtype))
    return path


def write_rig(folder: str | Path, episodes: int = 6, seconds: float = 15.0,
              lags_ms: dict[str, float] | None = None) -> Path:
    """`episodes` per-episode bags under `folder` (episode_0000, ...)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(episodes):
        write_episode_bag(folder / f"episode_{i:04d}", i, seconds, lags_ms)
    return folder
