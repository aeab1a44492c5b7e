"""`wp-data shards build`: decode a dataset once into training shards.

Reads the LeRobot dataset through `wp_data.lerobot.reader` (episode by episode, frames
decoded front to back), resizes images to the training resolution, cuts the K x A action
chunk of every frame (padded past the episode end by repeating the last action, with a pad
mask), normalises actions and state with statistics it computes from every row (the
dataset's meta/stats.json is only compared with them, and the manifest says so), and joins the WAM
prior cache rows (latent + anticipated trajectory) by (episode_index, frame_index). Rows go
into fixed-size shards (`shard-00000/<array>.npy`), each file with its sha256;
`manifest.json` is written last and the folder is published by one rename under the output
rule of `wp_data.core.outputs`. A non-finite value from the dataset or the cache stops the build,
naming the episode and frame.
"""
from __future__ import annotations

import hashlib
import shutil
from contextlib import closing
from pathlib import Path

import numpy as np
from tqdm import tqdm

from wp_data.cache.prior_cache import PriorCache, dataset_fingerprint
from wp_data.lerobot.features import vector_dim, vector_names
from wp_data.lerobot.open import open_dataset
from wp_data.lerobot.reader import DatasetReader
from wp_data.core.errors import UserError, check_range
from wp_data.core.executor import Executor, PerWorker
from wp_data.core.outputs import claim_output, require_finite, sha256_file, staged_dir, write_text
from wp_data.shards.instructions import embed_instruction
from wp_data.shards.manifest import COMMAND, EpisodeRows, Shard, ShardManifest, save_array
from wp_data.shards.normalization import NormSpec, Normalization, VectorStats, stats_note

IMAGE_PREFIX = "observation.images."
STATE = "observation.state"


def resize_square_bilinear(img: np.ndarray, size: int) -> np.ndarray:
    """HxWx3 uint8 -> size x size x 3 (PIL bilinear); the runtime uses the same function."""
    if img.shape[0] == size and img.shape[1] == size:
        return np.ascontiguousarray(img)
    from PIL import Image
    return np.asarray(Image.fromarray(img).resize((size, size), Image.BILINEAR))


