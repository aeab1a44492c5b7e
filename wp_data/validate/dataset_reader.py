"""Stream a LeRobot dataset (v3.0, v2.0/v2.1) episode by episode for validation.

Memory stays bounded by one episode: parquet is read in row batches and cut at episode
boundaries, videos are decoded sequentially with PyAV (episodes are laid out in order in
the concatenated v3.0 files, so no seeking). Decode problems become data for the checks
(`decode_errors`, `video_frames`) instead of exceptions: one bad file must not hide the
rest of the report.
"""
from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from wp_data.errors import UserError
from wp_data.model import AlignedEpisode

_DEFAULT_KEYS = {"timestamp", "frame_index", "episode_index", "index", "task_index"}


@dataclass
class EpisodePlan:
    index: int
    length: int
    tasks: list[str]
    data_file: Path
    videos: dict[str, tuple[Path, float, float]] = field(default_factory=dict)  # from/to s


@dataclass
class DatasetEpisode:
    index: int
    length: int                  # from the episode metadata
    episode: AlignedEpisode
    timestamps: np.ndarray
    video_frames: dict[str, int] = field(default_factory=dict)
    decode_errors: dict[str, str] = field(default_factory=dict)


def is_lerobot_dataset(path: Path) -> bool:
    return (Path(path) / "meta" / "info.json").is_file()


