"""Read a LeRobot dataset (codebase v3.0, and v2.0/v2.1), the twin of dataset_writer.py.

`DatasetReader(root)` serves the episodes' metadata, tasks, stats, per-episode tables and
vectors, camera frames by episode, key and frame range, whole episodes as validation sees
them (`episode`, problems as data) and which camera feeds which WAM view (`view_keys`).
Every stage that reads a dataset (ingest from LeRobot, validate, the WAM stages, the prior
cache, shards) reads it here, so they all see the same frames.

The two versions differ only in where things are: v3.0 rows in `meta/episodes/*.parquet`
locate each episode inside shared data parquet and mp4 files (`from_timestamp` /
`to_timestamp` per video); v2.x has one parquet and one mp4 per episode, listed in
`meta/episodes.jsonl`. After `_episodes_v3` / `_episodes_v2` everything is one code path.

Frame-boundary rule (one rule, for every reader of every version): in a video file, the
episode's frame k is the frame presented nearest to `from_s + k / fps`, within half a
frame. So the episode's frames are those with presentation time t in
`[from_s - 0.5/fps, to_s - 0.5/fps)` (v2.x: from_s = 0 and the span runs to the end of the
file), in presentation order. Frames without a pts cannot be placed and are skipped, as
lerobot skips them. For timestamps on the fps grid this picks the frame LeRobotDataset
picks (the nearest to `from_timestamp + timestamp`, tolerance 1e-4 s), and it still places
frames whose container rounded the concatenation offset by less than half a frame.

Decoding is PyAV, front to back from the nearest keyframe; an open file and the frame that
ended the previous read are kept, so consecutive episodes of a concatenated v3.0 file are
decoded without seeking. (torchcodec, lerobot's faster decoder, does not load on the
machines this is built on; PyAV is the one decode path.)
"""
from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from wp_data.embodiments import view_names
from wp_data.core.errors import UserError
from wp_data.core.episode import AlignedEpisode, SourceError

SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")
DEFAULT_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
# Decoding forward through a gap this short is cheaper than a seek (which re-decodes a GOP).
_NO_SEEK_GAP_S = 1.0
# Videos kept open: a few per camera is plenty; v2.x has one file per episode and camera.
_OPEN_VIDEOS = 8
# Dataset keys tried for each WAM view when none is given: the simulated robots' camera names
# and aliases (LIBERO sim / IPEC LeRobot names, wp_data/embodiments/), then the view's own name.
VIEW_KEYS = {view: [f"observation.images.{n}" for n in dict.fromkeys([*names, view])]
             for view, names in view_names().items()}


@dataclass
class EpisodeMeta:
    """One episode: length, tasks, its data parquet and, per video key, (file, from_s, to_s)."""
    index: int
    length: int
    tasks: list[str]
    data_file: Path
    videos: dict[str, tuple[Path, float, float | None]] = field(default_factory=dict)


@dataclass
class DatasetEpisode:
    """One whole episode as the validation checks see it: what could be read, and what not."""
    index: int
    length: int                  # from the episode metadata
    episode: AlignedEpisode
    timestamps: np.ndarray
    video_frames: dict[str, int] = field(default_factory=dict)      # camera -> frames decoded
    decode_errors: dict[str, str] = field(default_factory=dict)     # column or camera -> error


