"""Learnable synthetic demos for the trainer tests and the loader benchmark.

Each episode shows a red and a blue target on the agentview image; the instruction names
one, and the expert's delta action moves the end effector toward it (gain-limited), then
closes the gripper. The wrist view's colour encodes the distance. So the action chunk is a
deterministic function of image + instruction + state: a trained policy beats the mean.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from wp_data.core.episode import AlignedEpisode

TASKS = ["reach the red target", "reach the blue target"]


def make_episode(rng: np.random.Generator, size: int = 32, length: int = 30) -> AlignedEpisode:
    targets = rng.uniform(-0.8, 0.8, size=(2, 2))                    # red, blue in xy
    which = int(rng.integers(2))
    pos = np.r_[rng.uniform(-0.8, 0.8, size=2), 0.0]
    grip = 0.04
    states, actions, agent, wrist = [], [], [], []
    for _ in range(length):
        delta = targets[which] - pos[:2]
        a_xy = np.clip(3.0 * delta, -1, 1)
        close = float(np.linalg.norm(delta) < 0.15)
        action = np.r_[a_xy, 0.0, 0.0, 0.0, 0.0, 2 * close - 1].astype(np.float32)
        states.append(np.r_[pos, 0.0, 0.0, 0.0, grip, -grip].astype(np.float32))
        actions.append(action)
        agent.append(_agentview(targets, pos, size))
        wrist.append(np.full((size, size, 3), int(255 * min(1.0, np.linalg.norm(delta))), np.uint8))
        pos = pos + np.r_[0.08 * a_xy, 0.0]
        grip = 0.0 if close else 0.04
    return AlignedEpisode(
        fps=20.0, task=TASKS[which], source="synthetic",
        features={"observation.images.agentview": np.stack(agent),
                  "observation.images.wrist": np.stack(wrist),
                  "observation.state": np.stack(states), "action": np.stack(actions)})


def _agentview(targets: np.ndarray, pos: np.ndarray, size: int) -> np.ndarray:
    img = np.full((size, size, 3), 40, np.uint8)
    for (x, y), colour in zip(np.vstack([targets, pos[:2]]), [(255, 0, 0), (0, 0, 255), (0, 255, 0)]):
        u, v = (np.clip((np.array([x, y]) + 1) / 2 * (size - 1), 0, size - 1)).astype(int)
        r = max(1, size // 16)
        img[max(0, v - r):v + r + 1, max(0, u - r):u + r + 1] = colour
    return img


def write_demo_dataset(out: Path, episodes: int = 8, size: int = 32, length: int = 30,
                       seed: int = 0, use_videos: bool = True) -> Path:
    """A LeRobot v3.0 dataset of `episodes` synthetic demos, written by the project's writer."""
    rng = np.random.default_rng(seed)
    eps = [make_episode(rng, size, length) for _ in range(episodes)]
    try:
        from wp_data.lerobot.writer import write_dataset
    except ModuleNotFoundError:
        return _write_with_lerobot(eps, out, use_videos)
    return write_dataset(eps, out, use_videos=use_videos)


def _write_with_lerobot(eps: list[AlignedEpisode], out: Path, use_videos: bool) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    first = eps[0].features
    features = {}
    for key, arr in first.items():
        if arr.ndim == 4:
            features[key] = {"dtype": "video" if use_videos else "image", "shape": arr.shape[1:],
                             "names": ["height", "width", "channels"]}
        else:
            features[key] = {"dtype": "float32", "shape": (arr.shape[1],), "names": None}
    ds = LeRobotDataset.create("local/synthetic", fps=20, features=features, root=out,
                               use_videos=use_videos)
    for ep in eps:
        for t in range(ep.length):
            ds.add_frame({**{k: v[t] for k, v in ep.features.items()}, "task": ep.task})
        ds.save_episode()
    ds.finalize()
    return out


def write_oracle_cache(dataset: Path, out: Path, horizon: int = 16, latent_shape=(2, 4, 2, 2),
                       noise: float = 0.05, seed: int = 0) -> Path:
    """A prior cache through the cache writer, as a good WAM would answer: the trajectory is the
    true future action chunk (+ noise), the latent a fixed projection of the future position."""
    import pyarrow.parquet as pq
    from wp_data.cache.prior_cache import CacheWriter, WamIdentity, dataset_identity

    rng = np.random.default_rng(seed)
    tab = pq.read_table(sorted(Path(dataset).glob("data/*/*.parquet"))[0]).to_pydict()
    ep = np.asarray(tab["episode_index"])
    actions, states = np.asarray(tab["action"], np.float32), np.asarray(tab["observation.state"], np.float32)
    proj = rng.normal(size=(3, int(np.prod(latent_shape))))
    writer = CacheWriter(out, latent_shape, (horizon, 7), shard_rows=64)
    index, row = [], 0
    for e in np.unique(ep):
        rows = np.nonzero(ep == e)[0]
        idx = np.minimum(np.arange(len(rows))[:, None] + np.arange(horizon), len(rows) - 1)
        traj = np.clip(actions[rows][idx] + rng.normal(0, noise, (len(rows), horizon, 7)), -1, 1)
        future = states[rows][np.minimum(np.arange(len(rows)) + 8, len(rows) - 1), :3]
        lat = (future @ proj).reshape(len(rows), *latent_shape) + rng.normal(0, noise, (len(rows), *latent_shape))
        writer.append(writer.rows(lat.astype(np.float16), traj.astype(np.float16), np.zeros(len(rows), np.float32)))
        index.append([int(e), row, len(rows)])
        row += len(rows)
    wam = WamIdentity(name="oracle-test-wam", horizon=horizon, action_dim=7, views=["wrist", "primary"],
                      latent_shape=list(latent_shape))
    writer.finish(np.asarray(index), wam, dataset_identity(dataset))
    return out


def cached_demo(tmp_path_factory, name: str = "demo", episodes: int = 10, size: int = 32, length: int = 30,
                use_videos: bool = True, cache: bool = True) -> tuple[Path, Path | None]:
    """A dataset (+ oracle prior cache) built once per test session and shared by test modules."""
    base = tmp_path_factory.getbasetemp() / f"train-{name}"
    ds, pc = base / "dataset", base / "cache"
    if not (ds / "meta" / "info.json").exists():
        write_demo_dataset(ds, episodes=episodes, size=size, length=length, use_videos=use_videos)
    if cache and not (pc / "manifest.json").exists():
        write_oracle_cache(ds, pc)
    return ds, (pc if cache else None)
