"""manifest.json of a shard set: what it was built from, shapes, checksums; and its checks."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict

from wp_data.core.errors import UserError
from wp_data.core.outputs import save_npy, sha256_file
from wp_data.shards.instructions import INSTRUCTION_DIM
from wp_data.shards.normalization import Normalization

FORMAT = "wp_data.train_shards"
COMMAND = "shards build"      # the output marker's command: a rebuild may replace its own output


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
    state_names: list[str] | None = None     # the dataset's per-dim names, where it has them
    action_names: list[str] | None = None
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


def save_array(path: Path, arr: np.ndarray) -> ArrayFile:
    """Write one .npy atomically and describe it for the manifest."""
    save_npy(path, np.ascontiguousarray(arr))
    return ArrayFile(shape=list(arr.shape), dtype=arr.dtype.str, sha256=sha256_file(path))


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
