"""Synthetic, learnable episodes for the WAM and cache tests.

A coloured blob moves on a plain table towards a target corner named by the instruction;
the action is the commanded velocity (clipped proportional control) and the gripper
closes near the target. So the future frame and the action chunk are predictable from
the current image plus the instruction, and a WAM can beat the trivial baselines.
"""
from __future__ import annotations

import numpy as np

from wp_data.core.episode import AlignedEpisode

TASKS = {
    "push the blob to the left corner": (0.15, 0.15),
    "push the blob to the right corner": (0.85, 0.15),
    "pull the blob to the bottom left": (0.15, 0.85),
    "pull the blob to the bottom right": (0.85, 0.85),
}


def render(pos: np.ndarray, size: int, colour: tuple[int, int, int], radius: float) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size] / (size - 1)
    d2 = (xx - pos[0]) ** 2 + (yy - pos[1]) ** 2
    img = np.full((size, size, 3), 40, np.uint8)
    img[d2 < radius ** 2] = colour
    return img


def blob_episode(seed: int, length: int = 40, size: int = 32) -> AlignedEpisode:
    rng = np.random.default_rng(seed)
    task = list(TASKS)[seed % len(TASKS)]
    target = np.array(TASKS[task])
    pos = rng.uniform(0.3, 0.7, 2)
    agent, wrist, state, action = [], [], [], []
    for _ in range(length):
        vel = np.clip(0.25 * (target - pos), -0.03, 0.03) + rng.normal(0, 0.002, 2)
        grip = 1.0 if np.linalg.norm(target - pos) < 0.1 else -1.0
        agent.append(render(pos, size, (220, 60, 60), 0.12))
        # the wrist camera rides with the blob: it sees the target marker move the other way
        wrist.append(render(0.5 + (target - pos) * 0.8, size, (60, 200, 90), 0.2))
        state.append(np.r_[pos, 0.0, 0.0, 0.0, 0.0, (0.04, 0.04) if grip < 0 else (0.0, 0.0)])
        action.append(np.r_[vel, 0.0, 0.0, 0.0, 0.0, grip])
        pos = np.clip(pos + vel, 0.0, 1.0)
    return AlignedEpisode(
        fps=20.0, task=task, source=f"blob{seed}", source_episode=str(seed),
        features={"observation.images.agentview": np.stack(agent),
                  "observation.images.wrist": np.stack(wrist),
                  "observation.state": np.asarray(state, np.float32),
                  "action": np.asarray(action, np.float32)})


def blob_dataset(out, episodes: int = 6, length: int = 40, size: int = 32, seed: int = 0,
                 use_videos: bool = True):
    from wp_data.lerobot.writer import write_dataset
    return write_dataset((blob_episode(seed + i, length, size) for i in range(episodes)), out,
                         use_videos=use_videos)


_SHARED: dict = {}


def shared_blob_dataset(tmp_path_factory, episodes: int = 6, length: int = 40, size: int = 32):
    """One dataset per test session and shape (writing one takes a few seconds)."""
    key = (episodes, length, size)
    if key not in _SHARED:
        _SHARED[key] = blob_dataset(tmp_path_factory.mktemp("blob") / "dataset", episodes, length, size)
    return _SHARED[key]


def untrained_wam_dir(out, image_size: int = 32, seed: int = 0):
    """A randomly initialised tiny WAM on disk: enough for cache mechanics (shapes, bytes)."""
    import torch
    from wp_data.wam.tiny import TinyWam, TinyWamConfig, TinyWamNet

    torch.manual_seed(seed)
    cfg = TinyWamConfig(image_size=image_size, action_dim=7, proprio_dim=8, trajectory_normalisation={
        "kind": "minmax", "min": [-0.03] * 6 + [-1.0], "max": [0.03] * 6 + [1.0], "unscaled": [6]})
    TinyWam(TinyWamNet(cfg)).save(out)
    return out
