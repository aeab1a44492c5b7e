"""Builders for the validation tests: clean episodes and raw streams, and defect injectors.

A clean episode is what a good teleop demo looks like to the checks: smooth delta
actions inside [-1, 1], a state that integrates them (eef xyz, axis-angle, two finger
qpos), a gripper that closes one frame after the command, images that change every
frame. Each defect helper breaks exactly one thing at known frames.
(The test_validate_* modules import it; it holds no tests.)
"""
from __future__ import annotations

import numpy as np

from wp_data.core.episode import AlignedEpisode, RawStream

FPS = 20.0
STEP = 0.01          # state moves STEP * action per frame


ACTION_NAMES = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]   # LIBERO's


def clean_episode(seed: int, T: int = 60, size: int = 32, task: str = "lift the cube",
                  close_at: int | None = None) -> AlignedEpisode:
    rng = np.random.default_rng(seed)
    t = np.arange(T)
    phase = rng.uniform(0, 2 * np.pi)
    act = np.zeros((T, 7), np.float32)
    for d in range(3):                 # three phase-shifted sines: some arm dim always moves
        act[:, d] = 0.5 * np.sin(0.2 * t + phase + d * 2.1)
    for d in range(3, 6):
        act[:, d] = 0.1 * np.sin(0.15 * t + phase + d)
    h = T // 2 if close_at is None else close_at
    act[:, 6] = np.where(t >= h, 1.0, -1.0)
    state = np.zeros((T, 8), np.float32)
    start = np.array([0.1, 0.0, 0.8, 3.0, 0.1, 0.0]) + rng.normal(0, 0.002, 6)
    state[0, :6] = start
    state[1:, :6] = start + STEP * np.cumsum(act[:-1, :6], axis=0)
    closedness = np.clip((t - h) / 3.0, 0, 1)          # fingers close over 3 frames after h
    state[:, 6], state[:, 7] = 0.04 * (1 - closedness), -0.04 * (1 - closedness)
    features = {"observation.state": state, "action": act}
    for cam in ("agentview", "wrist"):
        features[f"observation.images.{cam}"] = rng.integers(30, 220, (T, size, size, 3), dtype=np.uint8)
    # the names say which dims are rotations (ROTATION_WRAP) and the declared width (ACTION_DIM_MISMATCH)
    return AlignedEpisode(fps=FPS, features=features, task=task, source="test",
                          source_episode=str(seed), names={"action": list(ACTION_NAMES)})


def set_gripper_state(ep: AlignedEpisode, closedness: np.ndarray) -> None:
    s = ep.features["observation.state"]
    s[:, 6], s[:, 7] = 0.04 * (1 - closedness), -0.04 * (1 - closedness)


def reintegrate(ep: AlignedEpisode) -> None:
    """After editing actions: make the state follow them again."""
    a, s = ep.features["action"], ep.features["observation.state"]
    s[1:, :6] = s[0, :6] + STEP * np.cumsum(a[:-1, :6], axis=0)


def camera(name: str, n: int = 60, hz: float = 20.0, offset_ms: float = 0.0, seed: int = 0,
           size: int = 16, t0_ns: int = 1_700_000_000 * 10**9) -> RawStream:
    rng = np.random.default_rng(seed)
    ts = t0_ns + (np.arange(n) * 1e9 / hz + offset_ms * 1e6).astype(np.int64)
    images = [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(n)]
    return RawStream(name=name, kind="image", timestamps=ts, values=images, clock="header",
                     log_times=ts + 2_000_000, msgtype="sensor_msgs/msg/Image")


def vector(name: str, n: int = 300, hz: float = 100.0, t0_ns: int = 1_700_000_000 * 10**9) -> RawStream:
    ts = t0_ns + (np.arange(n) * 1e9 / hz).astype(np.int64)
    values = np.sin(np.arange(n)[:, None] * 0.05 + np.arange(7))
    return RawStream(name=name, kind="vector", timestamps=ts, values=values, clock="header",
                     log_times=ts + 1_000_000, msgtype="sensor_msgs/msg/JointState")


def keyed(report_or_findings) -> set[tuple]:
    """(check, episode) of every warning/error finding."""
    found = getattr(report_or_findings, "findings", report_or_findings)
    return {(f.check, f.episode) for f in found if f.severity != "info"}
