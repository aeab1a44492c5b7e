"""`wp-data precompute`: run a frozen WAM over a LeRobot dataset into a prior cache.

Each episode's videos are decoded once, front to back, and fed to the WAM through the WAM
input transform (`wp_data.wam.transform`, recorded in the manifest), whole: the WAM splits
it into batches of `batch_size` that never cross an episode (so every engine, and a
resumed run, feed the model the very same batches and get the same bytes). Rows stream
into fixed-size shards in global order; each shard appears by an atomic rename, the index
and manifest last. A plan file pins what is being built: a rerun after kill -9 keeps the
intact leading shards and recomputes from the episode that straddles the first missing
one. The output follows `wp_data.core.outputs`: one writer at a time (a lock), never over an
input or a folder precompute did not write unless --overwrite, non-finite priors stop it.
"""
from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from wp_data.cache.episode_worker import (EpisodeWorker, PrecomputeOptions, dataset_transform, dataset_views,
                                          episode_priors)
from wp_data.cache.prior_cache import (MANIFEST, SHARD_DIR, CacheWriter, Preprocessing, WamIdentity,
                                       complete_shards, dataset_identity, read_manifest, row_dtype)
from wp_data.core.errors import UserError
from wp_data.core.executor import Executor, PerWorker
from wp_data.lerobot.open import open_dataset
from wp_data.lerobot.reader import DatasetReader
from wp_data.core.outputs import (MARKER, check_writable, claim_output, mark_output, read_marker, remove_output,
                             require_finite, write_text)
from wp_data.wam.interface import Wam, WamOutput, WamSpec
from wp_data.wam.open import is_server
from wp_data.wam.transform import WamInputTransform

__all__ = ["PrecomputeOptions", "precompute", "parse_views"]

log = logging.getLogger(__name__)
PLAN = ".precompute_plan.json"
COMMAND = "precompute"


# ----------------------------------------------------------------------------- the stage

def plan_index(reader: DatasetReader, episodes: list[int]) -> np.ndarray:
    index, start = [], 0
    for ep in episodes:
        n = reader.length(ep)
        index.append((ep, start, n))
        start += n
    return np.asarray(index, np.int64).reshape(-1, 3)


def wam_identity(spec: WamSpec, transform: WamInputTransform) -> WamIdentity:
    """The manifest's record of the WAM and of the input transform that fed it."""
    prep = transform.record()
    prep["flip"] = bool(spec.preprocessing.get("flip", False)) != transform.flip   # rotated before the model, all told
    return WamIdentity(name=spec.name, weights_sha256=spec.weights_sha256, horizon=spec.horizon,
                       action_dim=spec.action_dim, views=spec.views, latent_shape=spec.latent_shape,
                       preprocessing=Preprocessing(**prep), trajectory_normalisation=spec.trajectory_normalisation)


def finite_priors(out: WamOutput, where: str) -> None:
    """Non-finite priors (from the WAM, or past float16's range) never reach a cache: name the frame."""
    for key in ("latents", "trajectory", "value"):
        arr = getattr(out, key)
        bad = ~np.isfinite(arr.reshape(len(arr), -1)).all(axis=1)
        if bad.any():
            frame = int(np.flatnonzero(bad)[0])
            require_finite(arr[frame], f"{where} frame {frame}: WAM {key} (as stored, {arr.dtype})")


def _start(out: Path, plan: dict, total: int, dtype: np.dtype, shard_rows: int) -> int:
    """Rows already safely on disk from an interrupted run of the same plan (0 for a new one)."""
    plan_file = out / PLAN
    for tmp in (*out.glob(".*.tmp"), *(out / SHARD_DIR).glob(".*.tmp")):
        tmp.unlink()   # half-written files of a killed run
    if plan_file.exists():
        if json.loads(plan_file.read_text()) == plan:
            return complete_shards(out, shard_rows, total, dtype) * shard_rows
        log.warning("%s: an interrupted precompute of a different plan; starting over", out)
    elif out.exists() and any(p.name != MARKER for p in out.iterdir()):   # a bare marker: killed before the plan
        raise UserError(f"{out}: exists and is not a prior cache in progress; choose another --out or remove it")
    for stale in (out / SHARD_DIR).glob("*") if (out / SHARD_DIR).exists() else []:
        stale.unlink()
    out.mkdir(parents=True, exist_ok=True)
    mark_output(out, COMMAND)
    write_text(plan_file, json.dumps(plan, indent=2))   # atomic: a kill leaves no half plan
    return 0


