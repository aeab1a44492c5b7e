"""`open_dataset`: how every stage opens a LeRobot dataset, verified.

A dataset can pass the reader's structural checks and still lie: cameras' videos swapped
(same length), a NaN in a state row, stats.json from another version of the data. Each
stage used to catch a different subset. Opening through `open_dataset` checks, once:

- paths: info.json's `data_path` / `video_path` resolve inside the dataset (the reader
  refuses the rest at open), and every data and video file they name exists;
- shapes: each numeric feature's values per row are its info.json shape (the reader's
  `_shape_problem`, which validate reports as DECODE_ERROR);
- finite: every float feature (state, action, timestamp, ...) of every row holds no
  NaN/Inf; these two read the parquet columns of the numeric features only, never an image;
- stats: meta/stats.json's min/max/mean of the float features against those rows. Every
  stage computes its own statistics from the data (shards build, `wam train`), so a
  difference is said, not refused;
- fingerprints (`meta/wp_frames.json`, written at ingest): per episode and video camera,
  FRAMES_PER_CAMERA of the frames whose thumbnails were stored, drawn with
  `numpy.random.default_rng([seed, episode])` (the same frames for every camera of the
  episode), decoded by the reader and compared with the stored thumbnail of that camera
  and of the other cameras. Off its own thumbnail by more than THUMB_TOL is a mismatch;
  nearer another camera's than its own (by SWAP_MARGIN, or at all beyond THUMB_TOL), a
  swap naming that camera. No fingerprints (a
  dataset we did not ingest): "not present, not checked", not refused.

The cost: one read of the numeric parquet columns, and FRAMES_PER_CAMERA decoded frames
per camera and episode (a stage then decodes every frame).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from wp_data.core.errors import UserError
from wp_data.lerobot import fingerprints as fp
from wp_data.lerobot.reader import DatasetReader, column_array
from wp_data.core.episode import SourceError

FRAMES_PER_CAMERA = 3
# nearer another camera's thumbnail than its own by this much (0..255) is a swap even within
# THUMB_TOL: an honest frame is 0 from its own (the same decoder), two similar cameras are not
SWAP_MARGIN = 1.0
STATS_RTOL, STATS_ATOL = 1e-3, 1e-4      # as shards build's stats note
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Problem:
    """One thing the data does not hold that its metadata claims."""
    check: str        # paths | shapes | finite | fingerprints
    feature: str
    episode: int | None
    frame: int | None
    message: str
    other: str | None = None     # fingerprints: the camera whose frames these are (a swap)

    def line(self, root: Path) -> str:
        """`dataset ROOT: episode E: FEATURE, frame F: message` (the form shards build used)."""
        episode = f"episode {self.episode}: " if self.episode is not None else ""
        frame = f", frame {self.frame}" if self.frame is not None else ""
        return f"dataset {root}: {episode}{self.feature}{frame}: {self.message}"


@dataclass
class Verification:
    """What `verify_dataset` checked (check -> what was done) and the problems it found."""
    root: Path
    checked: dict[str, str] = field(default_factory=dict)
    problems: list[Problem] = field(default_factory=list)

    def summary(self) -> list[str]:
        return [f"{check}: {what}" for check, what in self.checked.items()]

    def refuse(self) -> None:
        """UserError (exit 2) with the first problem in one line, when there is one."""
        if self.problems:
            more = len(self.problems) - 1
            tail = f" ({more} more; wp-data validate {self.root} lists them)" if more else ""
            raise UserError(self.problems[0].line(self.root) + tail)


def open_dataset(path: str | Path, verify: bool = True, episodes: list[int] | None = None,
                 seed: int = 0) -> DatasetReader:
    """Open the dataset at `path`; with `verify`, refuse it (UserError, exit 2, one line
    naming dataset, feature, episode and frame) when `verify_dataset` finds a problem in
    `episodes` (default: all). verify=False: a worker whose driver verified the dataset."""
    reader = DatasetReader(path)
    if verify:
        try:
            result = verify_dataset(reader, episodes, seed)
        except BaseException:
            reader.close()
            raise
        if result.problems:
            reader.close()
        result.refuse()
        for line in result.summary():
            log.info("%s: %s", reader.root, line)
    return reader


# episodes whose frames are decoded against their fingerprints when a stage opens a whole
# dataset: a swap of camera folders shows in every episode, and 16 x 3 frames a camera keep the
# open of a 1,700-episode LIBERO suite at seconds, not minutes (validate checks all it validates)
FINGERPRINT_EPISODES = 16


def verify_dataset(reader: DatasetReader, episodes: list[int] | None = None, seed: int = 0) -> Verification:
    """Every check of the module docstring on `episodes` (default: all; the fingerprints then
    on a seeded sample of FINGERPRINT_EPISODES of them); problems as data (validate reports them
    as findings). SourceError only where the reader cannot go on."""
    eps = reader.episodes if episodes is None else [reader.meta(e).index for e in episodes]
    out = Verification(reader.root)
    _files(reader, eps, out)
    columns = _rows(reader, eps, out)
    _stats(reader, columns, eps, out)
    sample = eps
    if episodes is None and len(eps) > FINGERPRINT_EPISODES:
        sample = sorted(np.random.default_rng(seed).choice(eps, FINGERPRINT_EPISODES, replace=False).tolist())
    _fingerprints(reader, sample, seed, out)
    if sample is not eps:
        out.checked["fingerprints sample"] = f"{len(sample)} of {len(eps)} episodes (seeded)"
    return out


# ---------------------------------------------------------------------- the checks

def _files(reader: DatasetReader, eps: list[int], out: Verification) -> None:
    missing = [(ep, key, p) for ep in eps for key, p in [("data", reader.meta(ep).data_file),
                                                          *((k, v[0]) for k, v in reader.meta(ep).videos.items())]
               if not p.is_file()]
    for ep, key, p in missing[:1]:       # the reader names the rest as each stage reaches them
        out.problems.append(Problem("paths", key, ep, None, f"{p.relative_to(reader.root)} is missing"
                                    + (f" ({len(missing) - 1} more files)" if len(missing) > 1 else "")))
    out.checked["paths"] = "inside the dataset (info.json templates)" + \
        (f"; {len(missing)} files missing" if missing else "; every data and video file present")


def _numeric(reader: DatasetReader) -> list[str]:
    return [k for k, f in reader.features.items()
            if f.get("dtype") not in ("video", "image", "string") and k != "episode_index"]


def _rows(reader: DatasetReader, eps: list[int], out: Verification) -> dict[str, list[np.ndarray]]:
    """Shapes and finite values, file by file; returns the float features' rows (for stats)."""
    keys, wanted = _numeric(reader), set(eps)
    floats = [k for k in keys if str(reader.features[k].get("dtype", "")).startswith("float")]
    columns: dict[str, list[np.ndarray]] = {k: [] for k in floats}
    bad_shape: set[str] = set()
    unreadable = 0
    for path in sorted({reader.meta(ep).data_file for ep in eps}):
        if not path.is_file():
            continue                               # a paths problem already
        try:
            names = set(pq.read_schema(path).names)
            table = pq.read_table(path, columns=[c for c in ("episode_index", *keys) if c in names])
        except (OSError, pa.ArrowException):
            table = None
        if table is None or "episode_index" not in table.column_names:
            unreadable += 1                        # the reader names it where a stage (or validate) reads it
            continue
        ep_of_row = table.column("episode_index").to_numpy()
        table = table.filter(pa.array(np.isin(ep_of_row, list(wanted))))
        ep_of_row = table.column("episode_index").to_numpy()
        frame_of_row = (table.column("frame_index").to_numpy() if "frame_index" in table.column_names
                        else np.zeros(len(ep_of_row), np.int64))
        rel = path.relative_to(reader.root)
        if (shape := reader._shape_problem(table)) is not None and shape[0] not in bad_shape:
            key, message = shape
            bad_shape.add(key)
            row = _first_wrong_width(table.column(key), int(np.prod(reader.features[key]["shape"])))
            out.problems.append(Problem("shapes", key, int(ep_of_row[row]), int(frame_of_row[row]),
                                        f"{message} ({rel})"))
        for key in floats:
            if key not in table.column_names or key in bad_shape:
                continue
            values = column_array(table.column(key)).astype(np.float64).reshape(table.num_rows, -1)
            columns[key].append(values)
            bad = ~np.isfinite(values)
            if bad.any():
                rows = np.flatnonzero(bad.any(axis=1))
                r, d = int(rows[0]), int(np.flatnonzero(bad[rows[0]])[0])
                out.problems.append(Problem("finite", key, int(ep_of_row[r]), int(frame_of_row[r]),
                                            f"value {values[r, d]} at [{d}]: {int(bad.sum())} non-finite values "
                                            f"(NaN/Inf) in {len(rows)} frames of {rel}"))
    out.checked["shapes"] = f"{len(keys)} numeric features against info.json" + \
        (f"; {len(bad_shape)} differ" if bad_shape else "") + \
        (f"; {unreadable} data files unreadable, not checked" if unreadable else "")
    n_bad = sum(p.check == "finite" for p in out.problems)
    out.checked["finite"] = f"{len(floats)} float features of every row" + \
        (f"; non-finite values in {n_bad} (feature, file)" if n_bad else "; all finite")
    return columns


