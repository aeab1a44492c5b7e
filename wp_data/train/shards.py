"""Training shards: every frame a trainer needs, decoded once, as memory-mappable .npy rows.

`build_shards(dataset, out, cache=...)` reads a LeRobot v3.0 dataset (tables with pyarrow,
videos with PyAV, sequentially per episode), resizes images to the training resolution,
cuts the K x A action chunk of every frame (padded past the episode end by repeating the
last action, with a pad mask), normalises actions and state with the dataset's
meta/stats.json, and joins the WAM prior cache rows (latent + anticipated trajectory) by
(episode_index, frame_index). Rows go into fixed-size shards (`shard-00000/<array>.npy`),
each file with its sha256; `manifest.json` is written last and the whole folder appears by
one rename, so a reader never sees a half-built set. `ShardDataset` indexes them with no
decoding: a sample is a handful of memory views.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
from pydantic import BaseModel, ConfigDict
from tqdm import tqdm

from wp_data.outputs import sha256_file
from wp_data.errors import UserError
from wp_data.model import SourceError
from wp_data.train.recipe import NormSpec

FORMAT = "wp_data.train_shards"
INSTRUCTION_DIM = 64
IMAGE_PREFIX = "observation.images."


# ---------------------------------------------------------------- normalisation

class Normalization(BaseModel):
    """Per-dimension affine maps y = (x - offset) / scale, from the dataset's stats."""
    model_config = ConfigDict(extra="forbid")
    mode: str
    action_offset: list[float]
    action_scale: list[float]
    state_offset: list[float]
    state_scale: list[float]

    @classmethod
    def from_stats(cls, stats: dict, spec: NormSpec, state_key: str = "observation.state") -> Normalization:
        def affine(key: str, skip: list[int]) -> tuple[list[float], list[float]]:
            s = {k: np.asarray(v, np.float64).reshape(-1) for k, v in stats[key].items()}
            if spec.mode == "minmax":     # [min, max] -> [-1, 1]
                offset, scale = (s["max"] + s["min"]) / 2, (s["max"] - s["min"]) / 2
            elif spec.mode == "meanstd":
                offset, scale = s["mean"], s["std"]
            else:
                offset, scale = np.zeros_like(s["mean"]), np.ones_like(s["mean"])
            scale = np.where(scale < 1e-6, 1.0, scale)    # constant dims (a locked gripper) stay finite
            for i in skip:
                if i < len(offset):
                    offset[i], scale[i] = 0.0, 1.0
            return offset.tolist(), scale.tolist()
        a_off, a_scale = affine("action", spec.action_skip)
        s_off, s_scale = affine(state_key, spec.state_skip)
        return cls(mode=spec.mode, action_offset=a_off, action_scale=a_scale,
                   state_offset=s_off, state_scale=s_scale)

    def actions(self, x: np.ndarray) -> np.ndarray:
        return ((x - np.float32(self.action_offset)) / np.float32(self.action_scale)).astype(np.float32)

    def unactions(self, y: np.ndarray) -> np.ndarray:
        return (y * np.float32(self.action_scale) + np.float32(self.action_offset)).astype(np.float32)

    def state(self, x: np.ndarray) -> np.ndarray:
        return ((x - np.float32(self.state_offset)) / np.float32(self.state_scale)).astype(np.float32)


# ---------------------------------------------------------------- manifest

class ArrayFile(BaseModel):
    shape: list[int]
    dtype: str
    sha256: str


class Shard(BaseModel):
    name: str
    rows: int
    files: dict[str, ArrayFile]


class EpisodeRows(BaseModel):
    episode_index: int
    start_row: int
    length: int


class ShardManifest(BaseModel):
    """manifest.json of a shard set: what it was built from, shapes, checksums."""
    model_config = ConfigDict(extra="forbid")
    format: str = FORMAT
    version: int = 1
    dataset: str
    dataset_fingerprint: str
    cache: str | None = None
    cache_manifest_sha256: str | None = None
    wam: dict[str, Any] | None = None
    image_size: int
    horizon: int
    views: list[str]
    state_dim: int
    action_dim: int
    latent_shape: list[int] | None = None
    trajectory_shape: list[int] | None = None
    rows: int
    rows_per_shard: int
    tasks: list[str]
    instruction_dim: int = INSTRUCTION_DIM
    episodes: list[EpisodeRows]
    normalization: Normalization
    instructions: ArrayFile
    shards: list[Shard]


