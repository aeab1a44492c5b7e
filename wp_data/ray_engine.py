"""`--engine ray` for ingest, validate, shards build (and precompute): one way to reach Ray.

`ray_session` joins the cluster named by `RAY_ADDRESS`, or starts a local Ray on this
machine's cores, and leaves an already initialised Ray alone (tests start one per module).
`map_ordered` is the one mapping the stages share: the work items become rows of a Ray
dataset, Ray Data runs `fn(*item)` on them in parallel, and the driver gets the results back
in item order, so every stage merges them exactly as its local loop does: ingest merges
its staged segments, validate merges per-episode findings into one report, shards build
writes shards by row range. The outputs equal the local engine's (tests/test_ray_engines.py).

On a cluster, every node needs wp-data installed and the sources and the output's parent
folder at the same path (a shared file system): ingest workers write their segments next
to the output, as the local workers do.
"""
from __future__ import annotations

import logging
import os
import pickle
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from wp_data.errors import UserError
from wp_data.validate.evidence import Evidence


@contextmanager
def ray_session():
    try:
        import ray
    except ImportError:
        raise UserError("--engine ray needs Ray: install wp-data[ray]") from None
    started = not ray.is_initialized()
    if started:
        quiet = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
        if os.environ.get("RAY_ADDRESS"):   # an existing cluster brings its own resources
            ray.init(**quiet)
        else:
            ray.init(num_cpus=os.cpu_count() or 2, **quiet)
    # Ray Data logs a progress table every few seconds; the stages have their own bars
    logging.getLogger("ray.data").setLevel(logging.WARNING)
    ray.data.DataContext.get_current().enable_progress_bars = False
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def _run_row(row: dict, fn: Callable) -> dict:
    """One work item on a Ray worker. A UserError comes back as data: the driver raises it
    with its own message and exit code, not wrapped in Ray's task error."""
    try:
        out = ("ok", fn(*pickle.loads(row["item"])))
    except UserError as e:
        out = ("error", (str(e), e.exit_code))
    return {"i": row["i"], "out": pickle.dumps(out)}


def map_ordered(fn: Callable, items: Iterable[tuple]) -> Iterator:
    """`fn(*item)` for every item on Ray workers (one CPU each), yielded in item order."""
    rows = [{"i": i, "item": pickle.dumps(item)} for i, item in enumerate(items)]
    if not rows:
        return
    with ray_session() as ray:
        ds = ray.data.from_items(rows, override_num_blocks=len(rows))
        ds = ds.map(_run_row, fn_kwargs={"fn": fn}, num_cpus=1)
        done: dict[int, tuple] = {}
        nxt = 0
        for row in ds.iter_rows():   # Ray does not keep order: hold results until their turn
            done[int(row["i"])] = pickle.loads(row["out"])
            while nxt in done:
                status, value = done.pop(nxt)
                if status == "error":
                    raise UserError(value[0], exit_code=value[1])
                yield value
                nxt += 1


# validate: per-episode checks on workers, the dataset-wide ones on the driver, which gets
# each episode without its frames and the plots' evidence to merge in order

class _AllTraces(Evidence):
    """A worker's evidence keeps every gripper trace: the driver's merge applies the cap, in order."""

    def add_gripper(self, episode, fps, command, state, flagged):
        self.gripper.append((episode, fps, command.astype(np.float32), state.astype(np.float32), flagged))


def _without_frames(ep):
    """The dataset-wide checks read vectors, lengths and tasks: frames become [T, 0]."""
    from wp_data.model import AlignedEpisode
    kept = {k: (np.empty((len(v), 0), np.uint8) if k in ep.image_keys() else v) for k, v in ep.features.items()}
    return AlignedEpisode(ep.fps, kept, ep.task, ep.source, ep.source_episode, ep.names, ep.provenance)


def validate_episode(root: str, index: int, cfg, fingerprints: dict, episode_stats: dict):
    """One dataset episode: its findings, itself without frames, the evidence it added."""
    from wp_data.validate.dataset_reader import LeRobotReader
    from wp_data.validate.run import episode_findings
    reader = LeRobotReader(root)
    try:
        item, evidence = reader.episode(index), _AllTraces()
        found = episode_findings(item, reader, cfg, fingerprints, episode_stats, evidence)
    finally:
        reader.reader.close()
    item.episode = _without_frames(item.episode)
    return found, item, evidence


def validate_file(path, profile, cfg, many: bool):
    """One recording file: its findings, its episodes without frames, the evidence it added,
    its camera-latency fits (pooled by the driver)."""
    from wp_data.validate.camera_latency import CAMERA_LATENCY, LatencyCheck
    from wp_data.validate.run import recording_findings
    kept, evidence = [], _AllTraces()
    latency = LatencyCheck(cfg, evidence) if cfg.enabled(CAMERA_LATENCY) else None
    found = recording_findings(path, profile, cfg, evidence, many, lambda ep, label: kept.append(
        (_without_frames(ep), label)), latency)
    return found, kept, evidence, latency


# shards build: episode blocks on workers, shards written in row order by the driver

def shard_block(dataset: str, cache: str | None, ep: int, views: list[str], size: int, horizon: int,
                normalization):
    from wp_data.cache.prior_cache import PriorCache
    from wp_data.dataset_reader import DatasetReader
    from wp_data.shards.build import _episode_block
    reader = DatasetReader(Path(dataset))
    try:   # the driver has checked the cache's provenance and checksums
        pc = PriorCache.open(Path(cache)) if cache else None
        return _episode_block(reader, ep, views, size, horizon, normalization, pc)
    finally:
        reader.close()
