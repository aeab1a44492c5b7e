"""LeRobot datasets of codebase v2.0, v2.1 and v3.0, from a folder or the local HF cache.

v2.x: `meta/episodes.jsonl`, `meta/tasks.jsonl`, per-episode parquet and mp4 (paths from
info.json's `data_path` / `video_path` templates). v3.0: `meta/episodes/*.parquet` rows
locate each episode inside shared parquet and mp4 files. Videos are decoded with PyAV,
once, sequentially. Features are renamed/selected by the profile's `features` map; without
one every feature passes through (a plain v2.x -> v3.0 upgrade).
"""
from __future__ import annotations

import json
import os
from functools import lru_cache
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from wp_data.errors import UserError
from wp_data.model import AlignedEpisode, SourceError
from wp_data.profile import Profile
from wp_data.sources.lerobot_truth import fps_lie, read_fingerprints, video_lie

SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")
LEROBOT_DEFAULT_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def resolve(path_or_repo: str | Path) -> Path:
    """A dataset folder, or a repo id found in the local LeRobot / Hugging Face caches."""
    path = Path(path_or_repo)
    if (path / "meta" / "info.json").is_file():
        return path
    repo = str(path_or_repo)
    lerobot_home = Path(os.environ.get("HF_LEROBOT_HOME", Path.home() / ".cache/huggingface/lerobot"))
    if (lerobot_home / repo / "meta" / "info.json").is_file():
        return lerobot_home / repo
    hub = Path(os.environ.get("HF_HUB_CACHE", Path(os.environ.get("HF_HOME", Path.home() / ".cache/huggingface")) / "hub"))
    snapshots = sorted((hub / f"datasets--{repo.replace('/', '--')}" / "snapshots").glob("*/meta/info.json"),
                       key=lambda p: p.stat().st_mtime)
    if snapshots:
        return snapshots[-1].parent.parent
    raise UserError(f"{path_or_repo}: no LeRobot dataset here (no meta/info.json) nor in the local caches")


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "meta" / "info.json").is_file()


def _meta(root: Path) -> tuple[dict, list[dict], dict[int, str]]:
    """(info, per-episode rows, task_index -> task), checked against the files they describe."""
    meta = root / "meta"
    stamp = tuple(p.stat().st_mtime_ns for p in sorted(meta.rglob("*")) if p.is_file()) if meta.is_dir() else ()
    return _read_meta(root, stamp)