# ---------------------------------------------------------------- instructions

def embed_instruction(text: str, dim: int = INSTRUCTION_DIM) -> np.ndarray:
    """A fixed hashed bag of words + character trigrams, L2-normalised.

    Deterministic and dependency-free, so the runtime embeds any instruction string the
    same way the shards did (paraphrases land near their source). A frozen text encoder
    (e.g. a packaged MiniLM) can replace it; the table in the shards is what training uses.
    """
    vec = np.zeros(dim, np.float32)
    text = " ".join(re.findall(r"[a-z0-9]+", text.lower()))
    grams = text.split() + [text[i:i + 3] for i in range(max(0, len(text) - 2))]
    for g in grams:
        h = int.from_bytes(hashlib.sha256(g.encode()).digest()[:8], "little")
        vec[h % dim] += 1.0 if (h >> 32) & 1 else -1.0
    n = np.linalg.norm(vec)
    return vec / n if n > 0 else vec


# ---------------------------------------------------------------- reading the dataset

def resize_image(img: np.ndarray, size: int) -> np.ndarray:
    """HxWx3 uint8 -> size x size x 3 (PIL bilinear); the runtime uses the same function."""
    if img.shape[0] == size and img.shape[1] == size:
        return np.ascontiguousarray(img)
    from PIL import Image
    return np.asarray(Image.fromarray(img).resize((size, size), Image.BILINEAR))


def dataset_fingerprint(root: Path) -> str:
    """The prior cache's fingerprint of a dataset, so shards and cache compare equal."""
    from wp_data.cache.prior_cache import dataset_fingerprint as cache_fingerprint
    return cache_fingerprint(Path(root))


def _read_meta(root: Path) -> tuple[dict, dict, list[str], list[dict]]:
    try:
        info = json.loads((root / "meta/info.json").read_text())
        stats = json.loads((root / "meta/stats.json").read_text())
        tasks_tab = pq.read_table(root / "meta/tasks.parquet").to_pandas()
        episodes = [r for f in sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet"))
                    for r in pq.read_table(f).to_pylist()]
    except (OSError, ValueError, KeyError) as e:
        raise UserError(f"dataset {root}: not a readable LeRobot v3.0 dataset: {e}") from None
    if not str(info.get("codebase_version", "")).startswith("v3"):
        raise UserError(f"dataset {root}: codebase_version {info.get('codebase_version')} (need v3.0; "
                        "convert with lerobot.scripts.convert_dataset_v21_to_v30)")
    tasks = [""] * len(tasks_tab)
    for text, row in tasks_tab.iterrows():
        tasks[int(row["task_index"])] = str(text)
    return info, stats, tasks, sorted(episodes, key=lambda r: r["episode_index"])


def _read_table(root: Path, columns: list[str], vectors: tuple[str, ...] = ("observation.state", "action")) -> dict:
    """Columns of every data parquet file, ordered by global index; vector columns stacked."""
    tab = {c: [] for c in columns}
    for f in sorted(root.glob("data/chunk-*/file-*.parquet")):
        t = pq.read_table(f, columns=columns)
        for c in columns:
            tab[c].append(t.column(c).to_numpy(zero_copy_only=False))
    out = {c: np.concatenate(v) for c, v in tab.items()}
    order = np.argsort(out["index"], kind="stable")
    return {c: (np.stack(v[order]).astype(np.float32) if c in vectors else v[order]) for c, v in out.items()}


