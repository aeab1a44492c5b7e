"""A LeRobot dataset (v3.0, v2.0/v2.1) episode by episode, as the validation checks see it.

Reading is `wp_data.lerobot.reader` (the one reader, and its frame-boundary rule). Here,
problems in an episode's data or videos become data for the checks (`decode_errors`,
`video_frames`) instead of exceptions: one bad file must not hide the rest of the report.
Metadata that cannot be read is an error (exit 2). Memory stays bounded by one episode
and one data file; consecutive episodes of a concatenated v3.0 video decode without seeking.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa

from wp_data.lerobot.reader import DEFAULT_KEYS, DatasetReader, column_array, image_cells
from wp_data.model import AlignedEpisode, SourceError


@dataclass
class DatasetEpisode:
    index: int
    length: int                  # from the episode metadata
    episode: AlignedEpisode
    timestamps: np.ndarray
    video_frames: dict[str, int] = field(default_factory=dict)
    decode_errors: dict[str, str] = field(default_factory=dict)


class LeRobotReader:
    """Opens the metadata eagerly (errors exit 2) and streams episodes lazily."""

    def __init__(self, root: str | Path):
        self.reader = DatasetReader(root)
        self.root, self.fps, self.version = self.reader.root, self.reader.fps, str(self.reader.version)
        self.info, self.features, self.video_keys = self.reader.info, self.reader.features, self.reader.video_keys
        self.stats = self.reader.stats
        self.plans = [self.reader.meta(e) for e in self.reader.episodes]
        self.total_frames = self.reader.total_frames

    def episodes(self) -> Iterator[DatasetEpisode]:
        try:
            for meta in self.plans:
                yield self.episode(meta.index)
        finally:
            self.reader.close()

    def episode(self, ep: int) -> DatasetEpisode:
        meta = self.reader.meta(ep)
        features: dict[str, np.ndarray] = {}
        errors: dict[str, str] = {}
        timestamps = np.arange(meta.length) / self.fps
        try:
            table = self.reader.table(ep, strict=False)
        except SourceError as e:
            table, errors["data"] = None, str(e)
        if table is not None and table.num_rows == 0:
            table, errors["data"] = None, f"{meta.data_file}: no rows for episode {ep}"
        for name in table.column_names if table is not None else []:
            if name in DEFAULT_KEYS and name != "timestamp":
                continue
            try:
                if self.features.get(name, {}).get("dtype") == "image":
                    arr = image_cells(table.column(name).to_pylist(), name, meta.data_file, str(ep))
                else:
                    arr = column_array(table.column(name))
                    arr = arr.astype(np.float32) if arr.ndim == 2 else arr
            except (ValueError, OSError, SourceError, pa.ArrowException) as e:
                errors[name] = f"{meta.data_file}: column {name}: {e}"
                continue
            if name == "timestamp":
                timestamps = arr.reshape(-1).astype(np.float64)
            else:
                features[name] = arr
        frames = {}
        for key in self.reader.video_keys:
            try:
                features[key] = self.reader.frames(ep, key, strict=False)
                frames[key] = len(features[key])
            except SourceError as e:
                errors[key] = str(e)
        episode = AlignedEpisode(fps=self.fps, features=features, task=meta.tasks[0] if meta.tasks else "",
                                 source=str(self.root), source_episode=str(ep),
                                 names={k: f["names"] for k, f in self.features.items()
                                        if isinstance(f.get("names"), list) and k in features})
        return DatasetEpisode(ep, meta.length, episode, timestamps, frames, errors)