class LeRobotReader:
    """Opens the metadata eagerly (errors exit 2) and streams episodes lazily."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        try:
            self.info = json.loads(info_path.read_text())
            self.fps = float(self.info["fps"])
            self.features: dict = self.info["features"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise UserError(f"{info_path}: not a readable LeRobot info.json: {e}") from None
        self.version = str(self.info.get("codebase_version", "?"))
        self.video_keys = [k for k, f in self.features.items() if f.get("dtype") == "video"]
        self.image_keys = [k for k, f in self.features.items() if f.get("dtype") == "image"]
        self.stats = self._read_json(self.root / "meta" / "stats.json")
        try:
            self.plans = self._plans_v3() if self.version.startswith("v3") else self._plans_v2()
        except (OSError, KeyError, ValueError, pa.ArrowException) as e:
            raise UserError(f"{self.root}: cannot read the {self.version} episode metadata: "
                            f"{type(e).__name__}: {e}") from None
        self.total_frames = sum(p.length for p in self.plans)

    @staticmethod
    def _read_json(path: Path):
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as e:
            raise UserError(f"{path}: unreadable JSON: {e}") from None

    def _plans_v3(self) -> list[EpisodePlan]:
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise UserError(f"{self.root}/meta/episodes: no episode metadata parquet files")
        plans = []
        for f in files:
            names = pq.read_schema(f).names
            table = pq.read_table(f, columns=[n for n in names if not n.startswith("stats/")])
            for row in table.to_pylist():
                data = self.info["data_path"].format(chunk_index=row["data/chunk_index"],
                                                     file_index=row["data/file_index"])
                videos = {}
                for key in self.video_keys:
                    path = self.info["video_path"].format(
                        video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                        file_index=row[f"videos/{key}/file_index"])
                    videos[key] = (self.root / path, float(row[f"videos/{key}/from_timestamp"]),
                                   float(row[f"videos/{key}/to_timestamp"]))
                plans.append(EpisodePlan(int(row["episode_index"]), int(row["length"]),
                                         list(row.get("tasks") or []), self.root / data, videos))
        return sorted(plans, key=lambda p: p.index)

    def _plans_v2(self) -> list[EpisodePlan]:
        lines = (self.root / "meta" / "episodes.jsonl").read_text().splitlines()
        size = int(self.info.get("chunks_size", 1000))
        plans = []
        for line in filter(str.strip, lines):
            row = json.loads(line)
            i, n = int(row["episode_index"]), int(row["length"])
            fmt = dict(episode_chunk=i // size, episode_index=i)
            videos = {k: (self.root / self.info["video_path"].format(video_key=k, **fmt), 0.0,
                          n / self.fps) for k in self.video_keys}
            plans.append(EpisodePlan(i, n, list(row.get("tasks") or []),
                                     self.root / self.info["data_path"].format(**fmt), videos))
        return sorted(plans, key=lambda p: p.index)

    def episodes(self) -> Iterator[DatasetEpisode]:
        videos = {k: VideoCursor(k) for k in self.video_keys}
        try:
            for plan, table, error in self._episode_tables():
                yield self._episode(plan, table, error, videos)
        finally:
            for v in videos.values():
                v.close()

    def _episode_tables(self) -> Iterator[tuple[EpisodePlan, pa.Table | None, str]]:
        """Each plan with its rows; reads each data file once, in row batches."""
        by_file: dict[Path, list[EpisodePlan]] = {}
        for p in self.plans:
            by_file.setdefault(p.data_file, []).append(p)
        cols = [k for k, f in self.features.items() if f.get("dtype") != "video"]
        for path, wanted in by_file.items():
            got: dict[int, pa.Table] = {}
            try:
                pf = pq.ParquetFile(path)
                present = [c for c in cols if c in pf.schema_arrow.names]
                pending: pa.Table | None = None
                for batch in pf.iter_batches(batch_size=2048, columns=present):
                    t = pa.Table.from_batches([batch])
                    pending = t if pending is None else pa.concat_tables([pending, t])
                    ep = pending.column("episode_index").to_numpy()
                    done = np.flatnonzero(ep != ep[-1])   # rows before the last episode's start
                    if len(done):
                        cut = int(done[-1]) + 1
                        self._split(pending.slice(0, cut), got)
                        pending = pending.slice(cut)
                    while wanted and wanted[0].index in got:
                        plan = wanted.pop(0)
                        yield plan, got.pop(plan.index), ""
                if pending is not None:
                    self._split(pending, got)
            except (OSError, pa.ArrowException) as e:
                for plan in wanted:
                    yield plan, None, f"{path}: {type(e).__name__}: {e}"
                continue
            for plan in wanted:
                t = got.pop(plan.index, None)
                yield plan, t, "" if t is not None else f"{path}: no rows for episode {plan.index}"

    @staticmethod
    def _split(table: pa.Table, into: dict[int, pa.Table]) -> None:
        ep = table.column("episode_index").to_numpy()
        for i in np.unique(ep):
            rows = np.flatnonzero(ep == i)
            into[int(i)] = table.slice(int(rows[0]), int(rows[-1] - rows[0] + 1))

    def _episode(self, plan: EpisodePlan, table: pa.Table | None, error: str,
                 videos: dict[str, "VideoCursor"]) -> DatasetEpisode:
        features: dict[str, np.ndarray] = {}
        errors: dict[str, str] = {}
        timestamps = np.arange(plan.length) / self.fps
        if table is None:
            errors["data"] = error
        else:
            for name in table.column_names:
                if name in _DEFAULT_KEYS and name != "timestamp":
                    continue
                try:
                    arr = _column(table.column(name), self.features[name].get("dtype"))
                except (ValueError, OSError, pa.ArrowException) as e:
                    errors[name] = f"{plan.data_file}: column {name}: {e}"
                    continue
                if name == "timestamp":
                    timestamps = arr.reshape(-1).astype(np.float64)
                else:
                    features[name] = arr
        frames = {}
        for key, (path, t0, t1) in plan.videos.items():
            arr, err = videos[key].read(path, t0, t1, self.fps)
            if err:
                errors[key] = err
            else:
                features[key], frames[key] = arr, len(arr)
        ep = AlignedEpisode(fps=self.fps, features=features,
                            task=plan.tasks[0] if plan.tasks else "", source=str(self.root),
                            source_episode=str(plan.index),
                            names={k: f["names"] for k, f in self.features.items()
                                   if isinstance(f.get("names"), list) and k in features})
        return DatasetEpisode(plan.index, plan.length, ep, timestamps, frames, errors)


def _column(col: pa.ChunkedArray, dtype: str | None) -> np.ndarray:
    col = col.combine_chunks()
    if dtype == "image":                                # struct {bytes, path}: PNG/JPEG bytes
        from PIL import Image
        return np.stack([np.asarray(Image.open(io.BytesIO(v["bytes"])).convert("RGB"))
                         for v in col.to_pylist()])
    if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type):
        flat = col.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(col), -1).astype(np.float32)
    return col.to_numpy(zero_copy_only=False)


class VideoCursor:
    """Sequential PyAV decoding of one video key across episodes (v3.0 concatenates them)."""

    def __init__(self, key: str):
        self.key = key
        self.path: Path | None = None
        self.container = None
        self.frames = None
        self.pending = None           # a decoded frame that belongs to the next episode
        self.broken = ""

    def close(self) -> None:
        if self.container is not None:
            self.container.close()
        self.container = self.frames = self.pending = None

    def _open(self, path: Path) -> None:
        import av
        self.close()
        self.path, self.broken = path, ""
        try:
            self.container = av.open(str(path))
            stream = self.container.streams.video[0]
            stream.thread_type = "AUTO"
            self.frames = self.container.decode(stream)
        except (OSError, av.FFmpegError, IndexError) as e:
            self.broken = f"{path}: cannot open video: {e}"

    def read(self, path: Path, t0: float, t1: float, fps: float) -> tuple[np.ndarray | None, str]:
        """Frames with t0 <= time < t1 (half a frame of slack), decoded in file order."""
        import av
        if path != self.path:
            self._open(path)
        if self.broken:
            return None, self.broken
        half = 0.5 / fps
        out = []
        try:
            while True:
                frame = self.pending or next(self.frames, None)
                self.pending = None
                if frame is None:
                    break
                t = float(frame.time) if frame.time is not None else 0.0
                if t < t0 - half:
                    continue                                   # before this episode
                if t >= t1 - half:
                    self.pending = frame                      # the next episode's first frame
                    break
                out.append(frame.to_ndarray(format="rgb24"))
        except (av.FFmpegError, OSError, ValueError) as e:
            self.broken = f"{path}: decode failed after {len(out)} frame(s) of this episode: {e}"
            return None, self.broken
        if not out:
            return np.zeros((0, 1, 1, 3), np.uint8), ""
        return np.stack(out), ""
