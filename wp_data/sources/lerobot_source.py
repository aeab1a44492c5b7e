"""LeRobot datasets of codebase v2.0, v2.1 and v3.0 as a source, from a folder or the local HF cache.

Reading is `wp_data.lerobot.reader` (one reader for both layouts); this module maps the
dataset's features through the profile's `features` map (rename/select, optional 180
degree flip). Without one every feature passes through (a plain v2.x -> v3.0 upgrade); the
dataset's robot_type and its `wp_data` conventions block travel with each episode.
"""
from __future__ import annotations

import os
import re
from functools import lru_cache
from pathlib import Path

import numpy as np

from wp_data.lerobot import conventions
from wp_data.lerobot.reader import DEFAULT_KEYS, DatasetReader, column_array, is_dataset
from wp_data.core.errors import UserError
from wp_data.core.episode import AlignedEpisode, SourceError
from wp_data.core.profile import Profile
from wp_data.lerobot.fingerprints import fps_lie, read_fingerprints, video_lie

REPO_ID = re.compile(r"[A-Za-z0-9][\w.-]*/[A-Za-z0-9][\w.-]*")


def _caches() -> tuple[Path, Path]:
    lerobot_home = Path(os.environ.get("HF_LEROBOT_HOME", Path.home() / ".cache/huggingface/lerobot"))
    hub = Path(os.environ.get("HF_HUB_CACHE", Path(os.environ.get("HF_HOME", Path.home() / ".cache/huggingface")) / "hub"))
    return lerobot_home, hub


def _cached(repo: str) -> Path | None:
    lerobot_home, hub = _caches()
    if (lerobot_home / repo / "meta" / "info.json").is_file():
        return lerobot_home / repo
    snapshots = sorted((hub / f"datasets--{repo.replace('/', '--')}" / "snapshots").glob("*/meta/info.json"),
                       key=lambda p: p.stat().st_mtime)
    return snapshots[-1].parent.parent if snapshots else None


def resolve(path_or_repo: str | Path) -> Path:
    """A dataset folder, or a repo id found in the local LeRobot / Hugging Face caches."""
    path = Path(path_or_repo)
    if (path / "meta" / "info.json").is_file():
        return path
    if found := _cached(str(path_or_repo)):
        return found
    raise UserError(f"{path_or_repo}: no LeRobot dataset here (no meta/info.json) nor in the local caches")


def hub_dataset(spec: str) -> Path | None:
    """A source spec that is no local path but a Hub repo id (`owner/name`): its copy in the
    local HF caches. None when `spec` does not look like a repo id; an error saying how to get
    it when it is not cached (ingest never downloads)."""
    if Path(spec).exists() or not REPO_ID.fullmatch(spec):
        return None
    if found := _cached(spec):
        return found
    lerobot_home, hub = _caches()
    raise UserError(f"source {spec}: no such file or folder, and as a Hugging Face dataset it is not in the local "
                    f"caches ({hub}, {lerobot_home}); run `wp-data hub pull {spec} --out data/{spec.split('/')[1]}` "
                    f"and ingest that folder, or set HF_HUB_CACHE (or HF_LEROBOT_HOME) to a cache that holds it")


def detect(path: Path) -> bool:
    return Path(path).is_dir() and is_dataset(path)


def _reader(root: Path) -> DatasetReader:
    """The dataset's reader, reopened when any metadata file changed."""
    meta = root / "meta"
    stamp = tuple(p.stat().st_mtime_ns for p in sorted(meta.rglob("*")) if p.is_file()) if meta.is_dir() else ()
    return _open(root, stamp)


@lru_cache(maxsize=8)
def _open(root: Path, _stamp: tuple) -> DatasetReader:
    return DatasetReader(root)


def list_episodes(path: Path, profile: Profile) -> list[str]:
    return [str(e) for e in _reader(Path(path).resolve()).episodes]


def read_episode(path: Path, episode: str, profile: Profile) -> AlignedEpisode:
    root = Path(path).resolve()
    reader = _reader(root)
    try:
        ep = int(episode)
    except ValueError:
        raise SourceError("no such episode", file=str(root), episode=episode) from None
    try:
        return _episode(reader, ep, episode, profile)
    finally:
        reader.close()     # the metadata stays cached; open videos and tables do not


def _episode(reader: DatasetReader, ep: int, episode: str, profile: Profile) -> AlignedEpisode:
    table = reader.table(ep)
    data_path = reader.meta(ep).data_file
    if lie := fps_lie(reader.timestamps(ep), reader.fps):   # info.json's fps is not the data's rate
        raise SourceError(lie, file=str(data_path), topic="timestamp", episode=episode)
    features_info = reader.features
    wanted = ({k: (s.key, s.flip) for k, s in profile.features.items()} if profile.features else
              {k: (k, False) for k in features_info if k not in DEFAULT_KEYS})
    features, names = {}, {}
    for out_key, (src, flip) in wanted.items():
        if not isinstance(src, str):
            raise UserError(f"profile feature {out_key}: LeRobot sources take one source key, got {src}")
        spec = features_info.get(src)
        if spec is None:
            raise SourceError(f"feature not in this dataset (has {sorted(features_info)})", file=str(reader.root),
                              topic=src, episode=episode)
        if spec["dtype"] in ("video", "image"):
            arr = reader.frames(ep, src)
            if spec["dtype"] == "video" and (lie := video_lie(arr, src, ep, read_fingerprints(reader.root), None)):
                raise SourceError(lie, file=str(reader.root), topic=src, episode=episode)
        elif spec["dtype"] in ("string",):
            continue
        else:
            arr = column_array(table.column(src)).astype(np.float32).reshape(table.num_rows, -1)
            if not np.isfinite(arr).all():
                t = int(np.argwhere(~np.isfinite(arr))[0][0])
                raise SourceError(f"non-finite value at frame {t}", file=str(data_path), topic=src,
                                  episode=episode, time_ns=int(t / reader.fps * 1e9))
            spec_names = spec.get("names")
            if isinstance(spec_names, dict):  # v2.0 style {"motors": [...]}
                spec_names = next(iter(spec_names.values()), None)
            if isinstance(spec_names, list) and len(spec_names) == arr.shape[1]:
                names[out_key] = [str(n) for n in spec_names]
        if arr.ndim == 4 and flip is True:
            arr = np.ascontiguousarray(arr[:, ::-1, ::-1])
        features[out_key] = arr
    return AlignedEpisode(fps=reader.fps, features=features, task=profile.task.text or reader.task(ep),
                          source=str(reader.root), source_episode=episode, names=names,
                          provenance={"image_orientation": "upright" if not profile.features else
                                      profile.conventions.image_orientation,
                                      "codebase_version": reader.version,
                                      # kept by a pass-through ingest (see lerobot.writer)
                                      "robot_type": reader.info.get("robot_type"),
                                      "conventions": reader.info.get(conventions.KEY)})
