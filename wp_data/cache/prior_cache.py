"""The WAM prior cache: fixed-size, memory-mappable shards of per-frame priors.

Contract (readers: the trainer, `cache verify|export|info`; writers: precompute, import):

    <cache>/manifest.json          written LAST (its presence means the cache is complete)
    <cache>/index.npy              int64 [E, 3]: episode_index, first global row, length
    <cache>/shards/shard-00000.npy structured rows, `shard_rows` rows each (the last may be
                                   shorter): fields latents f2 [V,C,h,w], trajectory f2 [H,A],
                                   value f4. One row = one dataset frame; a row's fields are
                                   contiguous, so a random read touches one place.

Rows are global and ordered by the index: the row of (episode e, frame f) is
`row_start[e] + f`; global row g lives in shard g // shard_rows at g % shard_rows.
`PriorCache.open(path)` gives `.manifest` (dict, see `CacheManifest`), `.latents`
[rows, V, C, h, w] float16, `.trajectory` [rows, H, A] float16 in the WAM's normalised
[-1, 1] space (see manifest.wam.trajectory_normalisation), `.value` [rows] float32, all
memory-mapped, plus `.row(ep, frame)` and `.rows_for_episode(ep)`. `check_dataset(root)`
and `check_wam(...)` refuse a cache whose provenance does not match (UserError naming
which). Every file is written to a temp name and renamed; nothing is read with pickle.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from wp_data.lerobot.reader import DatasetReader
from wp_data.core.errors import UserError
from wp_data.core.outputs import save_npy, sha256_file, write_json

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
INDEX = "index.npy"
SHARD_DIR = "shards"
DEFAULT_SHARD_ROWS = 1024
DTYPES = {"latents": "float16", "trajectory": "float16", "value": "float32"}


class CacheError(UserError):
    """A cache that is missing, corrupt, or does not match its dataset / WAM."""


# ----------------------------------------------------------------------------- manifest

class Preprocessing(BaseModel):
    model_config = ConfigDict(extra="forbid")
    size: int = Field(description="square side the WAM sees, px")
    crop: float = Field(1.0, description="centre-crop area fraction before resizing back (1 = none)")
    flip: bool = Field(False, description="images rotated 180 degrees before the WAM sees them")
    image_orientation: str = Field("upright", description="orientation of the dataset frames fed in")
    views: dict[str, str] | None = Field(None, description="WAM view -> dataset image key fed to it")
    proprio: str | None = Field(None, description="state -> WAM proprio mapping: identity, or a map a simulated "
                                                  "robot declares (wp_data/embodiments/); null when the WAM takes none")
    state_key: str | None = Field(None, description="dataset feature the proprio came from")


class WamIdentity(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    weights_sha256: str | None = Field(None, description="checkpoint hash; null when unknown (imported)")
    horizon: int
    action_dim: int
    views: list[str] = Field(description="view order of the latents, e.g. [wrist, primary]")
    latent_shape: list[int] = Field(description="[V, C, h, w]")
    preprocessing: Preprocessing | None = None
    trajectory_normalisation: dict[str, Any] = Field(default_factory=dict)


class DatasetIdentity(BaseModel):
    model_config = ConfigDict(extra="forbid")
    root: str | None = None
    repo_id: str | None = None
    fingerprint: str | None = Field(None, description="dataset_fingerprint(); null when not bound")
    total_frames: int | None = None
    total_episodes: int | None = None


class ShardEntry(BaseModel):
    model_config = ConfigDict(extra="forbid")
    file: str
    rows: int
    row_start: int
    sha256: str


class IndexEntry(BaseModel):
    model_config = ConfigDict(extra="forbid")
    file: str = INDEX
    episodes: int
    sha256: str


class CacheManifest(BaseModel):
    """manifest.json of a prior cache (schemas/cache_manifest.schema.json)."""
    model_config = ConfigDict(extra="forbid")
    format_version: int = FORMAT_VERSION
    created_by: str = "wp_data"
    wam: WamIdentity
    dataset: DatasetIdentity
    rows: int
    shard_rows: int
    dtypes: dict[str, str] = Field(default_factory=lambda: dict(DTYPES))
    shapes: dict[str, list[int]] = Field(description="per-row shapes: latents [V,C,h,w], trajectory [H,A]")
    index: IndexEntry
    shards: list[ShardEntry]


# ----------------------------------------------------------------------------- files

def row_dtype(latent_shape: Iterable[int], trajectory_shape: Iterable[int]) -> np.dtype:
    return np.dtype([("latents", "<f2", tuple(latent_shape)), ("trajectory", "<f2", tuple(trajectory_shape)),
                     ("value", "<f4")])


def shard_name(i: int) -> str:
    return f"{SHARD_DIR}/shard-{i:05d}.npy"


# ----------------------------------------------------------------------------- dataset identity

def episode_lengths(dataset_root: str | Path) -> dict[int, int]:
    """episode_index -> length, from the dataset's episode metadata (`DatasetReader`)."""
    return DatasetReader(dataset_root).lengths()