class _VideoDecoder:
    """Decodes one episode's span of a concatenated LeRobot video, keeping files open."""

    def __init__(self, root: Path, info: dict):
        self.root, self.info, self.fps = root, info, float(info["fps"])
        self._open: dict[Path, Any] = {}

    def episode(self, key: str, ep: dict, size: int) -> np.ndarray:
        import av
        path = self.root / self.info["video_path"].format(
            video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"],
            file_index=ep[f"videos/{key}/file_index"])
        if path not in self._open:
            self._open[path] = av.open(str(path))
        container = self._open[path]
        stream = container.streams.video[0]
        start, end = ep[f"videos/{key}/from_timestamp"], ep[f"videos/{key}/to_timestamp"]
        half = 0.5 / self.fps
        container.seek(int(max(0.0, start - half) / stream.time_base), stream=stream, backward=True)
        frames = []
        for frame in container.decode(stream):
            if frame.time is None or frame.time < start - half:
                continue
            if frame.time >= end - half or len(frames) == ep["length"]:
                break
            frames.append(resize_image(frame.to_ndarray(format="rgb24"), size))
        if len(frames) != ep["length"]:
            raise SourceError(f"decoded {len(frames)} frames, episode has {ep['length']}",
                              file=str(path), topic=key, episode=str(ep["episode_index"]), time_ns=int(start * 1e9))
        return np.stack(frames)

    def close(self) -> None:
        for c in self._open.values():
            c.close()


def _image_frames(cells: np.ndarray, size: int) -> np.ndarray:
    """Frames of an image (not video) feature: PNG/JPEG bytes in the parquet rows."""
    import io
    from PIL import Image
    return np.stack([resize_image(np.asarray(Image.open(io.BytesIO(c["bytes"])).convert("RGB")), size)
                     for c in cells])