def _first_wrong_width(col: pa.ChunkedArray, want: int) -> int:
    """The first row whose values per frame are not `want` (a flat list column), else row 0."""
    import pyarrow.compute as pc
    if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
        wrong = np.flatnonzero(lengths != want)
        return int(wrong[0]) if wrong.size else 0
    return 0


def _stats(reader: DatasetReader, columns: dict[str, list[np.ndarray]], eps: list[int], out: Verification) -> None:
    stats = reader.stats
    if stats is None:
        out.checked["stats"] = "no meta/stats.json; every stage computes its own statistics"
        return
    if len(eps) != len(reader.episodes):
        out.checked["stats"] = "not compared: meta/stats.json covers every episode, not these"
        return
    differ = []
    for key, parts in columns.items():
        if not parts or key not in stats:
            continue
        x = np.concatenate(parts)
        x = x[np.isfinite(x).all(axis=1)]
        for name, have in (("min", x.min(0)), ("max", x.max(0)), ("mean", x.mean(0))) if len(x) else ():
            want = np.asarray(stats[key].get(name, []), np.float64).reshape(-1)
            if want.shape != have.shape or not np.allclose(want, have, rtol=STATS_RTOL, atol=STATS_ATOL):
                differ.append(f"{key} {name}")
    out.checked["stats"] = ((f"meta/stats.json differs from the data ({', '.join(differ)})" if differ
                             else "meta/stats.json agrees with the data (min, max, mean)")
                            + "; every stage computes its own statistics")


