"""LeRobot datasets as a user's recorder writes them: lerobot's own `LeRobotDataset.create`,
`add_frame`, `save_episode`, `finalize` (v3.0), and Rig A on top, an SO-100 arm recorded by
lerobot-record, with its truth."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from support.scheduling import kept_scheduling

SO100_JOINTS = ["shoulder_pan.pos", "shoulder_lift.pos", "elbow_flex.pos", "wrist_flex.pos", "wrist_roll.pos"]
SO100_NAMES = SO100_JOINTS + ["gripper.pos"]
SO100_TASK = "pick up the cube and place it in the box"


def write_lerobot_dataset(root: Path, fps: int, episodes: list[dict], state_names: list[str],
                          action_names: list[str], robot_type: str | None, cameras: list[str]) -> Path:
    """A v3.0 dataset written by lerobot itself. Each episode: "state" [T, D], "action" [T, D],
    "images" {camera: [T, H, W, 3] uint8}, "task" str."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    first = episodes[0]
    features = {"observation.state": {"dtype": "float32", "shape": (len(state_names),), "names": list(state_names)},
                "action": {"dtype": "float32", "shape": (len(action_names),), "names": list(action_names)}}
    for cam in cameras:
        features[f"observation.images.{cam}"] = {"dtype": "video", "shape": tuple(first["images"][cam].shape[1:]),
                                                 "names": ["height", "width", "channels"]}
    ds = LeRobotDataset.create("user/rig", fps=fps, features=features, root=root, robot_type=robot_type,
                               use_videos=True)
    with kept_scheduling():   # lerobot encodes AV1 on this thread (see scheduling.py)
        for ep in episodes:
            for t in range(len(ep["state"])):
                frame = {"observation.state": ep["state"][t].astype(np.float32),
                         "action": ep["action"][t].astype(np.float32), "task": ep["task"]}
                frame.update({f"observation.images.{cam}": ep["images"][cam][t] for cam in cameras})
                ds.add_frame(frame)
            ds.save_episode(parallel_encoding=False)   # no process pool: forked beside a test's threads (Ray) it can hang
        ds.finalize()
    return Path(root)


def _views(state: np.ndarray, size: tuple[int, int], rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Two views of the arm over a textured table: a bar that follows the shoulder pan
    (laptop), a block that follows the elbow and brightens as the gripper closes (phone)."""
    T, (h, w) = len(state), size
    table = rng.integers(30, 110, (h, w, 3), dtype=np.uint8)
    laptop, phone = np.repeat(table[None], T, 0), np.repeat(table[None, ::-1], T, 0)
    for t in range(T):
        x = int(np.clip((state[t, 0] + 45) / 90 * (w - 6), 0, w - 6))
        laptop[t, :, x:x + 6] = (230, 200, 60)
        y = int(np.clip((state[t, 2] + 40) / 80 * (h - 12), 0, h - 12))
        phone[t, y:y + 12, w // 3: 2 * w // 3] = (int(120 + state[t, 5]), 60, 200)
    return {"laptop": laptop, "phone": phone}


def so100_episode(T: int, rng: np.random.Generator, inverted_gripper: bool = False,
                  size: tuple[int, int] = (48, 64)) -> dict:
    """One pick: joints (degrees) move smoothly; the gripper command closes at 40% of the
    episode and opens at 75%, the gripper follows it 3 frames later (0 open .. 100 closed,
    as lerobot's SO-100 calibration maps it); action = the next frame's joint targets."""
    t = np.arange(T) / T
    phase = rng.uniform(0, 2 * np.pi, 5)
    amp = np.array([35.0, 25.0, 30.0, 20.0, 60.0])      # wrist_roll swings widest (-60..60 degrees)
    joints = amp * np.sin(2 * np.pi * t[:, None] + phase) + rng.normal(0, 0.05, (T, 5))
    closed = (t >= 0.4) & (t < 0.75)
    command = np.where(closed, 70.0, 5.0)                # the leader's gripper: open 5, grasp 70
    lagged = np.concatenate([np.full(3, command[0]), command[:-3]])
    grip = np.convolve(np.pad(lagged, (1, 1), mode="edge"), np.ones(3) / 3, mode="valid")
    if inverted_gripper:                                 # the follower's gripper calibrated the other way
        grip = 75.0 - grip
    state = np.concatenate([joints, grip[:, None]], 1)
    action = np.concatenate([np.vstack([joints[1:], joints[-1:]]), command[:, None]], 1)
    return {"state": state, "action": action, "images": _views(state, size, rng), "task": SO100_TASK}


def write_so100(root: Path, n_episodes: int = 3, T: int = 45, seed: int = 0, inverted_gripper: bool = False,
                robot_type: str = "so100_follower") -> dict:
    """Rig A: an SO-100 arm recorded by lerobot-record (v3.0, 30 fps, cameras laptop and phone,
    6-D state and action named as lerobot names them). Returns the truth."""
    rng = np.random.default_rng(seed)
    episodes = [so100_episode(T + 3 * e, rng, inverted_gripper) for e in range(n_episodes)]
    write_lerobot_dataset(root, 30, episodes, SO100_NAMES, SO100_NAMES, robot_type, ["laptop", "phone"])
    return {"gripper_index": 5, "gripper_name": "gripper.pos", "gripper_open": 0.0, "gripper_closed": 100.0,
            "joint_units": "degrees", "gripper_units": "0..100", "cameras": ["laptop", "phone"], "fps": 30,
            "robot_type": robot_type, "episodes": n_episodes, "frames": sum(len(e["state"]) for e in episodes),
            "inverted_gripper": inverted_gripper}