def action_chunks(actions: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """[T, A] -> chunks [T, K, A] and pad mask [T, K]; past the end, the last action repeats."""
    T = len(actions)
    idx = np.arange(T)[:, None] + np.arange(horizon)[None, :]
    return actions[np.minimum(idx, T - 1)], idx >= T


# ---------------------------------------------------------------- the prior cache

def _open_cache(cache: Path, dataset: Path):
    """Open the prior cache, refusing one whose provenance does not match this dataset."""
    from wp_data.cache.prior_cache import PriorCache
    from wp_data.outputs import sha256_file
    pc = PriorCache.open(cache)
    pc.check_dataset(dataset)
    for f in [pc.manifest["index"], *pc.manifest["shards"]]:   # its rows are copied: no silent corruption
        if sha256_file(Path(cache) / f["file"]) != f["sha256"]:
            raise UserError(f"cache {cache}: {f['file']}: sha256 differs from manifest.json (corrupted; "
                            f"see wp-data cache verify)")
    return pc, pc.manifest


def _manifest_sha(cache: Path) -> str:
    return hashlib.sha256((Path(cache) / "manifest.json").read_bytes()).hexdigest()


# ---------------------------------------------------------------- building

def _save(path: Path, arr: np.ndarray) -> ArrayFile:
    np.save(path, np.ascontiguousarray(arr))
    return ArrayFile(shape=list(arr.shape), dtype=arr.dtype.str, sha256=sha256_file(path))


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
            files[k] = _save(self.folder / name / f"{k}.npy", arr[:n])
            self.buffer[k] = [arr[n:]]
        self.buffered -= n
        self.shards.append(Shard(name=name, rows=n, files=files))


def build_shards(dataset: Path, out: Path, cache: Path | None = None, image_size: int = 64,
                 horizon: int = 10, views: list[str] | None = None, norm: NormSpec | None = None,
                 rows_per_shard: int = 1024) -> ShardManifest:
    """Decode `dataset` once into training shards at `out` (atomic; refuses a mismatched cache)."""
    dataset, out = Path(dataset), Path(out)
    if out.exists():
        raise UserError(f"shards {out}: already exists (delete it to rebuild)")
    info, stats, tasks, episodes = _read_meta(dataset)
    norm_spec = norm or NormSpec()
    cams = [k for k, f in info["features"].items() if f["dtype"] in ("video", "image") and k.startswith(IMAGE_PREFIX)]
    views = views or [k[len(IMAGE_PREFIX):] for k in cams]
    for v in views:
        if IMAGE_PREFIX + v not in info["features"]:
            raise UserError(f"dataset {dataset}: no camera {IMAGE_PREFIX + v} (has {', '.join(cams)})")
    try:
        normalization = Normalization.from_stats(stats, norm_spec)
    except KeyError as e:
        raise UserError(f"dataset {dataset}: meta/stats.json has no stats for {e}") from None
    fingerprint = dataset_fingerprint(dataset)
    pc, cache_meta = _open_cache(cache, dataset) if cache else (None, None)
    image_cols = [IMAGE_PREFIX + v for v in views if info["features"][IMAGE_PREFIX + v]["dtype"] == "image"]
    table = _read_table(dataset, ["index", "episode_index", "frame_index", "task_index",
                                  "observation.state", "action", *image_cols])
    out.parent.mkdir(parents=True, exist_ok=True)
    for stale in out.parent.glob(f".{out.name}.tmp-*"):      # left by a killed build
        shutil.rmtree(stale, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        writer = _ShardWriter(tmp, rows_per_shard)
        decoder = _VideoDecoder(dataset, info)
        ep_rows, row = [], 0
        for ep in tqdm(episodes, desc="shards", unit="ep"):
            block = _episode_block(dataset, info, table, ep, views, image_size, horizon, normalization, decoder, pc)
            writer.add(block)
            ep_rows.append(EpisodeRows(episode_index=ep["episode_index"], start_row=row, length=ep["length"]))
            row += ep["length"]
        decoder.close()
        shards = writer.close()
        instr = _save(tmp / "instructions.npy", np.stack([embed_instruction(t) for t in tasks]))
        manifest = ShardManifest(
            dataset=str(dataset.resolve()), dataset_fingerprint=fingerprint,
            cache=str(Path(cache).resolve()) if cache else None,
            cache_manifest_sha256=_manifest_sha(cache) if cache else None,
            wam=_wam_identity(cache_meta), image_size=image_size, horizon=horizon, views=views,
            state_dim=table["observation.state"].shape[1], action_dim=table["action"].shape[1],
            latent_shape=list(pc.latents.shape[1:]) if pc else None,
            trajectory_shape=list(pc.trajectory.shape[1:]) if pc else None,
            rows=row, rows_per_shard=rows_per_shard, tasks=tasks, episodes=ep_rows,
            normalization=normalization, instructions=instr, shards=shards)
        (tmp / "manifest.json").write_text(manifest.model_dump_json(indent=1))   # last
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def _wam_identity(cache_meta: dict | None) -> dict | None:
    return None if not cache_meta else dict(cache_meta["wam"])


def _episode_block(root, info, table, ep, views, size, horizon, normalization, decoder, pc) -> dict:
    e = ep["episode_index"]
    rows = np.nonzero(table["episode_index"] == e)[0]
    if len(rows) != ep["length"]:
        raise SourceError(f"{len(rows)} table rows, metadata says {ep['length']}", file=str(root),
                          episode=str(e))
    images = []
    for v in views:
        key = IMAGE_PREFIX + v
        if info["features"][key]["dtype"] == "video":
            images.append(decoder.episode(key, ep, size))
        else:
            images.append(_image_frames(table[key][rows], size))
    chunks, pad = action_chunks(normalization.actions(table["action"][rows]), horizon)
    block = {
        "images": np.stack(images, axis=1),
        "state": normalization.state(table["observation.state"][rows]),
        "actions": chunks.astype(np.float32), "action_pad": pad,
        "task_index": table["task_index"][rows].astype(np.int64),
        "episode_index": table["episode_index"][rows].astype(np.int64),
        "frame_index": table["frame_index"][rows].astype(np.int64),
    }
    if pc is not None:                 # rows by (episode, frame); a missing one is a CacheError
        idx = [pc.row(int(e), int(f)) for f in block["frame_index"]]
        block["latents"] = np.asarray(pc.latents[idx], np.float16)
        block["trajectory"] = np.asarray(pc.trajectory[idx], np.float16)
    return block


# ---------------------------------------------------------------- reading

def load_manifest(path: Path) -> ShardManifest:
    p = Path(path) / "manifest.json"
    if not p.exists():
        raise UserError(f"shards {path}: no manifest.json (not built, or the build did not finish)")
    m = ShardManifest.model_validate_json(p.read_text())
    if m.format != FORMAT:
        raise UserError(f"shards {path}: format {m.format!r}, expected {FORMAT}")
    return m


def verify_shards(path: Path) -> list[str]:
    """Recompute every checksum; returns the files that do not match (empty: all good)."""
    m, bad = load_manifest(path), []
    for shard in m.shards:
        for k, f in shard.files.items():
            p = Path(path) / shard.name / f"{k}.npy"
            if not p.exists() or sha256_file(p) != f.sha256:
                bad.append(str(p))
    if sha256_file(Path(path) / "instructions.npy") != m.instructions.sha256:
        bad.append(str(Path(path) / "instructions.npy"))
    return bad


class ShardDataset:
    """Map-style torch Dataset over shards: `ds[i]` is a dict of tensors, no decoding.

    Arrays are memory-mapped lazily, per process (safe with DataLoader workers).
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self.manifest = load_manifest(self.path)
        self.instructions = np.load(self.path / "instructions.npy")
        self._maps: list[dict | None] = [None] * len(self.manifest.shards)
        self._pid = os.getpid()
        self._check_layout()

    def _check_layout(self) -> None:
        """Cheap, at open: every file's header matches the manifest and rows add up, so a
        truncated file or a manifest that lies fails here instead of mid-training."""
        m = self.manifest
        if sum(sh.rows for sh in m.shards) != m.rows:
            raise UserError(f"shards {self.path}: manifest says {m.rows} rows, its shards hold "
                            f"{sum(sh.rows for sh in m.shards)}")
        for i, shard in enumerate(m.shards):
            for k, f in shard.files.items():
                p = self.path / shard.name / f"{k}.npy"
                try:
                    arr = np.load(p, mmap_mode="r")
                except (OSError, ValueError) as e:
                    raise UserError(f"shards {self.path}: cannot map {p}: {e}") from None
                if list(arr.shape) != f.shape or arr.dtype.str != f.dtype or arr.shape[0] != shard.rows:
                    raise UserError(f"shards {self.path}: {p} is {arr.dtype.str} {list(arr.shape)}, the manifest "
                                    f"says {f.dtype} {f.shape} ({shard.rows} rows)")

    def __len__(self) -> int:
        return self.manifest.rows

    def _shard(self, i: int) -> dict[str, np.ndarray]:
        if self._pid != os.getpid():                    # forked into a worker: reopen
            self._maps, self._pid = [None] * len(self.manifest.shards), os.getpid()
        if self._maps[i] is None:
            shard = self.manifest.shards[i]
            self._maps[i] = {k: np.load(self.path / shard.name / f"{k}.npy", mmap_mode="r")
                             for k in shard.files}
        return self._maps[i]

    def __getitem__(self, index: int) -> dict:
        import torch
        if not 0 <= index < len(self):
            raise IndexError(index)
        s, r = divmod(int(index), self.manifest.rows_per_shard)
        a = self._shard(s)
        sample = {k: torch.from_numpy(np.array(v[r])) for k, v in a.items()}
        sample["instruction"] = torch.from_numpy(self.instructions[int(a["task_index"][r])])
        return sample

    def __getitems__(self, indices: list[int]) -> dict:
        """A whole batch at once (the DataLoader calls this): one fancy-indexed read per shard
        and array, straight into the batch buffer, instead of per-sample copies + a stack."""
        import torch
        idx = np.asarray(indices, np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= len(self)):
            raise IndexError(f"row out of range [0, {len(self)})")
        shard, row = np.divmod(idx, self.manifest.rows_per_shard)
        first = self._shard(int(shard[0])) if idx.size else {}
        out = {k: np.empty((len(idx), *v.shape[1:]), v.dtype) for k, v in first.items()}
        for s in np.unique(shard):
            pos = np.nonzero(shard == s)[0]
            order = pos[np.argsort(row[pos])]          # ascending rows: sequential page reads
            for k, arr in self._shard(int(s)).items():
                out[k][order] = arr[row[order]]
        batch = {k: torch.from_numpy(v) for k, v in out.items()}
        batch["instruction"] = torch.from_numpy(self.instructions[out["task_index"]])
        return batch

    @staticmethod
    def collate(batch):
        """collate_fn for a DataLoader over ShardDataset: batches from __getitems__ pass through."""
        import torch
        return batch if isinstance(batch, dict) else torch.utils.data.default_collate(batch)

    def episode_rows(self, episodes: list[int]) -> np.ndarray:
        """Row indices of the given episode indices (for held-out splits)."""
        keep = set(episodes)
        return np.concatenate([np.arange(e.start_row, e.start_row + e.length)
                               for e in self.manifest.episodes if e.episode_index in keep] or [np.zeros(0, int)])