def _fingerprints(reader: DatasetReader, eps: list[int], seed: int, out: Verification) -> None:
    stored = fp.read_fingerprints(reader.root)
    if not reader.video_keys:
        out.checked["fingerprints"] = "no video features"
        return
    if stored is None:
        out.checked["fingerprints"] = "not present, not checked"
        return
    checked = unlisted = undecoded = 0
    for ep in eps:
        length = reader.length(ep)
        thumbs = {}
        for key in reader.video_keys:
            entry = (stored.get(key) or {}).get(str(ep))
            if entry is None:
                continue
            try:
                thumbs[key] = fp.thumbnails(entry, length)
            except ValueError as e:
                out.problems.append(Problem("fingerprints", key, ep, None, f"{fp.FINGERPRINTS}: {e}"))
        unlisted += len(reader.video_keys) - len(thumbs)
        if not thumbs:
            continue
        common = sorted(set.intersection(*(set(t) for t in thumbs.values())))
        rng = np.random.default_rng([seed, ep])
        picked = sorted(rng.choice(common, min(FRAMES_PER_CAMERA, len(common)), replace=False).tolist())
        for key, own in thumbs.items():
            if not reader.meta(ep).videos[key][0].is_file():
                continue                              # a paths problem already
            try:
                frames = [(k, reader.frames(ep, key, k, k + 1)[0]) for k in picked]
            except SourceError:
                undecoded += 1                        # the stage's own decode names it
                continue
            checked += 1
            problem = next((p for k, f in frames if (p := _compare(f, key, ep, k, thumbs))), None)
            if problem is not None:                   # one per camera and episode
                out.problems.append(problem)
    n_bad = sum(p.check == "fingerprints" for p in out.problems)
    what = f"{checked} (camera, episode) pairs, {FRAMES_PER_CAMERA} frames each (seed {seed})"
    what += f"; {n_bad} differ" if n_bad else "; all match"
    what += f"; {unlisted} pairs have none, not checked" if unlisted else ""
    out.checked["fingerprints"] = what + (f"; {undecoded} pairs cannot be decoded, not checked" if undecoded else "")


def _compare(frame: np.ndarray, key: str, ep: int, k: int, thumbs: dict[str, dict[int, np.ndarray]]) -> Problem | None:
    """None when frame k of camera `key` matches its own thumbnail; else a mismatch, or a swap
    when it is nearer another camera's thumbnail of frame k than its own."""
    own = fp.thumb_difference(frame, thumbs[key][k])
    others = {other: fp.thumb_difference(frame, t[k]) for other, t in thumbs.items() if other != key and k in t}
    nearest = min(others, key=others.get, default=None)
    swapped = nearest is not None and others[nearest] < own - SWAP_MARGIN
    if own <= fp.THUMB_TOL and not swapped:
        return None
    if swapped or (nearest is not None and others[nearest] < own):
        return Problem("fingerprints", key, ep, k,
                       f"the video holds {nearest}'s frames, not this camera's (cameras swapped?): mean |difference| "
                       f"{others[nearest]:.1f} of 255 from {nearest}'s fingerprint, {own:.1f} from its own "
                       f"in {fp.FINGERPRINTS}", other=nearest)
    return Problem("fingerprints", key, ep, k,
                   f"the decoded frame differs from its fingerprint in {fp.FINGERPRINTS} (mean |difference| "
                   f"{own:.1f} of 255 > {fp.THUMB_TOL:g}): the video does not hold this episode's frames")
