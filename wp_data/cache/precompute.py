"""`wp-data precompute`: run a frozen WAM over a LeRobot dataset into a prior cache.

Each episode's videos are decoded once, front to back; its frames go to the WAM in
batches of `batch_size` that never cross an episode (so every engine, and a resumed run,
feed the model the very same batches and get the same bytes). Rows stream into fixed-size
shards in global order; each shard appears by an atomic rename, the index and manifest
last. A plan file pins what is being built: a rerun after kill -9 keeps the intact
leading shards and recomputes from the episode that straddles the first missing one.
"""
from __future__ import annotations

import json
import logging
import os
import sys
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from wp_data.cache.prior_cache import (DEFAULT_SHARD_ROWS, MANIFEST, SHARD_DIR, CacheWriter, Preprocessing,
                                       WamIdentity, complete_shards, dataset_identity, read_manifest, row_dtype)
from wp_data.errors import UserError
from wp_data.wam.episode_frames import EpisodeReader
from wp_data.wam.interface import WamBatch, WamOutput, WamSpec, check_output, open_wam

log = logging.getLogger(__name__)
PLAN = ".precompute_plan.json"


@dataclass
class PrecomputeOptions:
    batch_size: int = 32
    workers: int = 1
    engine: str = "local"                 # local | ray
    episodes: list[int] | None = None
    views: dict[str, str] = field(default_factory=dict)   # WAM view -> dataset image key
    state_key: str = "observation.state"
    image_orientation: str = "upright"    # how the dataset's frames are stored
    shard_rows: int = DEFAULT_SHARD_ROWS
    in_flight: int = 4
    retries: int = 3
    threads: int | None = 1               # torch threads for a local WAM (more oversubscribes a shared box)


# ----------------------------------------------------------------------------- one episode

def libero_proprio(state: np.ndarray) -> np.ndarray:
    """8-D sim state (eef xyz, eef axis-angle, gripper qpos 2) -> Cosmos's 9 floats for LIBERO
    (gripper qpos 2, eef pos 3, eef quaternion xyzw 4)."""
    aa = state[:, 3:6]
    angle = np.linalg.norm(aa, axis=1, keepdims=True)
    axis = np.divide(aa, angle, out=np.zeros_like(aa), where=angle > 1e-12)
    quat = np.concatenate([axis * np.sin(angle / 2), np.cos(angle / 2)], axis=1)
    return np.concatenate([state[:, 6:8], state[:, 0:3], quat], axis=1).astype(np.float32)


def needs_flip(spec: WamSpec, dataset_orientation: str) -> bool:
    return dataset_orientation != spec.preprocessing.get("image_orientation", "upright")


def episode_batch(reader: EpisodeReader, ep: int, spec: WamSpec, keys: dict[str, str], state_key: str) -> WamBatch:
    """Everything the WAM sees of one episode: all frames of every view, decoded once."""
    n = reader.length(ep)
    images = {view: reader.frames(ep, key) for view, key in keys.items()}
    proprio = None
    if spec.proprio_dim:
        state = reader.vectors(ep, state_key)
        if state.shape[1] == 8 and spec.proprio_dim == 9:
            state = libero_proprio(state)
        if state.shape[1] != spec.proprio_dim:
            raise UserError(f"{reader.root}: episode {ep}: {state_key} has {state.shape[1]} dims, WAM {spec.name} "
                            f"takes proprio of {spec.proprio_dim}")
        proprio = state
    return WamBatch(images, [reader.task(ep)] * n, proprio)


def load_episode(reader: EpisodeReader, ep: int, spec: WamSpec, keys: dict[str, str], opts: PrecomputeOptions,
                 flip: bool) -> WamBatch:
    batch = episode_batch(reader, ep, spec, keys, opts.state_key)
    if flip:
        batch.images = {k: np.ascontiguousarray(v[:, ::-1, ::-1]) for k, v in batch.images.items()}
    return batch