class DatasetReader:
    """A LeRobot dataset opened read-only; metadata is read and cross-checked at open.

    Errors are `SourceError`s (exit 2) naming the file, key and episode. A reader keeps
    one data file and a few videos open: use one reader per thread, and `close()` it (or
    use it as a context manager) when done.
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        try:
            self.info: dict = json.loads(info_path.read_text())
            self.fps = float(self.info["fps"])
            self.features: dict = self.info["features"]
        except FileNotFoundError:
            raise SourceError("not a LeRobot dataset (no meta/info.json)", file=str(info_path)) from None
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise SourceError(f"cannot read: {type(e).__name__}: {e}", file=str(info_path)) from None
        self.version = self.info.get("codebase_version")
        if self.version not in SUPPORTED_VERSIONS:
            raise SourceError(f"unknown codebase_version {self.version!r}; supported: "
                              f"{', '.join(SUPPORTED_VERSIONS)}", file=str(info_path))
        self.video_keys = [k for k, f in self.features.items() if f.get("dtype") == "video"]
        self.image_keys = [k for k, f in self.features.items() if f.get("dtype") == "image"]
        try:
            metas, self.tasks = self._episodes_v3() if self.version == "v3.0" else self._episodes_v2()
        except (KeyError, ValueError, TypeError, IndexError) as e:
            raise SourceError(f"cannot read the {self.version} episode metadata: {type(e).__name__}: {e}",
                              file=str(self.root / "meta")) from None
        self._meta = {f.index: f for f in sorted(metas, key=lambda f: f.index)}
        if len(self._meta) != len(metas):
            raise SourceError("duplicate episode_index values in the episodes metadata", file=str(self.root / "meta"))
        self.total_frames = sum(f.length for f in metas)
        for key, have in (("total_frames", self.total_frames), ("total_episodes", len(metas))):
            if self.info.get(key) is not None and self.info[key] != have:
                raise SourceError(f"meta/info.json says {key}={self.info[key]} but the episodes metadata "
                                  f"gives {have}", file=str(info_path))
        self._table: tuple[Path, pa.Table, np.ndarray] | None = None    # the last data file read
        self._rows: tuple[int, pa.Table] | None = None                  # the last episode's rows
        self._bad_shape: tuple[str, str] | None = None   # the last data file's: (feature, message)
        self._videos: dict[Path, _VideoFile] = {}

    # ------------------------------------------------------------------ metadata

    def _episodes_v3(self) -> tuple[list[EpisodeMeta], dict[int, str]]:
        meta = self.root / "meta"
        paths = sorted((meta / "episodes").glob("chunk-*/file-*.parquet"))
        if not paths:
            raise SourceError("no episode metadata parquet files", file=str(meta / "episodes"))
        metas = []
        for p in paths:
            for row in _parquet(p, without_prefix="stats/").to_pylist():
                videos = {k: (self._path("video_path", video_key=k, chunk_index=row[f"videos/{k}/chunk_index"],
                                         file_index=row[f"videos/{k}/file_index"]),
                              float(row[f"videos/{k}/from_timestamp"]), float(row[f"videos/{k}/to_timestamp"]))
                          for k in self.video_keys}
                data = self._path("data_path", chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
                metas.append(EpisodeMeta(int(row["episode_index"]), int(row["length"]),
                                         [str(t) for t in row.get("tasks") or []], data, videos))
        table = _parquet(meta / "tasks.parquet").to_pandas()
        tasks = {int(i): str(t) for t, i in zip(table.index, table["task_index"])}
        return metas, tasks

    def _episodes_v2(self) -> tuple[list[EpisodeMeta], dict[int, str]]:
        size = int(self.info.get("chunks_size", 1000))
        metas = []
        for row in _jsonl(self.root / "meta" / "episodes.jsonl"):
            i = int(row["episode_index"])
            where = dict(episode_chunk=i // size, episode_index=i)
            videos = {k: (self._path("video_path", video_key=k, **where), 0.0, None) for k in self.video_keys}
            metas.append(EpisodeMeta(i, int(row["length"]), [str(t) for t in row.get("tasks") or []],
                                     self._path("data_path", **where), videos))
        tasks = {int(r["task_index"]): str(r["task"]) for r in _jsonl(self.root / "meta" / "tasks.jsonl")}
        return metas, tasks

    def _path(self, key: str, **fields) -> Path:
        """info.json's `key` template filled in: a path inside the dataset, or a SourceError (an
        absolute or `../` template would read another dataset's files as this one's)."""
        rel = os.path.normpath(str(self.info[key]).format(**fields))
        if os.path.isabs(rel) or rel == ".." or rel.startswith(".." + os.sep):
            raise SourceError(f"{key} {self.info[key]!r} leads outside the dataset ({rel}); "
                              "paths in info.json are relative to the dataset folder",
                              file=str(self.root / "meta" / "info.json"))
        return self.root / rel

    @property
    def episodes(self) -> list[int]:
        """Episode indices, ascending."""
        return list(self._meta)

    def meta(self, ep: int) -> EpisodeMeta:
        try:
            return self._meta[int(ep)]
        except KeyError:
            shown = ", ".join(map(str, self.episodes[:5])) + (" ..." if len(self._meta) > 5 else "")
            raise SourceError(f"no episode {ep} (episodes: {shown})", file=str(self.root)) from None

    def length(self, ep: int) -> int:
        return self.meta(ep).length

    def lengths(self) -> dict[int, int]:
        """episode_index -> length, ascending."""
        return {i: f.length for i, f in self._meta.items()}

    def task(self, ep: int) -> str:
        """The episode's (first) task string: from the episode metadata, else its first row's task_index."""
        f = self.meta(ep)
        if f.tasks:
            return f.tasks[0]
        table = self.table(ep, strict=False)
        if "task_index" in table.column_names and table.num_rows:
            return self.tasks.get(int(table.column("task_index")[0].as_py()), "")
        return ""

    @property
    def stats(self) -> dict | None:
        """meta/stats.json, or None when the dataset has none."""
        path = self.root / "meta" / "stats.json"
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as e:
            raise SourceError(f"unreadable JSON: {e}", file=str(path)) from None

    def data_files(self) -> list[Path]:
        """Every data parquet file, sorted."""
        return sorted({f.data_file for f in self._meta.values()})

    # ------------------------------------------------------------------ tables and vectors

    def table(self, ep: int, strict: bool = True) -> pa.Table:
        """The episode's data rows, in file order (the order LeRobotDataset indexes them).

        strict: the rows must match the metadata (every non-video feature a column of the
        width its info.json shape declares, `length` rows, timestamps non-negative and
        increasing); otherwise SourceError. Validation reads with strict=False, because it
        reports those problems as findings.
        """
        f = self.meta(ep)
        if self._table is None or self._table[0] != f.data_file:
            table = _parquet(f.data_file, episode=str(ep))
            if "episode_index" not in table.column_names:
                raise SourceError("no episode_index column", file=str(f.data_file), episode=str(ep))
            self._table = (f.data_file, table, table.column("episode_index").to_numpy())
            self._rows = None
            self._bad_shape = self._shape_problem(table)
        if self._rows is None or self._rows[0] != f.index:     # vectors() of one episode reuse it
            _, table, episode_of_row = self._table
            self._rows = (f.index, table.filter(pa.array(episode_of_row == f.index)))
        table = self._rows[1]
        if strict:
            self._check_rows(f, table)
        return table

    def _check_rows(self, f: EpisodeMeta, table: pa.Table) -> None:
        where = dict(file=str(f.data_file), episode=str(f.index))
        missing = [k for k, s in self.features.items() if s.get("dtype") != "video" and k not in table.column_names]
        if missing:
            raise SourceError(f"columns {missing} listed in meta/info.json are missing", **where)
        if self._bad_shape is not None:      # a stage sized by info.json would crash on these rows
            key, message = self._bad_shape
            raise SourceError(message, topic=key, **where)
        if table.num_rows != f.length:
            raise SourceError(f"metadata says {f.length} frames but the data file holds {table.num_rows}", **where)
        ts = table.column("timestamp").to_numpy() if "timestamp" in table.column_names else np.zeros(0)
        if len(ts) and (ts[0] < 0 or (np.diff(ts) <= 0).any()):   # lerobot seeks video frames by these
            k = 0 if ts[0] < 0 else int(np.flatnonzero(np.diff(ts) <= 0)[0]) + 1
            raise SourceError(f"timestamps negative or not increasing at frame {k} ({ts[k]:.6f}s)",
                              topic="timestamp", **where)

    def _shape_problem(self, table: pa.Table) -> tuple[str, str] | None:
        """(feature, message) for the first numeric feature of a data file whose values per
        row differ from its info.json shape, else None."""
        for key, spec in self.features.items():
            shape = spec.get("shape")
            if (spec.get("dtype") in ("video", "image", "string") or not shape or not table.num_rows
                    or key not in table.column_names):
                continue
            want = int(np.prod(shape))
            have = _row_widths(table.column(key))
            if have != {want}:
                got = " or ".join(f"[{w}]" for w in sorted(have))
                return key, (f"meta/info.json declares shape {list(shape)} ({want} values per frame) "
                             f"but the data file holds {got} per frame")
        return None

    def vectors(self, ep: int, key: str) -> np.ndarray:
        """A numeric feature of one episode as float32 [T, D]."""
        table = self.table(ep)
        if key not in table.column_names:
            raise SourceError(f"no feature {key!r} (has {sorted(self.features)})", file=str(self.root),
                              topic=key, episode=str(ep))
        return column_array(table.column(key)).astype(np.float32).reshape(table.num_rows, -1)

    def timestamps(self, ep: int) -> np.ndarray:
        """The episode's timestamp column (float64 s), or frame_index / fps when there is none."""
        table = self.table(ep, strict=False)
        if "timestamp" in table.column_names:
            return column_array(table.column("timestamp")).reshape(-1).astype(np.float64)
        return np.arange(self.length(ep)) / self.fps

    # ------------------------------------------------------------------ frames

    def frames(self, ep: int, key: str, start: int = 0, stop: int | None = None,
               strict: bool = True) -> np.ndarray:
        """Frames [start, stop) of camera `key` of an episode, uint8 [n, H, W, 3].

        Video features follow the module's frame-boundary rule; image features decode the
        PNG/JPEG bytes of the rows. strict: exactly stop - start frames, else SourceError;
        strict=False returns what the rule finds (validation counts them).
        """
        f = self.meta(ep)
        stop = f.length if stop is None else min(stop, f.length)
        spec = self.features.get(key)
        if spec is None or spec.get("dtype") not in ("video", "image"):
            raise SourceError(f"no camera feature {key!r} (has {self.video_keys + self.image_keys})",
                              file=str(self.root), topic=key, episode=str(ep))
        if spec["dtype"] == "image":
            cells = self.table(ep, strict=strict).column(key).slice(start, max(0, stop - start)).to_pylist()
            return image_cells(cells, key, f.data_file, str(ep))
        path, t0, t1 = f.videos[key]
        lo = t0 + start / self.fps
        if stop < f.length:
            hi = t0 + stop / self.fps
        else:
            hi = t1                # v2.x: None, the file is the episode, to its end
        where = dict(file=str(path), topic=key, episode=str(ep), time_ns=int(lo * 1e9))
        if not path.is_file():
            raise SourceError("video file missing", **where)
        video = self._videos.pop(path, None) or _VideoFile(path)
        self._videos[path] = video                       # most recently used last
        while len(self._videos) > _OPEN_VIDEOS:
            self._videos.pop(next(iter(self._videos))).close()
        out = video.read(lo, hi, 0.5 / self.fps, where)
        if strict and len(out) != stop - start:
            raise SourceError(f"video holds {len(out)} frames for frames {start}..{stop - 1} of this episode, "
                              f"metadata says {stop - start}", **where)
        return out

    # ------------------------------------------------------------------ whole episodes

    def episode(self, ep: int) -> DatasetEpisode:
        """Every column and camera of one episode, read leniently: a problem in its data or
        videos becomes `decode_errors` / `video_frames` (validation reports them as findings,
        one bad file must not hide the rest); unreadable metadata still raises."""
        meta = self.meta(ep)
        features: dict[str, np.ndarray] = {}
        errors: dict[str, str] = {}
        timestamps = np.arange(meta.length) / self.fps
        try:
            table = self.table(ep, strict=False)
        except SourceError as e:
            table, errors["data"] = None, str(e)
        if table is not None and table.num_rows == 0:
            table, errors["data"] = None, f"{meta.data_file}: no rows for episode {ep}"
        if table is not None and self._bad_shape is not None:   # what the strict readers refuse
            key, message = self._bad_shape
            errors[key] = f"{meta.data_file}: {key}: {message}"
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
        for key in self.video_keys:
            try:
                features[key] = self.frames(ep, key, strict=False)
                frames[key] = len(features[key])
            except SourceError as e:
                errors[key] = str(e)
        episode = AlignedEpisode(fps=self.fps, features=features, task=meta.tasks[0] if meta.tasks else "",
                                 source=str(self.root), source_episode=str(ep),
                                 names={k: f["names"] for k, f in self.features.items()
                                        if isinstance(f.get("names"), list) and k in features})
        return DatasetEpisode(ep, meta.length, episode, timestamps, frames, errors)

    def read_episodes(self, indices: Iterable[int] | None = None) -> Iterator[DatasetEpisode]:
        """`episode(i)` for each of `indices` (default: all), in order; closes the files after."""
        try:
            for ep in self.episodes if indices is None else indices:
                yield self.episode(ep)
        finally:
            self.close()

    def view_keys(self, mapping: dict[str, str] | None, views: list[str]) -> dict[str, str]:
        """WAM view -> dataset image key, from `mapping` or the usual names (VIEW_KEYS)."""
        images = self.video_keys + self.image_keys
        out = {}
        for view in views:
            key = (mapping or {}).get(view) or next((k for k in VIEW_KEYS.get(view, []) if k in images), None)
            if key not in images:
                raise UserError(f"{self.root}: no image feature for WAM view {view!r} (have {images}); "
                                f"pass --view {view}=KEY")
            out[view] = key
        return out

    def close(self) -> None:
        for v in self._videos.values():
            v.close()
        self._videos.clear()
        self._table = self._rows = None

    def __enter__(self) -> DatasetReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _VideoFile:
    """One open video; reads time windows in order, continuing where the last one ended."""

    def __init__(self, path: Path):
        self.path = path
        self.container = self.frames = None
        self.position: float | None = None    # every frame before this time has been consumed
        self.pending = None                   # the first frame at or after `position`

    def close(self) -> None:
        if self.container is not None:
            self.container.close()
        self.container = self.frames = self.pending = self.position = None

    def read(self, t0: float, t1: float | None, half: float, where: dict) -> np.ndarray:
        """Frames with t0 - half <= time < t1 - half (t1 None: to the end), as uint8 [n, H, W, 3]."""
        import av
        lo, hi = t0 - half, (None if t1 is None else t1 - half)
        out: list[np.ndarray] = []
        try:
            if self.container is None:
                self.container = av.open(str(self.path))
                self.container.streams.video[0].thread_type = "AUTO"
            stream = self.container.streams.video[0]
            if self.position is None or not self.position <= lo < self.position + _NO_SEEK_GAP_S:
                self.container.seek(max(0, int(lo / stream.time_base)), stream=stream, backward=True)
                self.frames, self.pending = self.container.decode(stream), None
            while True:
                frame = self.pending if self.pending is not None else next(self.frames, None)
                self.pending = None
                if frame is None:
                    break
                if frame.pts is None:
                    continue
                t = float(frame.pts * stream.time_base)
                if t < lo:
                    continue
                if hi is not None and t >= hi:
                    self.pending = frame          # the next window's first frame
                    break
                out.append(frame.to_ndarray(format="rgb24"))
        except (av.FFmpegError, OSError, IndexError, ValueError) as e:
            self.close()
            raise SourceError(f"cannot decode video after {len(out)} frame(s): {type(e).__name__}: {e}",
                              **where) from None
        self.position = hi
        if not out:
            return np.zeros((0, 0, 0, 3), np.uint8)
        return np.stack(out)


