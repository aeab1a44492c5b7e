"""Test inputs made with the real writers: h5py in the LIBERO layout, LeRobot v2.1 folders
(pyarrow parquet + PyAV mp4, in the layout of huggingface/lerobot v2.1,
`lerobot/common/datasets/lerobot_dataset.py`), v3.0 through lerobot itself."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from support.scheduling import kept_scheduling

INSTRUCTIONS = ["put the bowl on the plate", "open the top drawer"]


def synthetic_demo(T: int, rng: np.random.Generator, size: int = 32, noop_steps: int = 0):
    """A learnable toy demo: a blob moves by the action; state integrates the action.

    `noop_steps` zero-action steps (gripper unchanged) are inserted at the start, like the
    idle frames LIBERO's no_noops regeneration drops.
    """
    action = np.zeros((T, 7), np.float32)
    action[:, :3] = rng.uniform(-0.5, 0.5, 3) + 0.05 * rng.normal(size=(T, 3))
    action[:, 3:6] = 0.02 * rng.normal(size=(T, 3))
    action[:, 6] = np.where(np.arange(T) < T // 2, -1.0, 1.0)
    action[:noop_steps, :6] = 0.0
    pos = np.cumsum(action[:, :3] * 0.01, axis=0)
    ee = np.concatenate([pos, np.cumsum(action[:, 3:6] * 0.01, axis=0)], axis=1).astype(np.float32)
    grip = np.stack([0.04 - 0.03 * (action[:, 6] > 0), -(0.04 - 0.03 * (action[:, 6] > 0))], 1).astype(np.float32)
    yy, xx = np.mgrid[:size, :size]
    imgs = np.zeros((T, size, size, 3), np.uint8)
    for t in range(T):
        cy, cx = (size / 2 + pos[t, :2] * size * 2) % size
        imgs[t, ((yy - cy) ** 2 + (xx - cx) ** 2) < (size / 6) ** 2] = (220, 60, 40)
        imgs[t, : size // 8] = (40, 40, 200)  # a marker at the TOP of the upright image
    wrist = np.ascontiguousarray(imgs[:, :, ::-1])
    return {"actions": action, "ee_states": ee, "gripper_states": grip, "agentview": imgs, "wrist": wrist}


def write_libero_hdf5(path: Path, n_demos: int = 3, T: int = 24, seed: int = 0, size: int = 32,
                      instruction: str | None = INSTRUCTIONS[0], noop_steps: int = 0,
                      image_convention: str = "opengl") -> list[dict]:
    """A LIBERO demo file (scripts/create_dataset.py layout); images stored upside down for
    "opengl" like robosuite renders them. Returns the upright ground truth per demo."""
    import h5py
    rng = np.random.default_rng(seed)
    truth = []
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_name"] = "Libero_Kitchen_Tabletop_Manipulation"
        if instruction is not None:
            data.attrs["problem_info"] = json.dumps({"language_instruction": instruction,
                                                     "problem_name": "libero_kitchen_tabletop_manipulation",
                                                     "domain_name": "robosuite"})
        data.attrs["macros_image_convention"] = image_convention
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "x"})
        data.attrs["num_demos"] = n_demos
        total = 0
        for i in range(n_demos):
            d = synthetic_demo(T + i, rng, size, noop_steps)
            g = data.create_group(f"demo_{i}")
            flip = (lambda a: a[:, ::-1, ::-1]) if image_convention == "opengl" else (lambda a: a)
            g.create_dataset("actions", data=d["actions"].astype(np.float64))
            g.create_dataset("states", data=rng.normal(size=(len(d["actions"]), 45)))
            g.create_dataset("robot_states", data=rng.normal(size=(len(d["actions"]), 9)))
            rewards = np.zeros(len(d["actions"]), np.uint8); rewards[-1] = 1
            g.create_dataset("rewards", data=rewards)
            g.create_dataset("dones", data=rewards)
            obs = g.create_group("obs")
            obs.create_dataset("agentview_rgb", data=flip(d["agentview"]))
            obs.create_dataset("eye_in_hand_rgb", data=flip(d["wrist"]))
            obs.create_dataset("ee_states", data=d["ee_states"].astype(np.float64))
            obs.create_dataset("gripper_states", data=d["gripper_states"].astype(np.float64))
            obs.create_dataset("joint_states", data=rng.normal(size=(len(d["actions"]), 7)))
            g.attrs["num_samples"] = len(d["actions"])
            total += len(d["actions"])
            truth.append(d)
        data.attrs["total"] = total
    return truth


def _encode_mp4(path: Path, frames: np.ndarray, fps: int, codec: str = "libsvtav1") -> None:
    import av
    path.parent.mkdir(parents=True, exist_ok=True)
    with kept_scheduling(), av.open(str(path), "w") as c:   # SVT-AV1 as root: see scheduling.py
        s = c.add_stream(codec, rate=fps)
        s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        if codec == "libsvtav1":
            s.options = {"g": "2", "crf": "30", "preset": "12"}
        for img in frames:
            for pkt in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)


def write_lerobot_v21(root: Path, n_episodes: int = 3, T: int = 20, fps: int = 20, seed: int = 0,
                      size: int = 32, version: str = "v2.1") -> list[dict]:
    """A LeRobot v2.1 (or v2.0) folder in the IPEC LIBERO layout: jsonl metadata, per-episode
    parquet and mp4. Returns the per-episode ground truth."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    rng = np.random.default_rng(seed)
    vk = ["observation.images.image", "observation.images.wrist_image"]
    episodes, truth, index = [], [], 0
    for e in range(n_episodes):
        d = synthetic_demo(T + e, rng, size)
        n = len(d["actions"])
        state = np.concatenate([d["ee_states"], d["gripper_states"]], 1)
        table = pa.table({
            "observation.state": pa.array(list(state), type=pa.list_(pa.float32(), 8)),
            "action": pa.array(list(d["actions"]), type=pa.list_(pa.float32(), 7)),
            "timestamp": pa.array(np.arange(n, dtype=np.float32) / fps),
            "frame_index": pa.array(np.arange(n)), "episode_index": pa.array(np.full(n, e)),
            "index": pa.array(np.arange(index, index + n)), "task_index": pa.array(np.full(n, e % 2)),
        })
        p = root / f"data/chunk-000/episode_{e:06d}.parquet"
        p.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, p)
        _encode_mp4(root / f"videos/chunk-000/{vk[0]}/episode_{e:06d}.mp4", d["agentview"], fps)
        _encode_mp4(root / f"videos/chunk-000/{vk[1]}/episode_{e:06d}.mp4", d["wrist"], fps)
        episodes.append({"episode_index": e, "tasks": [INSTRUCTIONS[e % 2]], "length": n})
        truth.append(dict(d, state=state, task=INSTRUCTIONS[e % 2]))
        index += n
    video_info = {"video.fps": fps, "video.codec": "av1", "video.pix_fmt": "yuv420p", "has_audio": False}
    features = {k: {"dtype": "video", "shape": [size, size, 3], "names": ["height", "width", "channel"],
                    "info": video_info} for k in vk}
    features.update({
        "observation.state": {"dtype": "float32", "shape": [8], "names": {"motors": [f"s{i}" for i in range(8)]}},
        "action": {"dtype": "float32", "shape": [7], "names": {"motors": [f"a{i}" for i in range(7)]}},
        **{k: {"dtype": "int64" if k != "timestamp" else "float32", "shape": [1], "names": None}
           for k in ("timestamp", "frame_index", "episode_index", "index", "task_index")}})
    info = {"codebase_version": version, "robot_type": "panda", "total_episodes": n_episodes,
            "total_frames": index, "total_tasks": 2, "total_videos": 2 * n_episodes, "total_chunks": 1,
            "chunks_size": 1000, "fps": fps, "splits": {"train": f"0:{n_episodes}"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "features": features}
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "meta/info.json").write_text(json.dumps(info, indent=2))
    (root / "meta/episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
    (root / "meta/tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                                   for i, t in enumerate(INSTRUCTIONS)))
    if version == "v2.1":
        (root / "meta/episodes_stats.jsonl").write_text("".join(
            json.dumps({"episode_index": e["episode_index"], "stats": {}}) + "\n" for e in episodes))
    return truth


def write_lerobot_v30(root: Path, n_episodes: int = 3, T: int = 20, fps: int = 20, seed: int = 0,
                      size: int = 32) -> list[dict]:
    """A LeRobot v3.0 dataset written by lerobot itself (the plain add_frame loop)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    rng = np.random.default_rng(seed)
    features = {"observation.images.image": {"dtype": "video", "shape": (size, size, 3),
                                             "names": ["height", "width", "channels"]},
                "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
                "action": {"dtype": "float32", "shape": (7,), "names": None}}
    ds = LeRobotDataset.create("test/v30", fps=fps, features=features, root=root, use_videos=True)
    truth = []
    with kept_scheduling():   # lerobot encodes AV1 on this thread here (see scheduling.py)
        for e in range(n_episodes):
            d = synthetic_demo(T + e, rng, size)
            state = np.concatenate([d["ee_states"], d["gripper_states"]], 1)
            for t in range(len(state)):
                ds.add_frame({"observation.images.image": d["agentview"][t], "observation.state": state[t],
                              "action": d["actions"][t], "task": INSTRUCTIONS[e % 2]})
            ds.save_episode(parallel_encoding=False)   # no process pool: forked beside a test's threads (Ray) it can hang
            truth.append(dict(d, state=state, task=INSTRUCTIONS[e % 2]))
        ds.finalize()
    return truth