def infer_episode(wam, batch: WamBatch, batch_size: int, where: str) -> WamOutput:
    """The WAM's answer for every frame of one episode, in batches that stay inside it."""
    if hasattr(wam, "url"):   # a server: the client splits, pipelines and retries
        return wam.predict(batch, where=where)
    parts = [wam.predict(batch.slice(s, s + batch_size)) for s in range(0, len(batch), batch_size)]
    return check_output(wam.spec, WamOutput.concat(parts), len(batch), where)


# ----------------------------------------------------------------------------- engines

class EpisodeWorker:
    """Loads (decodes) and infers whole episodes: one reader and one WAM or server connection."""

    def __init__(self, dataset: str, wam_source: str, opts: PrecomputeOptions, wam=None):
        self.reader = EpisodeReader(dataset)
        if opts.threads:
            import torch
            torch.set_num_threads(opts.threads)
        self.wam = wam or open_wam(wam_source, batch_size=opts.batch_size, in_flight=opts.in_flight,
                                   retries=opts.retries)
        self.keys = self.reader.view_keys(opts.views, self.wam.spec.views)
        self.opts = opts
        self.flip = needs_flip(self.wam.spec, opts.image_orientation)

    def load(self, ep: int, reader: EpisodeReader | None = None) -> WamBatch:
        return load_episode(reader or self.reader, ep, self.wam.spec, self.keys, self.opts, self.flip)

    def infer(self, ep: int, batch: WamBatch) -> WamOutput:
        return infer_episode(self.wam, batch, self.opts.batch_size, f"{self.reader.root} episode {ep}")

    def __call__(self, ep: int) -> tuple[int, WamOutput]:
        return ep, self.infer(ep, self.load(ep))


def run_local(dataset: str, wam_source: str, episodes: list[int], opts: PrecomputeOptions,
              wam=None) -> Iterator[tuple[int, WamOutput]]:
    """Episodes in order. `workers` threads decode ahead (PyAV releases the GIL) while this
    thread feeds the WAM, one episode after another, so inference never waits on video."""
    worker = EpisodeWorker(dataset, wam_source, opts, wam=wam)
    local = threading.local()

    def load(ep: int) -> WamBatch:
        if not hasattr(local, "reader"):   # parquet/video readers are not shared between threads
            local.reader = EpisodeReader(dataset)
        return worker.load(ep, local.reader)

    ahead = max(1, opts.workers) + 1
    with ThreadPoolExecutor(max(1, opts.workers)) as pool:
        window = [pool.submit(load, ep) for ep in episodes[:ahead]]
        for i, ep in enumerate(episodes):
            batch = window.pop(0).result()
            if i + ahead < len(episodes):
                window.append(pool.submit(load, episodes[i + ahead]))
            yield ep, worker.infer(ep, batch)


# ----------------------------------------------------------------------------- the stage

def plan_index(reader: EpisodeReader, episodes: list[int]) -> np.ndarray:
    index, start = [], 0
    for ep in episodes:
        n = reader.length(ep)
        index.append((ep, start, n))
        start += n
    return np.asarray(index, np.int64).reshape(-1, 3)


def wam_identity(spec: WamSpec, flip: bool, orientation: str) -> WamIdentity:
    prep = dict(spec.preprocessing)
    prep["flip"] = bool(prep.get("flip", False)) != flip   # rotated before the model, all told
    prep["image_orientation"] = orientation
    return WamIdentity(name=spec.name, weights_sha256=spec.weights_sha256, horizon=spec.horizon,
                       action_dim=spec.action_dim, views=spec.views, latent_shape=spec.latent_shape,
                       preprocessing=Preprocessing(**{k: prep[k] for k in ("size", "crop", "flip", "image_orientation")
                                                      if k in prep}),
                       trajectory_normalisation=spec.trajectory_normalisation)


def _start(out: Path, plan: dict, total: int, dtype: np.dtype, shard_rows: int) -> int:
    """Rows already safely on disk from an interrupted run of the same plan (0 for a new one)."""
    plan_file = out / PLAN
    if plan_file.exists():
        if json.loads(plan_file.read_text()) == plan:
            return complete_shards(out, shard_rows, total, dtype) * shard_rows
        log.warning("%s: an interrupted precompute of a different plan; starting over", out)
    elif out.exists() and any(out.iterdir()):
        raise UserError(f"{out}: exists and is not a prior cache in progress; choose another --out or remove it")
    for stale in (out / SHARD_DIR).glob("*") if (out / SHARD_DIR).exists() else []:
        stale.unlink()
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / f".{PLAN}.tmp"
    tmp.write_text(json.dumps(plan, indent=2))
    os.replace(tmp, plan_file)
    return 0


