"""Merge staged LeRobot v3.0 segments into one dataset, file by file.

A segment (see `dataset_writer.SegmentWriter`) is a complete LeRobot dataset of consecutive
episodes. Merging keeps every segment's files as they are and numbers them on: segment
files become the next `file-NNN` of the merged dataset (a new `chunk-NNN` every
`chunks_size` files, as lerobot rolls them). Videos are hard-linked (copied across file
systems), never decoded, re-encoded or concatenated; data and episode tables get their
global episode, frame and task indices and their file numbers. The cost is linear in the
number of segments and reads no frame.

lerobot's `aggregate_datasets` would do the same job through `LeRobotDatasetMetadata` per
segment (HF `datasets` reloads, 1-2 s each) and by appending every segment to the last
video and data file (each append rewrites that whole file). Stats come from lerobot's own
`aggregate_stats`, as there.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from wp_data.core import outputs
from wp_data.core.errors import UserError

META = Path("meta")
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


class _Files:
    """The next (chunk, file) number of one kind of file (data, episodes, each video key)."""

    def __init__(self, chunks_size: int):
        self.chunks_size, self.n = chunks_size, 0

    def take(self) -> tuple[int, int]:
        chunk, file = divmod(self.n, self.chunks_size)
        self.n += 1
        return chunk, file


def _features_without_video_info(features: dict) -> dict:
    return {k: {f: v for f, v in spec.items() if f != "info"} for k, spec in features.items()}


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)   # the segment keeps its copy, so an interrupted merge can be redone
    except OSError:
        shutil.copy2(src, dst)


def _task_stats(ids: np.ndarray, like: np.ndarray, stat: str) -> np.ndarray:
    value = {"min": ids.min, "max": ids.max, "mean": ids.mean, "std": ids.std}.get(stat)
    return np.full_like(like, value() if value else np.quantile(ids, QUANTILES[stat]))


def merge_segments(segments: list[Path], out: Path) -> None:
    """Write the merge of `segments` (in this order) as a new dataset at `out` (absent)."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.io_utils import load_stats, write_table_one_row_group_per_episode, write_stats

    for seg in segments:    # a segment is complete or refused before anything is written
        missing = [n for n in ("info.json", "tasks.parquet", "stats.json") if not (seg / META / n).is_file()]
        if not any((seg / META / "episodes").glob("*/*.parquet")):
            missing.append("episodes/*/*.parquet")
        if missing:
            raise UserError(f"{seg}: staged segment is incomplete, missing meta/{', meta/'.join(missing)}; "
                            "rerun the command to write it again")
    infos = [json.loads((s / META / "info.json").read_text()) for s in segments]
    first = infos[0]
    for seg, info in zip(segments[1:], infos[1:]):
        for field in ("fps", "robot_type", "codebase_version"):
            if info.get(field) != first.get(field):
                raise UserError(f"{seg}: {field} {info.get(field)!r} differs from {segments[0]}'s {first.get(field)!r}")
        if _features_without_video_info(info["features"]) != _features_without_video_info(first["features"]):
            raise UserError(f"{seg}: features differ from {segments[0]}'s")
    video_keys = [k for k, f in first["features"].items() if f["dtype"] == "video"]
    size = first["chunks_size"]
    data_files, episode_files = _Files(size), _Files(size)
    video_files = {k: _Files(size) for k in video_keys}
    task_index: dict[str, int] = {}
    episodes_so_far = frames_so_far = 0
    for seg in segments:
        tasks = pd.read_parquet(seg / META / "tasks.parquet")
        for task in tasks.index:
            task_index.setdefault(task, len(task_index))
        remap = np.zeros(len(tasks), np.int64)
        remap[tasks["task_index"].to_numpy()] = [task_index[t] for t in tasks.index]
        episodes = pd.concat([pd.read_parquet(p) for p in sorted((seg / META / "episodes").glob("*/*.parquet"))],
                             ignore_index=True)

        data_map = {}
        for src in sorted({(c, f) for c, f in zip(episodes["data/chunk_index"], episodes["data/file_index"])}):
            data_map[src] = dst = data_files.take()
            table = pq.read_table(seg / first["data_path"].format(chunk_index=src[0], file_index=src[1]))
            for name, shift in (("episode_index", episodes_so_far), ("index", frames_so_far)):
                column = table.column(name)
                table = table.set_column(table.schema.get_field_index(name), name,
                                         pc.add(column, pa.scalar(shift, column.type)))
            i = table.schema.get_field_index("task_index")
            table = table.set_column(i, "task_index", pa.array(remap[table.column(i).to_numpy()]))
            path = out / first["data_path"].format(chunk_index=dst[0], file_index=dst[1])
            path.parent.mkdir(parents=True, exist_ok=True)
            write_table_one_row_group_per_episode(table, path)   # schema (with HF features) kept
        episodes["data/chunk_index"], episodes["data/file_index"] = zip(
            *(data_map[(c, f)] for c, f in zip(episodes["data/chunk_index"], episodes["data/file_index"])))

        for key in video_keys:
            columns = [f"videos/{key}/chunk_index", f"videos/{key}/file_index"]
            video_map = {}
            for src in sorted({(c, f) for c, f in zip(*(episodes[c] for c in columns))}):
                video_map[src] = dst = video_files[key].take()
                _link(seg / first["video_path"].format(video_key=key, chunk_index=src[0], file_index=src[1]),
                      out / first["video_path"].format(video_key=key, chunk_index=dst[0], file_index=dst[1]))
            episodes[columns[0]], episodes[columns[1]] = zip(
                *(video_map[(c, f)] for c, f in zip(*(episodes[c] for c in columns))))

        for name, shift in (("episode_index", episodes_so_far), ("dataset_from_index", frames_so_far),
                            ("dataset_to_index", frames_so_far)):
            episodes[name] = episodes[name] + shift
        # per-episode stats of the bookkeeping columns: indices shift, task ids are relabelled
        for name, shift in (("episode_index", episodes_so_far), ("index", frames_so_far)):
            for stat in ("min", "max", "mean", *QUANTILES):
                if (col := f"stats/{name}/{stat}") in episodes:
                    episodes[col] = episodes[col].map(lambda v, s=shift: v + s)
        for stat in ("min", "max", "mean", "std", *QUANTILES):
            if (col := f"stats/task_index/{stat}") in episodes:
                episodes[col] = [_task_stats(np.array([task_index[t] for t in tasks_of], np.float64), like, stat)
                                 for like, tasks_of in zip(episodes[col], episodes["tasks"])]
        chunk, file = episode_files.take()
        episodes["meta/episodes/chunk_index"], episodes["meta/episodes/file_index"] = chunk, file
        path = out / META / "episodes" / f"chunk-{chunk:03d}" / f"file-{file:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        episodes.to_parquet(path, index=False)

        episodes_so_far += len(episodes)
        frames_so_far += int(episodes["length"].sum())

    info = dict(first, total_episodes=episodes_so_far, total_frames=frames_so_far, total_tasks=len(task_index),
                splits={"train": f"0:{episodes_so_far}"})
    outputs.write_text(out / META / "info.json", json.dumps(info, indent=4, ensure_ascii=False))   # as lerobot writes it
    pd.DataFrame({"task_index": list(task_index.values())},
                 index=pd.Index(list(task_index), name="task")).to_parquet(out / META / "tasks.parquet")
    write_stats(aggregate_stats([load_stats(s) for s in segments]), out)