def action_chunks(actions: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """[T, A] -> chunks [T, K, A] and pad mask [T, K]; past the end, the last action repeats."""
    T = len(actions)
    idx = np.arange(T)[:, None] + np.arange(horizon)[None, :]
    return actions[np.minimum(idx, T - 1)], idx >= T


def _open_cache(cache: Path, dataset: Path) -> PriorCache:
    """Open the prior cache, refusing one whose provenance does not match this dataset."""
    pc = PriorCache.open(cache)
    pc.check_dataset(dataset)
    for f in [pc.manifest["index"], *pc.manifest["shards"]]:   # its rows are copied: no silent corruption
        if sha256_file(Path(cache) / f["file"]) != f["sha256"]:
            raise UserError(f"cache {cache}: {f['file']}: sha256 differs from manifest.json (corrupted; "
                            f"see wp-data cache verify)")
    return pc


def _finite(arr: np.ndarray, what: str, frames: np.ndarray) -> None:
    """Non-finite values stop the build, naming the frame (require_finite names the element)."""
    bad = ~np.isfinite(arr.reshape(len(arr), -1)).all(axis=1)
    if bad.any():
        require_finite(arr, f"{what}, frame {int(frames[np.argmax(bad)])}")


class _ShardWriter:
    """Buffers per-episode row blocks and writes full shards of `rows_per_shard` rows."""

    def __init__(self, folder: Path, rows_per_shard: int):
        self.folder, self.rows_per_shard = folder, rows_per_shard
        self.buffer: dict[str, list[np.ndarray]] = {}
        self.buffered = 0
        self.shards: list[Shard] = []

    def add(self, block: dict[str, np.ndarray]) -> None:
        for k, v in block.items():
            self.buffer.setdefault(k, []).append(v)
        self.buffered += len(next(iter(block.values())))
        while self.buffered >= self.rows_per_shard:
            self._flush(self.rows_per_shard)

    def close(self) -> list[Shard]:
        if self.buffered:
            self._flush(self.buffered)
        return self.shards

    def _flush(self, n: int) -> None:
        name = f"shard-{len(self.shards):05d}"
        (self.folder / name).mkdir()
        files = {}
        for k, parts in self.buffer.items():
            arr = np.concatenate(parts)
            files[k] = save_array(self.folder / name / f"{k}.npy", arr[:n])
            self.buffer[k] = [arr[n:]]
        self.buffered -= n
        self.shards.append(Shard(name=name, rows=n, files=files))


def _episode_block(reader: DatasetReader, ep: int, views: list[str], size: int, horizon: int,
                   normalization: Normalization, pc: PriorCache | None) -> dict[str, np.ndarray]:
    table = reader.table(ep)                  # rows match the metadata, or SourceError
    frames = table.column("frame_index").to_numpy().astype(np.int64)
    where = f"dataset {reader.root}: episode {ep}"
    state, action = reader.vectors(ep, STATE), reader.vectors(ep, "action")
    _finite(state, f"{where}: {STATE}", frames)
    _finite(action, f"{where}: action", frames)
    images = [np.stack([resize_square_bilinear(img, size) for img in reader.frames(ep, IMAGE_PREFIX + v)])
              for v in views]
    chunks, pad = action_chunks(normalization.actions(action), horizon)
    block = {
        "images": np.stack(images, axis=1),
        "state": normalization.state(state),
        "actions": chunks.astype(np.float32), "action_pad": pad,
        "task_index": table.column("task_index").to_numpy().astype(np.int64),
        "episode_index": np.full(len(frames), ep, np.int64),
        "frame_index": frames,
    }
    if pc is not None:                 # rows by (episode, frame); a missing one is a CacheError
        idx = [pc.row(ep, int(f)) for f in frames]
        block["latents"] = np.asarray(pc.latents[idx], np.float16)
        block["trajectory"] = np.asarray(pc.trajectory[idx], np.float16)
        _finite(block["latents"], f"cache {pc.path}: episode {ep}: latents", frames)
        _finite(block["trajectory"], f"cache {pc.path}: episode {ep}: trajectory", frames)
    return block


def data_normalization(reader: DatasetReader, spec: NormSpec) -> Normalization:
    """The shards' normalisation from the data itself: one pass over every episode's state and
    action (parquet only, no video), not meta/stats.json, which may be stale or edited."""
    acc = {STATE: VectorStats(), "action": VectorStats()}
    for ep in reader.episodes:
        frames = reader.table(ep).column("frame_index").to_numpy()
        for key, s in acc.items():
            v = reader.vectors(ep, key)
            _finite(v, f"dataset {reader.root}: episode {ep}: {key}", frames)
            s.add(v)
    stats = {key: s.as_dict() for key, s in acc.items()}
    note = stats_note(stats, reader.stats, reader.total_frames)
    norm = Normalization.from_stats(stats, spec, STATE, reader.features, f"dataset {reader.root}", note)
    for name in ("action_offset", "action_scale", "state_offset", "state_scale"):
        require_finite(np.asarray(getattr(norm, name)), f"dataset {reader.root}: statistics ({name})")
    return norm


def _row_bytes(reader: DatasetReader, views: list[str], size: int, horizon: int, pc: PriorCache | None) -> int:
    state, action = (vector_dim(reader.features, k) for k in (STATE, "action"))
    f32, i64 = np.dtype(np.float32).itemsize, np.dtype(np.int64).itemsize
    # images, state, action chunk + pad mask, task/episode/frame index
    row = len(views) * size * size * 3 + f32 * state + horizon * (f32 * action + 1) + 3 * i64
    if pc is not None:
        row += 2 * (int(np.prod(pc.latents.shape[1:])) + int(np.prod(pc.trajectory.shape[1:])))
    return row


def build_shards(dataset: Path, out: Path, cache: Path | None = None, image_size: int = 64,
                 horizon: int = 10, views: list[str] | None = None, norm: NormSpec | None = None,
                 rows_per_shard: int = 1024, overwrite: bool = False,
                 executor: Executor = Executor()) -> ShardManifest:
    """Decode `dataset` once into training shards at `out`, published atomically; the
    episodes are decoded here, or on `executor`'s Ray workers.

    Refuses a cache whose provenance does not match the dataset, an `out` that is or holds
    an input, and any existing `out` other than an earlier `shards build` output (unless
    `overwrite`); non-finite values in the dataset or the cache stop it (UserError).
    """
    check_range("image size", image_size, 8, 1024)
    check_range("horizon", horizon, 1)
    check_range("rows per shard", rows_per_shard, 1)
    dataset = Path(dataset)
    reader = open_dataset(dataset)     # verified: swapped cameras, NaN rows, lying shapes refused
    cams = [k for k in reader.video_keys + reader.image_keys if k.startswith(IMAGE_PREFIX)]
    views = views or [k[len(IMAGE_PREFIX):] for k in cams]
    for v in views:
        if IMAGE_PREFIX + v not in cams:
            raise UserError(f"dataset {dataset}: no camera {IMAGE_PREFIX + v} (has {', '.join(cams)})")
    longest = max(reader.lengths().values(), default=0)
    if horizon > longest:     # every chunk would be mostly padding, and the shards K times the frames
        raise UserError(f"dataset {dataset}: horizon {horizon} is longer than its longest episode "
                        f"({longest} frames): expected 1..{longest}")
    normalization = data_normalization(reader, norm or NormSpec())
    fingerprint = dataset_fingerprint(dataset)
    pc = _open_cache(cache, dataset) if cache else None
    inputs = [dataset, *([cache] if cache else [])]
    need = reader.total_frames * _row_bytes(reader, views, image_size, horizon, pc)
    with claim_output(out, COMMAND, inputs=inputs, overwrite=overwrite, need_bytes=need) as out:
        for stale in out.parent.glob(f".{out.name}.tmp-*"):      # left by a killed build
            shutil.rmtree(stale, ignore_errors=True)
        with closing(reader), staged_dir(out, COMMAND) as tmp:
            tmp.mkdir()
            writer = _ShardWriter(tmp, rows_per_shard)
            ep_rows, row = [], 0
            where = (str(dataset.resolve()), str(Path(cache).resolve()) if cache else None)
            # episode blocks, in episode order, wherever they are made; here with this reader
            blocks = executor.map(_block, [(ep, views, image_size, horizon, normalization) for ep in reader.episodes],
                                  worker=PerWorker(_Episodes, where, here=_Episodes(*where, reader=reader, pc=pc)))
            for ep, block in zip(reader.episodes, tqdm(blocks, total=len(reader.episodes), desc="shards", unit="ep")):
                writer.add(block)
                ep_rows.append(EpisodeRows(episode_index=ep, start_row=row, length=reader.length(ep)))
                row += reader.length(ep)
            shards = writer.close()
            tasks = [reader.tasks.get(i, "") for i in range(max(reader.tasks, default=-1) + 1)]
            instr = save_array(tmp / "instructions.npy", np.stack([embed_instruction(t) for t in tasks]))
            manifest = ShardManifest(
                dataset=str(dataset.resolve()), dataset_fingerprint=fingerprint,
                cache=str(Path(cache).resolve()) if cache else None,
                cache_manifest_sha256=hashlib.sha256((Path(cache) / "manifest.json").read_bytes()).hexdigest()
                if cache else None,
                wam=dict(pc.manifest["wam"]) if pc else None, image_size=image_size, horizon=horizon, views=views,
                state_dim=vector_dim(reader.features, STATE), action_dim=vector_dim(reader.features, "action"),
                state_names=vector_names(reader.features, STATE), action_names=vector_names(reader.features, "action"),
                latent_shape=list(pc.latents.shape[1:]) if pc else None,
                trajectory_shape=list(pc.trajectory.shape[1:]) if pc else None,
                rows=row, rows_per_shard=rows_per_shard, tasks=tasks, episodes=ep_rows,
                normalization=normalization, instructions=instr, shards=shards)
            write_text(tmp / "manifest.json", manifest.model_dump_json(indent=1))   # last
    return manifest


class _Episodes:
    """What a worker decodes episodes from: the dataset's reader and the prior cache (the
    driver verified both, and the cache's provenance and checksums)."""

    def __init__(self, dataset: str, cache: str | None, reader: DatasetReader | None = None,
                 pc: PriorCache | None = None):
        self.reader = reader or open_dataset(Path(dataset), verify=False)
        self.pc = pc if pc is not None or not cache else PriorCache.open(Path(cache))

    def close(self) -> None:
        self.reader.close()


def _block(episodes: _Episodes, ep: int, views: list[str], size: int, horizon: int, normalization):
    return _episode_block(episodes.reader, ep, views, size, horizon, normalization, episodes.pc)