def precompute(dataset: str | Path, wam_source: str, out: str | Path, opts: PrecomputeOptions | None = None,
               wam=None) -> dict:
    """Build the prior cache of `dataset` with the WAM at `wam_source` (dir or ws:// URL); returns the manifest."""
    opts = opts or PrecomputeOptions()
    dataset, out = str(dataset), Path(out)
    reader = EpisodeReader(dataset)
    episodes = sorted(opts.episodes) if opts.episodes else reader.episodes
    for ep in episodes:
        reader.meta(ep)   # unknown episode -> clear error before any work
    probe = wam or open_wam(wam_source, batch_size=opts.batch_size, in_flight=opts.in_flight, retries=opts.retries)
    spec = probe.spec
    reader.view_keys(opts.views, spec.views)
    flip = needs_flip(spec, opts.image_orientation)
    identity = wam_identity(spec, flip, opts.image_orientation)
    ds_identity = dataset_identity(dataset)
    index = plan_index(reader, episodes)
    total = int(index[:, 2].sum())
    if (out / MANIFEST).exists():
        done = read_manifest(out)
        if done["dataset"]["fingerprint"] == ds_identity.fingerprint and done["wam"] == identity.model_dump(mode="json") \
                and done["index"]["episodes"] == len(episodes) and done["rows"] == total:
            log.info("%s: already complete", out)
            if hasattr(probe, "close") and wam is None:
                probe.close()
            return done
        raise UserError(f"{out}: holds a finished cache of another dataset/WAM/episode set; choose another --out")
    trajectory_shape = [spec.horizon, spec.action_dim]
    dtype = row_dtype(spec.latent_shape, trajectory_shape)
    plan = {"dataset": ds_identity.fingerprint, "wam": identity.model_dump(mode="json"), "episodes": episodes,
            "batch_size": opts.batch_size if not hasattr(probe, "url") else probe.batch_size,
            "shard_rows": opts.shard_rows, "row_dtype": str(dtype)}
    start_row = _start(out, plan, total, dtype, opts.shard_rows)
    writer = CacheWriter(out, spec.latent_shape, trajectory_shape, opts.shard_rows, start_row)
    todo = [(int(ep), int(s), int(n)) for ep, s, n in index if s + n > start_row]
    if opts.engine == "ray" and hasattr(probe, "close") and wam is None:
        probe.close()   # Ray actors open their own connections
    engine = run_local if opts.engine == "local" else _ray_engine()
    with tqdm(total=total, initial=start_row, desc=f"precompute {Path(dataset).name}", unit="frame",
              file=sys.stderr, dynamic_ncols=True) as bar:
        results = engine(dataset, wam_source, [ep for ep, _, _ in todo], opts, wam=probe) if todo else []
        for (ep, first, n), (got_ep, priors) in zip(todo, results):
            assert got_ep == ep
            skip = max(0, start_row - first)   # rows of this episode already in an intact shard
            rows = writer.rows(priors.latents.astype(np.float16), priors.trajectory.astype(np.float16),
                               priors.value.astype(np.float32))
            writer.append(rows[skip:])
            bar.update(n - skip)
    if hasattr(probe, "close") and wam is None:
        probe.close()
    manifest = writer.finish(index, identity, ds_identity)
    (out / PLAN).unlink(missing_ok=True)
    return manifest


def _ray_engine():
    from wp_data.cache.ray_engine import run_ray
    return run_ray


def parse_views(pairs: list[str] | None) -> dict[str, str]:
    views = {}
    for pair in pairs or []:
        view, sep, key = pair.partition("=")
        if not sep or not key:
            raise UserError(f"--view {pair!r}: expected VIEW=DATASET_KEY, e.g. primary=observation.images.image")
        views[view] = key
    return views