# ---------------------------------------------------------------------- cells and files

def column_array(col: pa.ChunkedArray) -> np.ndarray:
    """A parquet column as numpy: list columns stacked to [T, D], scalars as [T]."""
    col = col.combine_chunks()
    if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type):
        flat = col.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(col), -1)
    return col.to_numpy(zero_copy_only=False)


def _row_widths(col: pa.ChunkedArray) -> set[int]:
    """The distinct numbers of values per row of a column (scalars: 1; nested lists multiply)."""
    t = col.type
    if pa.types.is_fixed_size_list(t):
        inner = _row_widths(pa.chunked_array([c.flatten() for c in col.chunks], t.value_type))
        return {t.list_size * w for w in inner} if len(inner) == 1 else inner
    if pa.types.is_list(t) or pa.types.is_large_list(t):
        import pyarrow.compute as pc
        lengths = {int(n) for n in pc.unique(pc.list_value_length(col)).to_pylist() if n is not None}
        inner = _row_widths(pa.chunked_array([c.flatten() for c in col.chunks], t.value_type))
        return {n * w for n in lengths for w in inner} if len(inner) == 1 else inner
    return {1}


def image_cells(cells: list, key: str, path: Path, episode: str) -> np.ndarray:
    """Image-feature cells ({bytes, path} structs of PNG/JPEG) as uint8 [T, H, W, 3]."""
    from PIL import Image
    out = []
    for cell in cells:
        data = cell.get("bytes") if isinstance(cell, dict) else None
        if not data:
            raise SourceError("image cell holds no bytes", file=str(path), topic=key, episode=episode)
        out.append(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))
    return np.stack(out) if out else np.zeros((0, 0, 0, 3), np.uint8)


def _parquet(path: Path, episode: str = "", without_prefix: str | None = None) -> pa.Table:
    try:
        if without_prefix:
            names = pq.read_schema(path).names
            return pq.read_table(path, columns=[n for n in names if not n.startswith(without_prefix)])
        return pq.read_table(path)
    except FileNotFoundError:
        raise SourceError("missing", file=str(path), episode=episode) from None
    except (OSError, pa.ArrowException) as e:
        raise SourceError(f"cannot read parquet: {e}", file=str(path), episode=episode) from None


def _jsonl(path: Path) -> list[dict]:
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except (OSError, json.JSONDecodeError) as e:
        raise SourceError(f"cannot read: {e}", file=str(path)) from None


def is_dataset(path: str | Path) -> bool:
    """True when `path` is a folder holding meta/info.json (a LeRobot dataset of any version)."""
    return (Path(path) / "meta" / "info.json").is_file()
