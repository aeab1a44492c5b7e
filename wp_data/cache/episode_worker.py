"""The per-episode work of `precompute`, the same wherever `wp_data.core.executor` runs it.

An `EpisodeWorker` holds one dataset reader and one WAM (embedded, or a server connection)
and turns an episode into its priors: decode every frame once, feed the WAM through the
WAM input transform, check the answer's shapes (the driver checks the values). It is the
executor's per-worker resource: a Ray actor opens its own; the driver's, holding the WAM
precompute opened, streams the episodes with decoding threads ahead of the WAM.
"""
from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from wp_data.cache.prior_cache import DEFAULT_SHARD_ROWS
from wp_data.core.errors import UserError, check_range
from wp_data.core.executor import prefetch
from wp_data.lerobot.open import open_dataset
from wp_data.lerobot.reader import DatasetReader
from wp_data.wam.interface import Wam, WamBatch, WamOutput, WamSpec, check_wam_output
from wp_data.wam.live import IMAGE_PREFIX
from wp_data.wam.open import open_wam
from wp_data.wam.transform import WamInputTransform, input_transform


@dataclass
class PrecomputeOptions:
    batch_size: int = 32
    episodes: list[int] | None = None
    views: dict[str, str] = field(default_factory=dict)   # WAM view -> dataset image key
    state_key: str = "observation.state"
    image_orientation: str = "upright"    # how the dataset's frames are stored
    shard_rows: int = DEFAULT_SHARD_ROWS
    in_flight: int = 4
    retries: int = 3
    threads: int | None = 1               # torch threads for a local WAM (more oversubscribes a shared box)

    def __post_init__(self) -> None:
        check_range("precompute batch size", self.batch_size, 1)
        check_range("precompute shard rows", self.shard_rows, 1)

    def open_wam(self, source: str) -> Wam:
        return open_wam(source, batch_size=self.batch_size, in_flight=self.in_flight, retries=self.retries)


def dataset_views(reader: DatasetReader, spec: WamSpec, given: dict[str, str] | None) -> dict[str, str]:
    """WAM view -> dataset image key: the keys the WAM recorded in `wam train`, reused. `given`
    (--view) maps views the WAM recorded nothing for (a server), or names the cameras of a
    dataset that lacks the recorded ones; a different mapping on a dataset that has them (a swap
    included) is refused, naming both."""
    given = dict(given or {})
    reader.view_keys(given, list(given))                 # each named key exists, or a clear error
    recorded = dict(spec.view_keys or {})
    images = reader.video_keys + reader.image_keys
    if recorded and set(recorded.values()) <= set(images):
        if {**recorded, **given} != recorded:
            raise UserError(f"{reader.root}: --view {_listed(given)} differs from the views WAM {spec.name} was "
                            f"trained with {_listed(recorded)}; leave --view out to reuse them")
        return reader.view_keys(recorded, spec.views)
    by_name = {v: IMAGE_PREFIX + v for v in spec.views if IMAGE_PREFIX + v in images}   # a camera named as the view
    return reader.view_keys({**by_name, **given}, spec.views)


def _listed(views: dict[str, str]) -> str:
    return "[" + ", ".join(f"{v}={k}" for v, k in views.items()) + "]"


def dataset_transform(reader: DatasetReader, spec: WamSpec, opts: PrecomputeOptions) -> WamInputTransform:
    """The WAM input transform from this dataset's frames and state to `spec`'s WAM."""
    keys = dataset_views(reader, spec, opts.views)
    state_dim = None
    if spec.proprio_dim:
        feature = reader.features.get(opts.state_key)
        if feature is None:
            raise UserError(f"{reader.root}: WAM {spec.name} takes proprio, the dataset has no {opts.state_key!r}")
        state_dim = int(np.prod(feature["shape"]))
    return input_transform(spec, keys, opts.image_orientation, state_dim, opts.state_key if state_dim else None)


class EpisodeWorker:
    """Loads (decodes) and infers whole episodes: one reader and one WAM or server connection."""

    def __init__(self, dataset: str, wam_source: str, opts: PrecomputeOptions, wam: Wam | None = None,
                 reader: DatasetReader | None = None, decode_threads: int = 1):
        self.dataset, self.decode_threads = dataset, decode_threads
        self.reader = reader or open_dataset(dataset, verify=False)   # precompute() verified it
        if opts.threads:
            import torch
            torch.set_num_threads(opts.threads)
        self._owned = wam is None
        self.wam = wam if wam is not None else opts.open_wam(wam_source)
        self.transform = dataset_transform(self.reader, self.wam.spec, opts)

    def load(self, ep: int, reader: DatasetReader | None = None) -> WamBatch:
        """Everything the WAM sees of one episode: all frames of every view, decoded once."""
        reader = reader or self.reader
        images = {key: reader.frames(ep, key) for key in self.transform.views.values()}
        state = reader.vectors(ep, self.transform.state_key) if self.transform.proprio else None
        return self.transform.apply(images, state, [reader.task(ep)] * reader.length(ep))

    def infer(self, ep: int, batch: WamBatch) -> WamOutput:
        where = f"{self.reader.root} episode {ep}"
        try:
            out = self.wam.predict(batch)
        except UserError as e:
            raise UserError(f"{where}: {e}") from None
        return check_wam_output(self.wam.spec, out, len(batch), where)

    def __call__(self, ep: int) -> tuple[int, WamOutput]:
        return ep, self.infer(ep, self.load(ep))

    def stream(self, items: list[tuple[int]]) -> Iterator[tuple[int, WamOutput]]:
        """Episodes in order. `decode_threads` threads decode ahead (PyAV releases the GIL)
        while this thread feeds the WAM, one episode after another, so inference never waits
        on video; at most threads + 1 decoded episodes wait (prefetch's window)."""
        local = threading.local()
        # this thread never decodes: the first decode thread takes this reader (opening one
        # reads all episode metadata, a real share of a small dataset's run); the others open theirs
        spare, lock = [self.reader], threading.Lock()

        def load(ep: int) -> WamBatch:
            mine = getattr(local, "reader", None)
            if mine is None:   # parquet/video readers are not shared between threads
                with lock:
                    mine = spare.pop() if spare else None
                mine = local.reader = mine or open_dataset(self.dataset, verify=False)   # precompute() verified it
            return self.load(ep, mine)

        episodes = [ep for ep, in items]
        threads = max(1, self.decode_threads)
        for ep, batch in zip(episodes, prefetch(load, episodes, ahead=threads + 1, threads=threads)):
            yield ep, self.infer(ep, batch)

    def close(self) -> None:
        if self._owned:
            self.wam.close()


def episode_priors(worker: EpisodeWorker, ep: int) -> tuple[int, WamOutput]:
    return worker(ep)