def dataset_fingerprint(dataset_root: str | Path) -> str:
    """A stable hash of what the cache's rows depend on: info.json essentials (version, fps,
    feature dtypes/shapes, totals), every episode's length, and every data parquet's sha256.
    Paths, repo ids and video encoder metadata do not enter it."""
    root = Path(dataset_root)
    reader = DatasetReader(root)
    info = reader.info
    essentials = {
        "codebase_version": info.get("codebase_version"), "fps": info.get("fps"),
        "total_episodes": info.get("total_episodes"), "total_frames": info.get("total_frames"),
        "features": {k: {"dtype": v.get("dtype"), "shape": list(v.get("shape") or [])}
                     for k, v in sorted(info.get("features", {}).items())},
    }
    data = reader.data_files()
    if not data:
        raise UserError(f"{root}: no data parquet files")
    doc = {"info": essentials, "episode_lengths": list(reader.lengths().items()),
           "data": [[str(p.relative_to(root)), sha256_file(p)] for p in data]}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


INGEST_DEFAULT_REPO_ID = "local/dataset"     # `ingest` without --repo-id


def dataset_repo_id(root: str | Path, info: dict | None = None) -> str:
    """The repo id a dataset was ingested with (`ingest --repo-id`, kept in its
    ingest_report.json), else info.json's, else the folder name."""
    root = Path(root)
    try:
        repo = json.loads((root / "ingest_report.json").read_text()).get("repo_id")
    except (OSError, ValueError, AttributeError):
        repo = None
    if isinstance(repo, str) and repo and repo != INGEST_DEFAULT_REPO_ID:
        return repo
    return (info or {}).get("repo_id") or root.resolve().name


def dataset_identity(dataset_root: str | Path) -> DatasetIdentity:
    root = Path(dataset_root)
    info = DatasetReader(root).info
    repo = dataset_repo_id(root, info)
    return DatasetIdentity(root=str(root.resolve()), repo_id=repo, fingerprint=dataset_fingerprint(root),
                           total_frames=info.get("total_frames"), total_episodes=info.get("total_episodes"))


# ----------------------------------------------------------------------------- reading

class ShardedArray:
    """One field of the cache across its shards, indexable like an array [rows, ...].

    Integer, slice and integer-array indexing return numpy arrays (copies of the rows).
    """

    def __init__(self, shards: list[np.ndarray], field: str, shard_rows: int, rows: int, shape, dtype):
        self._shards, self._field, self._shard_rows = shards, field, shard_rows
        self.shape = (rows, *shape)
        self.dtype = np.dtype(dtype)

    def __len__(self) -> int:
        return self.shape[0]

    def _rows(self, idx: np.ndarray) -> np.ndarray:
        if idx.size and (idx.min() < 0 or idx.max() >= len(self)):
            raise IndexError(f"row out of range [0, {len(self)})")
        out = np.empty((len(idx), *self.shape[1:]), self.dtype)
        shard = idx // self._shard_rows
        for s in np.unique(shard):
            sel = shard == s
            out[sel] = self._shards[s][self._field][idx[sel] - s * self._shard_rows]
        return out

    def __getitem__(self, key):
        if isinstance(key, (int, np.integer)):
            k = int(key) + (len(self) if key < 0 else 0)
            return self._rows(np.array([k]))[0]
        if isinstance(key, slice):
            return self._rows(np.arange(len(self))[key])
        return self._rows(np.asarray(key, dtype=np.int64).reshape(-1)).reshape(
            (*np.shape(key), *self.shape[1:]))

    def __array__(self, dtype=None, copy=None):
        a = self[:]
        return a if dtype is None else a.astype(dtype)