@lru_cache(maxsize=8)
def _read_meta(root: Path, _stamp: tuple) -> tuple[dict, list[dict], dict[int, str]]:
    info_path = root / "meta" / "info.json"
    try:
        info = json.loads(info_path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SourceError(f"cannot read: {e}", file=str(info_path)) from None
    version = info.get("codebase_version")
    if version not in SUPPORTED_VERSIONS:
        raise SourceError(f"unknown codebase_version {version!r}; supported: {', '.join(SUPPORTED_VERSIONS)}",
                          file=str(info_path))
    if version == "v3.0":
        episodes = _rows_of(sorted((root / "meta" / "episodes").glob("*/*.parquet")), root / "meta/episodes")
        tasks_path = root / "meta" / "tasks.parquet"
        if not tasks_path.is_file():
            raise SourceError("missing", file=str(tasks_path))
        table = pq.read_table(tasks_path).to_pandas()
        tasks = {int(i): str(t) for t, i in zip(table.index, table["task_index"])}
    else:
        episodes = _jsonl(root / "meta" / "episodes.jsonl")
        tasks = {int(r["task_index"]): r["task"] for r in _jsonl(root / "meta" / "tasks.jsonl")}
    episodes.sort(key=lambda r: r["episode_index"])
    total = sum(int(r["length"]) for r in episodes)
    if info.get("total_frames") is not None and total != info["total_frames"]:
        raise SourceError(f"meta/info.json says total_frames={info['total_frames']} but the episodes "
                          f"metadata sums to {total}", file=str(info_path))
    if info.get("total_episodes") is not None and len(episodes) != info["total_episodes"]:
        raise SourceError(f"meta/info.json says total_episodes={info['total_episodes']} but "
                          f"{len(episodes)} episodes are listed", file=str(info_path))
    indices = [r["episode_index"] for r in episodes]
    if len(set(indices)) != len(indices):
        raise SourceError("duplicate episode_index values in the episodes metadata", file=str(root / "meta"))
    return info, episodes, tasks


def _jsonl(path: Path) -> list[dict]:
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except (OSError, json.JSONDecodeError) as e:
        raise SourceError(f"cannot read: {e}", file=str(path)) from None


def _rows_of(files: list[Path], where: Path) -> list[dict]:
    if not files:
        raise SourceError("no episode metadata parquet files", file=str(where))
    rows = []
    for f in files:
        try:
            table = pq.read_table(f, columns=None)
        except Exception as e:
            raise SourceError(f"cannot read parquet: {e}", file=str(f)) from None
        cols = [c for c in table.column_names if not c.startswith("stats/")]
        rows += table.select(cols).to_pylist()
    return rows


def list_episodes(path: Path, profile: Profile) -> list[str]:
    _, episodes, _ = _meta(Path(path).resolve())
    return [str(r["episode_index"]) for r in episodes]


def _data_table(root: Path, info: dict, row: dict, episode: str):
    if info["codebase_version"] == "v3.0":
        rel = info["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
    else:
        ep = int(row["episode_index"])
        rel = info["data_path"].format(episode_chunk=ep // info.get("chunks_size", 1000), episode_index=ep)
    path = root / rel
    try:
        table = pq.read_table(path)
    except Exception as e:
        raise SourceError(f"cannot read episode data: {e}", file=str(path), episode=episode) from None
    missing = [k for k, f in info["features"].items() if f.get("dtype") != "video" and k not in table.column_names]
    if missing:
        raise SourceError(f"columns {missing} listed in meta/info.json are missing", file=str(path), episode=episode)
    idx = np.asarray(table.column("episode_index").to_numpy())
    table = table.filter(idx == int(row["episode_index"]))
    ts = table.column("timestamp").to_numpy() if "timestamp" in table.column_names else np.zeros(0)
    if len(ts) and (ts[0] < 0 or (np.diff(ts) <= 0).any()):   # lerobot seeks video frames by these
        k = 0 if ts[0] < 0 else int(np.flatnonzero(np.diff(ts) <= 0)[0]) + 1
        raise SourceError(f"timestamps negative or not increasing at frame {k} ({ts[k]:.6f}s)", file=str(path),
                          topic="timestamp", episode=episode)
    if lie := fps_lie(ts, float(info["fps"])):   # info.json's fps is not the data's rate
        raise SourceError(lie, file=str(path), topic="timestamp", episode=episode)
    if table.num_rows != int(row["length"]):
        raise SourceError(f"metadata says {row['length']} frames but the data file holds {table.num_rows}",
                          file=str(path), episode=episode)
    return table, path


def decode_video(path: Path, start_s: float, end_s: float | None, expected: int, key: str,
                 episode: str) -> np.ndarray:
    """Frames whose timestamps fall in [start_s, end_s) as uint8 [T, H, W, 3]."""
    import av
    frames = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            if start_s > 0:
                container.seek(int(start_s / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                ts = float(frame.pts * stream.time_base)
                if ts < start_s - 1e-4:
                    continue
                if end_s is not None and ts >= end_s - 1e-4:
                    break
                frames.append(frame.to_ndarray(format="rgb24"))
    except (av.error.FFmpegError, OSError) as e:
        raise SourceError(f"cannot decode video: {e}", file=str(path), topic=key, episode=episode) from None
    if len(frames) != expected:
        raise SourceError(f"video holds {len(frames)} frames for this episode, metadata says {expected}",
                          file=str(path), topic=key, episode=episode, time_ns=int(start_s * 1e9))
    return np.stack(frames)


def _video(root: Path, info: dict, row: dict, key: str, episode: str) -> np.ndarray:
    length = int(row["length"])
    if info["codebase_version"] == "v3.0":
        rel = info["video_path"].format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                        file_index=row[f"videos/{key}/file_index"])
        start, end = row[f"videos/{key}/from_timestamp"], row[f"videos/{key}/to_timestamp"]
    else:
        ep = int(row["episode_index"])
        rel = info["video_path"].format(episode_chunk=ep // info.get("chunks_size", 1000), video_key=key,
                                        episode_index=ep)
        start, end = 0.0, None
    path = root / rel
    if not path.is_file():
        raise SourceError("video file missing", file=str(path), topic=key, episode=episode)
    return decode_video(path, start, end, length, key, episode)


def _images_column(column, key: str, path: Path, episode: str) -> np.ndarray:
    import io
    from PIL import Image
    out = []
    for cell in column.to_pylist():
        data = cell.get("bytes") if isinstance(cell, dict) else None
        if not data:
            raise SourceError("image cell holds no bytes", file=str(path), topic=key, episode=episode)
        out.append(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))
    return np.stack(out)


def read_episode(path: Path, episode: str, profile: Profile) -> AlignedEpisode:
    root = Path(path).resolve()
    info, episodes, tasks = _meta(root)
    by_index = {str(r["episode_index"]): r for r in episodes}
    if episode not in by_index:
        raise SourceError("no such episode", file=str(root), episode=episode)
    row = by_index[episode]
    table, data_path = _data_table(root, info, row, episode)
    features_info = info["features"]
    wanted = ({k: (s.key, s.flip) for k, s in profile.features.items()} if profile.features else
              {k: (k, False) for k in features_info if k not in LEROBOT_DEFAULT_KEYS})
    features, names = {}, {}
    for out_key, (src, flip) in wanted.items():
        if not isinstance(src, str):
            raise UserError(f"profile feature {out_key}: LeRobot sources take one source key, got {src}")
        spec = features_info.get(src)
        if spec is None:
            raise SourceError(f"feature not in this dataset (has {sorted(features_info)})", file=str(root),
                              topic=src, episode=episode)
        if spec["dtype"] == "video":
            arr = _video(root, info, row, src, episode)
            if lie := video_lie(arr, src, int(row["episode_index"]), read_fingerprints(root), None):
                raise SourceError(lie, file=str(root), topic=src, episode=episode)
        elif spec["dtype"] == "image":
            arr = _images_column(table.column(src), src, data_path, episode)
        elif spec["dtype"] in ("string",):
            continue
        else:
            arr = np.asarray(table.column(src).to_pylist(), dtype=np.float32).reshape(table.num_rows, -1)
            if not np.isfinite(arr).all():
                t = int(np.argwhere(~np.isfinite(arr))[0][0])
                raise SourceError(f"non-finite value at frame {t}", file=str(data_path), topic=src,
                                  episode=episode, time_ns=int(t / info["fps"] * 1e9))
            spec_names = spec.get("names")
            if isinstance(spec_names, dict):  # v2.0 style {"motors": [...]}
                spec_names = next(iter(spec_names.values()), None)
            if isinstance(spec_names, list) and len(spec_names) == arr.shape[1]:
                names[out_key] = [str(n) for n in spec_names]
        if arr.ndim == 4 and flip is True:
            arr = np.ascontiguousarray(arr[:, ::-1, ::-1])
        features[out_key] = arr
    task_idx = table.column("task_index").to_numpy() if "task_index" in table.column_names else [0]
    task = profile.task.text or tasks.get(int(task_idx[0]), "")
    if not task and row.get("tasks"):
        task = str(row["tasks"][0])
    return AlignedEpisode(fps=float(info["fps"]), features=features, task=task, source=str(root),
                          source_episode=episode, names=names,
                          provenance={"image_orientation": "upright" if not profile.features else
                                      profile.conventions.image_orientation,
                                      "codebase_version": info["codebase_version"]})
