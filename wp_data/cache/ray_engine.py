"""`precompute --engine ray`: the same per-episode stage as a Ray Data job.

Episodes become rows of a Ray dataset; `map_batches` hands them, one episode per call, to
an actor pool of `EpisodeWorker`s (one GPU per actor when the cluster has GPUs). Ray does
not keep output order, so every output row carries (episode, frame) and the driver puts
episodes back in order before they reach the shard writer: the cache is byte-identical
to the local engine's. Ray is joined or started by `wp_data.ray_engine.ray_session`.
"""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from wp_data.cache.episode_worker import EpisodeWorker, PrecomputeOptions
from wp_data.errors import UserError
from wp_data.ray_engine import ray_session
from wp_data.lerobot.reader import DatasetReader
from wp_data.wam.interface import WamOutput


class RayEpisodeActor:
    def __init__(self, dataset: str, wam_source: str, opts: PrecomputeOptions):
        self.worker = EpisodeWorker(dataset, wam_source, opts)

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        parts = [self.worker(int(ep)) for ep in batch["episode"]]
        n = [len(p.value) for _, p in parts]
        return {"episode": np.concatenate([np.full(k, ep, np.int64) for k, (ep, _) in zip(n, parts)]),
                "frame": np.concatenate([np.arange(k, dtype=np.int64) for k in n]),
                "latents": np.concatenate([p.latents for _, p in parts]).astype(np.float16),
                "trajectory": np.concatenate([p.trajectory for _, p in parts]).astype(np.float16),
                "value": np.concatenate([p.value for _, p in parts]).astype(np.float32)}


def run_ray(dataset: str, wam_source: str, episodes: list[int], opts: PrecomputeOptions
            ) -> Iterator[tuple[int, WamOutput]]:
    """Episodes in plan order, computed by Ray actors (each opens its own WAM from `wam_source`)."""
    with ray_session() as ray:
        yield from _run(ray, dataset, wam_source, episodes, opts)


def _run(ray, dataset: str, wam_source: str, episodes: list[int], opts: PrecomputeOptions
         ) -> Iterator[tuple[int, WamOutput]]:
    gpus = int(ray.cluster_resources().get("GPU", 0))
    size = max(1, min(opts.workers, len(episodes)))
    # threads=1 in actors: they already run side by side; torch's own pool would oversubscribe
    actor_opts = PrecomputeOptions(**{**opts.__dict__, "threads": opts.threads or 1})
    ds = ray.data.from_items([{"episode": ep} for ep in episodes], override_num_blocks=len(episodes))
    ds = ds.map_batches(RayEpisodeActor, fn_constructor_args=(dataset, wam_source, actor_opts),
                        batch_size=1, batch_format="numpy", num_gpus=1 if gpus else 0, num_cpus=1,
                        compute=ray.data.ActorPoolStrategy(size=min(size, gpus) if gpus else size))
    reader = DatasetReader(dataset)
    lengths = {ep: reader.length(ep) for ep in episodes}
    yield from _in_order(ds.iter_batches(batch_size=None, batch_format="numpy"), episodes, lengths)


def _in_order(batches, episodes: list[int], lengths: dict[int, int]) -> Iterator[tuple[int, WamOutput]]:
    """Regroup Ray's unordered output rows by episode and release episodes in plan order."""
    want = iter(episodes)
    nxt = next(want, None)
    frames: dict[int, list[dict]] = {}
    for b in batches:
        for ep in np.unique(b["episode"]):
            sel = b["episode"] == ep
            frames.setdefault(int(ep), []).append({k: v[sel] for k, v in b.items()})
        while nxt is not None and sum(len(p["frame"]) for p in frames.get(nxt, [])) == lengths[nxt]:
            parts = frames.pop(nxt)
            order = np.argsort(np.concatenate([p["frame"] for p in parts]), kind="stable")
            cat = {k: np.concatenate([p[k] for p in parts])[order] for k in ("latents", "trajectory", "value")}
            yield nxt, WamOutput(cat["latents"], cat["trajectory"], cat["value"])
            nxt = next(want, None)
    if nxt is not None:
        raise UserError(f"Ray job ended before episode {nxt} was computed")