class PriorCache:
    """A complete prior cache opened read-only (see the module docstring for the layout)."""

    def __init__(self, path: Path, manifest: dict, index: np.ndarray, shards: list[np.ndarray]):
        self.path, self.manifest, self.index = path, manifest, index
        self._shards = shards
        rows, shard_rows = manifest["rows"], manifest["shard_rows"]
        shapes = manifest["shapes"]
        self.latents = ShardedArray(shards, "latents", shard_rows, rows, shapes["latents"], "float16")
        self.trajectory = ShardedArray(shards, "trajectory", shard_rows, rows, shapes["trajectory"], "float16")
        self.value = ShardedArray(shards, "value", shard_rows, rows, (), "float32")
        self._episodes = {int(e): (int(s), int(n)) for e, s, n in index}

    @classmethod
    def open(cls, path: str | Path) -> "PriorCache":
        path = Path(path)
        manifest = read_manifest(path)
        index = _load_npy(path / manifest["index"]["file"], path)
        if index.ndim != 2 or index.shape[1] != 3 or index.dtype != np.int64:
            raise CacheError(f"{path / INDEX}: expected int64 [E, 3], got {index.dtype} {index.shape}")
        dtype = row_dtype(manifest["shapes"]["latents"], manifest["shapes"]["trajectory"])
        shards = []
        for i, s in enumerate(manifest["shards"]):
            rows = f"rows {s['row_start']}..{s['row_start'] + s['rows'] - 1}"
            try:
                arr = _load_npy(path / s["file"], path, mmap=True)
            except CacheError as e:
                raise CacheError(f"shard {i} ({rows}): {e}") from None
            if arr.dtype != dtype or arr.shape != (s["rows"],):
                raise CacheError(f"{path / s['file']}: shard {i} ({rows}) has {arr.dtype} {arr.shape}, manifest "
                                 f"says {s['rows']} rows of {dtype}")
            shards.append(arr)
        if int(index[:, 2].sum()) != manifest["rows"] or sum(s["rows"] for s in manifest["shards"]) != manifest["rows"]:
            raise CacheError(f"{path}: index, shards and manifest disagree on the row count ({manifest['rows']})")
        return cls(path, manifest, index, shards)

    def __len__(self) -> int:
        return self.manifest["rows"]

    def read(self, row: int) -> tuple[np.ndarray, np.ndarray, np.float32]:
        """(latents, trajectory, value) of one global row in one contiguous read (copies)."""
        if not 0 <= row < len(self):
            raise IndexError(f"row {row} out of range [0, {len(self)})")
        shard, at = divmod(int(row), self.manifest["shard_rows"])
        rec = np.array(self._shards[shard][at])
        return rec["latents"], rec["trajectory"], rec["value"]

    @property
    def episodes(self) -> list[int]:
        return list(self._episodes)

    def episode_length(self, episode_index: int) -> int:
        return self._span(episode_index)[1]

    def _span(self, episode_index: int) -> tuple[int, int]:
        try:
            return self._episodes[int(episode_index)]
        except KeyError:
            raise CacheError(f"{self.path}: episode {episode_index} is not in the cache") from None

    def row(self, episode_index: int, frame_index: int) -> int:
        start, n = self._span(episode_index)
        if not 0 <= frame_index < n:
            raise CacheError(f"{self.path}: episode {episode_index} has {n} frames, no frame {frame_index}")
        return start + int(frame_index)

    def rows_for_episode(self, episode_index: int) -> slice:
        start, n = self._span(episode_index)
        return slice(start, start + n)

    def check_dataset(self, dataset_root: str | Path) -> None:
        """Refuse a dataset this cache was not built from (fingerprint, then episode lengths)."""
        bound = self.manifest["dataset"].get("fingerprint")
        if bound is None:
            check_lengths(self, episode_lengths(dataset_root), dataset_root)
            return
        actual = dataset_fingerprint(dataset_root)
        if actual != bound:
            raise CacheError(f"cache {self.path} was built from a different dataset: fingerprint "
                             f"{bound[:12]} (of {self.manifest['dataset'].get('root')}) != {actual[:12]} "
                             f"of {dataset_root}")

    def check_wam(self, name: str | None = None, weights_sha256: str | None = None,
                  preprocessing: dict | None = None) -> None:
        """Refuse a cache made by another WAM, checkpoint or input preprocessing."""
        wam = self.manifest["wam"]
        if name is not None and wam["name"] != name:
            raise CacheError(f"cache {self.path}: WAM {wam['name']!r} != expected {name!r}")
        if weights_sha256 is not None and wam.get("weights_sha256") != weights_sha256:
            raise CacheError(f"cache {self.path}: WAM weights hash {str(wam.get('weights_sha256'))[:12]} != "
                             f"expected {weights_sha256[:12]}")
        if preprocessing is not None:
            have = wam.get("preprocessing") or {}
            diff = {k: (have.get(k), v) for k, v in preprocessing.items() if have.get(k) != v}
            if diff:
                raise CacheError(f"cache {self.path}: WAM preprocessing differs (cache, expected): {diff}")


def check_lengths(cache: PriorCache, lengths: dict[int, int], where: Any) -> None:
    for ep in cache.episodes:
        if ep not in lengths:
            raise CacheError(f"cache {cache.path}: episode {ep} is not in dataset {where}")
        if lengths[ep] != cache.episode_length(ep):
            raise CacheError(f"cache {cache.path}: episode {ep} has {cache.episode_length(ep)} rows but dataset "
                             f"{where} has {lengths[ep]} frames")