def precompute(dataset: str | Path, wam_source: str, out: str | Path, opts: PrecomputeOptions | None = None,
               wam: Wam | None = None, overwrite: bool = False, executor: Executor = Executor()) -> dict:
    """Build the prior cache of `dataset` with the WAM at `wam_source` (dir or ws:// URL); returns the manifest.

    `executor`: the local engine runs one WAM here, with `workers` threads decoding ahead;
    Ray runs a WAM per worker. `wam`: an open WAM to use instead of opening `wam_source`
    (local engine). A second run
    into the same `out` refuses at once, naming the holder; an `out` holding anything but
    this run's own cache (in progress or finished) is refused unless `overwrite`.
    """
    opts = opts or PrecomputeOptions()
    dataset, out = str(dataset), Path(out)
    # verified (swapped cameras, NaN rows, lying shapes refused); an unknown episode is a clear error
    reader = open_dataset(dataset, episodes=sorted(opts.episodes) if opts.episodes else None)
    episodes = sorted(opts.episodes) if opts.episodes else reader.episodes
    inputs = [dataset] + ([wam_source] if wam_source and not is_server(wam_source) else [])
    # a prior cache (in progress or finished): the identity check decides; another command's
    # output with a manifest.json (training shards) is not one, and check_output names it
    ours = ((out / PLAN).exists() or (out / MANIFEST).exists()) and \
        (read_marker(out) or {}).get("command", COMMAND) == COMMAND
    with claim_output(out, COMMAND, inputs, overwrite, recognised=ours) as out:
        if wam is not None:
            return _build(reader, wam_source, out, episodes, opts, wam, overwrite, executor)
        with opts.open_wam(wam_source) as opened:
            _require_views(reader, opened.spec, opts.views, wam_source)
            return _build(reader, wam_source, out, episodes, opts, opened, overwrite, executor)


def _require_views(reader: DatasetReader, spec: WamSpec, given: dict[str, str], wam_source: str) -> None:
    """The dataset has a camera for each of the WAM's views (a server's views come from its
    metadata, a WAM directory's from its config): else one line naming both lists."""
    try:
        dataset_views(reader, spec, given)
    except UserError as e:
        trained = ", ".join(f"{v}={k}" for v, k in spec.view_keys.items()) or ", ".join(spec.views)
        raise UserError(f"{e}; the WAM at {wam_source} takes views [{trained}]") from None


def _build(reader: DatasetReader, wam_source: str, out: Path, episodes: list[int], opts: PrecomputeOptions,
           wam: Wam, overwrite: bool, executor: Executor) -> dict:
    dataset = str(reader.root)
    spec = wam.spec
    identity = wam_identity(spec, dataset_transform(reader, spec, opts))
    ds_identity = dataset_identity(dataset)
    index = plan_index(reader, episodes)
    total = int(index[:, 2].sum())
    if (out / MANIFEST).exists():
        done = read_manifest(out)
        same = (done["dataset"]["fingerprint"] == ds_identity.fingerprint and done["rows"] == total
                and done["wam"] == identity.model_dump(mode="json") and done["index"]["episodes"] == len(episodes))
        if same:
            log.info("%s: already complete", out)
            return done
        if not overwrite:
            raise UserError(f"{out}: holds a finished cache of another dataset/WAM/episode set; choose another "
                            "--out (or pass --overwrite to replace it)")
    if overwrite and not (out / PLAN).exists():
        remove_output(out)   # --overwrite: what is there goes (inputs were refused by claim_output)
    trajectory_shape = [spec.horizon, spec.action_dim]
    dtype = row_dtype(spec.latent_shape, trajectory_shape)
    check_writable(out.parent, total * dtype.itemsize)
    plan = {"dataset": ds_identity.fingerprint, "wam": identity.model_dump(mode="json"), "episodes": episodes,
            "batch_size": wam.batch_size, "shard_rows": opts.shard_rows, "row_dtype": str(dtype)}
    start_row = _start(out, plan, total, dtype, opts.shard_rows)
    writer = CacheWriter(out, spec.latent_shape, trajectory_shape, opts.shard_rows, start_row)
    todo = [(int(ep), int(s), int(n)) for ep, s, n in index if s + n > start_row]
    with tqdm(total=total, initial=start_row, desc=f"precompute {Path(dataset).name}", unit="frame",
              file=sys.stderr, dynamic_ncols=True) as bar:
        eps = [ep for ep, _, _ in todo]
        # here: one WAM, `workers` threads decoding ahead; elsewhere (Ray actors) each worker
        # opens its own WAM, with threads=1 as the workers already run side by side
        worker_opts = PrecomputeOptions(**{**opts.__dict__, "threads": opts.threads or 1})
        here = EpisodeWorker(dataset, wam_source, opts, wam=wam, reader=reader, decode_threads=executor.workers)
        results = executor.map(episode_priors, [(ep,) for ep in eps],
                               worker=PerWorker(EpisodeWorker, (dataset, wam_source, worker_opts), here=here))
        for (ep, first, n), (got_ep, priors) in zip(todo, results):
            assert got_ep == ep
            with np.errstate(over="ignore"):   # past float16's range becomes inf, which the gate names
                stored = WamOutput(priors.latents.astype(np.float16), priors.trajectory.astype(np.float16),
                                   priors.value.astype(np.float32))
            finite_priors(stored, f"{dataset} episode {ep}")
            skip = max(0, start_row - first)   # rows of this episode already in an intact shard
            writer.append(writer.rows(stored.latents, stored.trajectory, stored.value)[skip:])
            bar.update(n - skip)
    manifest = writer.finish(index, identity, ds_identity)
    (out / PLAN).unlink(missing_ok=True)
    return manifest


def parse_views(pairs: list[str] | None) -> dict[str, str]:
    views = {}
    for pair in pairs or []:
        view, sep, key = pair.partition("=")
        if not sep or not key:
            raise UserError(f"--view {pair!r}: expected VIEW=DATASET_KEY, e.g. primary=observation.images.image")
        views[view] = key
    return views