def read_manifest(path: Path) -> dict:
    f = path / MANIFEST
    if not f.exists():
        hint = " (an interrupted precompute: rerun it to resume)" if (path / SHARD_DIR).exists() else ""
        raise CacheError(f"{path}: not a complete prior cache, no {MANIFEST}{hint}")
    try:
        raw = json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise CacheError(f"{f}: invalid JSON: {e}") from None
    if raw.get("format_version") != FORMAT_VERSION:
        raise CacheError(f"{f}: format_version {raw.get('format_version')} is not supported (want {FORMAT_VERSION})")
    try:
        return CacheManifest.model_validate(raw).model_dump(mode="json")
    except Exception as e:
        raise CacheError(f"{f}: invalid manifest: {str(e).splitlines()[0]} ...") from None


def _load_npy(f: Path, cache: Path, mmap: bool = False) -> np.ndarray:
    try:
        return np.load(f, mmap_mode="r" if mmap else None, allow_pickle=False)
    except FileNotFoundError:
        raise CacheError(f"{cache}: missing {f.relative_to(cache)}") from None
    except ValueError as e:
        raise CacheError(f"{f}: unreadable .npy ({e})") from None


# ----------------------------------------------------------------------------- writing

class CacheWriter:
    """Writes rows (in global order) into fixed-size shards, each atomically; `finish` writes
    the index and then the manifest. `start_row` resumes after the shards already on disk."""

    def __init__(self, path: str | Path, latent_shape, trajectory_shape, shard_rows: int = DEFAULT_SHARD_ROWS,
                 start_row: int = 0):
        if start_row % shard_rows:
            raise ValueError("resume only at a shard boundary")
        self.path = Path(path)
        (self.path / SHARD_DIR).mkdir(parents=True, exist_ok=True)
        self.dtype = row_dtype(latent_shape, trajectory_shape)
        self.latent_shape, self.trajectory_shape = list(latent_shape), list(trajectory_shape)
        self.shard_rows = shard_rows
        self._buf = np.zeros(shard_rows, self.dtype)
        self._fill = 0
        self.rows_written = start_row

    def rows(self, latents: np.ndarray, trajectory: np.ndarray, value: np.ndarray) -> np.ndarray:
        out = np.zeros(len(value), self.dtype)
        out["latents"], out["trajectory"], out["value"] = latents, trajectory, value
        return out

    def append(self, rows: np.ndarray) -> None:
        while len(rows):
            n = min(len(rows), self.shard_rows - self._fill)
            self._buf[self._fill:self._fill + n] = rows[:n]
            self._fill += n
            rows = rows[n:]
            if self._fill == self.shard_rows:
                self._flush()

    def _flush(self) -> None:
        if self._fill:
            save_npy(self.path / shard_name(self.rows_written // self.shard_rows), self._buf[:self._fill])
            self.rows_written += self._fill
            self._fill = 0

    def finish(self, index: np.ndarray, wam: WamIdentity, dataset: DatasetIdentity) -> dict:
        self._flush()
        index = np.asarray(index, np.int64)
        total = int(index[:, 2].sum()) if len(index) else 0
        if total != self.rows_written:
            raise CacheError(f"{self.path}: wrote {self.rows_written} rows but the index covers {total}")
        save_npy(self.path / INDEX, index)
        return write_manifest(self.path, wam, dataset, self.shard_rows,
                              {"latents": self.latent_shape, "trajectory": self.trajectory_shape}, total)


def complete_shards(path: Path, shard_rows: int, total_rows: int, dtype: np.dtype) -> int:
    """How many leading full shards an interrupted run left intact (temp files never count)."""
    n = 0
    while (n + 1) * shard_rows <= total_rows:
        f = path / shard_name(n)
        try:
            arr = np.load(f, mmap_mode="r", allow_pickle=False)
        except (FileNotFoundError, ValueError):
            break
        if arr.dtype != dtype or arr.shape != (shard_rows,):
            break
        n += 1
    return n


def write_manifest(path: Path, wam: WamIdentity, dataset: DatasetIdentity, shard_rows: int,
                   shapes: dict[str, list[int]], rows: int) -> dict:
    shards, start, i = [], 0, 0
    while start < rows:
        n = min(shard_rows, rows - start)
        shards.append(ShardEntry(file=shard_name(i), rows=n, row_start=start, sha256=sha256_file(path / shard_name(i))))
        start, i = start + n, i + 1
    index = np.load(path / INDEX, allow_pickle=False)
    manifest = CacheManifest(wam=wam, dataset=dataset, rows=rows, shard_rows=shard_rows, shapes=shapes,
                             index=IndexEntry(episodes=len(index), sha256=sha256_file(path / INDEX)), shards=shards)
    doc = manifest.model_dump(mode="json")
    write_json(path / MANIFEST, doc)
    return doc
