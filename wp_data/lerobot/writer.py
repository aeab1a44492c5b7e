"""Write aligned episodes as a LeRobot v3.0 dataset, through lerobot's own API.

Episodes are written in segments: runs of consecutive episodes, each a LeRobot dataset in
a staging folder (LeRobotDataset.create -> add_frame -> save_episode -> finalize, with
lerobot's streaming video encoder, so frames never round-trip through PNG files), renamed
into place when complete. Segments are the unit of parallelism and of resume. `aggregate`
merges the segments in order (`dataset_merge`: their files numbered on, videos linked, not
re-encoded; stats incl. quantiles aggregated by lerobot) into a temp folder that is
renamed onto the output last, so the output never holds a half-written episode.
"""
from __future__ import annotations

import copy
import json
import logging
import os
import shutil
import time
from collections.abc import Iterable
from contextlib import contextmanager, redirect_stderr
from pathlib import Path

import numpy as np

from wp_data.core import outputs
from wp_data.lerobot import conventions
from wp_data.lerobot.stats import rewrite_exact_stats
from wp_data.core.errors import UserError
from wp_data.core.episode import AlignedEpisode
from wp_data.lerobot.fingerprints import write_fingerprints
from wp_data.core.offline import local_only

log = logging.getLogger(__name__)

STAGED_REPO = "wp_data/staged"
ENCODER_BACKLOG = 32    # frames per camera queued for the encoder before add_frame waits
VIDEO_CODECS = ("libsvtav1", "h264", "hevc")
X26X_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow")


def video_encoder(settings: dict | None = None):
    """lerobot's RGB encoder config from `settings` (vcodec, preset, crf, g); absent keys keep
    LeRobot's defaults (libsvtav1, preset 12, crf 30, g 2). Bad values are a UserError."""
    from lerobot.configs.video import RGBEncoderConfig
    settings = {k: v for k, v in (settings or {}).items() if v is not None}
    if settings.get("vcodec", "libsvtav1") not in VIDEO_CODECS:
        raise UserError(f"--vcodec {settings['vcodec']!r}: expected one of {', '.join(VIDEO_CODECS)}")
    # lerobot range-checks libsvtav1's presets only; libx264/x265 would fail in the encoder thread
    if settings.get("vcodec") in ("h264", "hevc") and settings.get("preset", "medium") not in X26X_PRESETS:
        raise UserError(f"--preset {settings['preset']!r} for {settings['vcodec']}: expected one of "
                        f"{', '.join(X26X_PRESETS)}")
    if settings.get("vcodec") == "hevc":   # x265 prints its own info lines to stderr, past libav's level
        settings.setdefault("extra_options", {"x265-params": "log-level=error"})
    try:
        return RGBEncoderConfig(**settings)
    except (ValueError, TypeError) as e:   # lerobot checks each option against the codec
        raise UserError(f"video encoder settings {settings}: {e}") from None


def lerobot_features(ep: AlignedEpisode, use_videos: bool = True) -> dict:
    """LeRobot feature specs from an episode's arrays (images -> video/image, depth -> a depth
    video, vectors -> float32)."""
    features = {}
    depth = ep.provenance.get("depth") or {}
    for key, arr in ep.features.items():
        if key in depth:
            if not use_videos:
                raise UserError(f"{ep.label}: depth feature {key} needs video (lossless HEVC): set video: true")
            features[key] = {"dtype": "video", "shape": tuple(arr.shape[1:]),
                             "names": ["height", "width", "channels"], "info": {"is_depth_map": True}}
        elif arr.ndim == 4 and arr.dtype == np.uint8:
            features[key] = {"dtype": "video" if use_videos else "image", "shape": tuple(arr.shape[1:]),
                             "names": ["height", "width", "channels"]}
        elif arr.ndim in (1, 2):
            dim = 1 if arr.ndim == 1 else arr.shape[1]
            names = ep.names.get(key) or [f"{key.rsplit('.', 1)[-1]}_{i}" for i in range(dim)]
            if len(names) != dim:
                raise UserError(f"{ep.label}: feature {key} has {dim} dims but {len(names)} names")
            features[key] = {"dtype": "float32", "shape": (dim,), "names": list(names)}
        else:
            raise UserError(f"{ep.label}: feature {key} has unsupported shape {arr.shape} dtype {arr.dtype}")
    return features


def lerobot_fps(fps: float) -> int:
    if abs(fps - round(fps)) > 1e-6 or fps <= 0:
        raise UserError(f"LeRobot datasets need an integer fps > 0, got {fps}")
    return int(round(fps))


@contextmanager
def _quiet_lerobot():
    # lerobot logs each aggregation step and draws its own tqdm bars, and libav chats about
    # moov atoms; the progress a user sees is ours. Our folders are local: never the Hub.
    import av
    logger = logging.getLogger("lerobot")
    level = logger.level
    logger.setLevel(logging.WARNING)
    # lerobot restores libav's own stderr callback after each video; its level must be set natively
    av.logging.set_libav_level(av.logging.ERROR)
    try:
        with local_only(), open(os.devnull, "w") as devnull, redirect_stderr(devnull):
            yield
    finally:
        logger.setLevel(level)


def _embed_only_images(dataset):
    """lerobot's `embed_images`, skipped for a table without image columns: it maps the
    episode row by row through HF `datasets` (seconds per episode) to embed nothing."""
    import datasets
    from lerobot.datasets.io_utils import embed_images
    if any(isinstance(f, datasets.Image) for f in dataset.features.values()):
        return embed_images(dataset)
    return dataset


STATS_GRID_PX = 64


def _stats_grid(img: np.ndarray, target_size: int = 150, max_size_threshold: int = 300) -> np.ndarray:
    """lerobot's `auto_downsample_height_width`, down to a <= 64 px grid (CHW in, CHW out).

    lerobot's streaming encoder updates the image stats (histograms for the quantiles) with
    every full frame below 300 px: 5 ms of CPU per 224 px frame, more than encoding it. Its
    own non-streaming path samples images too, and our validate checks image stats on a 32
    px grid; a 64 px grid costs a sixteenth."""
    step = -(-max(img.shape[1:]) // STATS_GRID_PX)
    return img[:, ::step, ::step] if step > 1 else img


def _lighten_lerobot() -> None:
    # both are looked up by name when a writer or encoder thread runs, so patching the
    # module attribute reaches them; no other lerobot behaviour changes
    import lerobot.datasets.compute_stats as lerobot_stats
    import lerobot.datasets.dataset_writer as lerobot_writer
    lerobot_writer.embed_images = _embed_only_images
    lerobot_stats.auto_downsample_height_width = _stats_grid


def _depth_encoder(ep: AlignedEpisode):
    """lerobot's depth encoder (12-bit codes, lossless HEVC Main 12) for the episode's depth
    range; None without depth features. lerobot has one for all depth features."""
    ranges = {tuple(r.values()) for r in (ep.provenance.get("depth") or {}).values()}
    if not ranges:
        return None
    if len(ranges) > 1:
        raise UserError(f"{ep.label}: depth features with different ranges {sorted(ranges)}: lerobot has one "
                        f"depth encoder per dataset")
    from lerobot.configs import DepthEncoderConfig
    (depth_min, depth_max, use_log), = ranges
    return DepthEncoderConfig(depth_min=depth_min, depth_max=depth_max, use_log=use_log)


class SegmentWriter:
    """Writes consecutive episodes into one LeRobot dataset folder, renamed into place on close.

    A segment is the unit of parallelism and of resume: lerobot's metadata loading costs
    seconds per dataset, so aggregating one dataset per episode would not scale.
    """

    def __init__(self, dest: Path, use_videos: bool = True, robot_type: str | None = None,
                 encoder: dict | None = None, conventions: dict | None = None):
        self.dest, self.use_videos, self.robot_type = Path(dest), use_videos, robot_type
        self.encoder = encoder   # video encoder settings (see `video_encoder`); a plain dict crosses processes
        # a profile's `wp_data` block (partial, see lerobot.conventions), over the source's own
        self.conventions, self._source_conventions = conventions, None
        self.tmp = self.dest.with_name(self.dest.name + ".tmp")
        self.features: dict | None = None
        self.episodes = 0
        self._ds = None
        self._depth: dict = {}

    def _open(self, ep: AlignedEpisode) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        _lighten_lerobot()
        shutil.rmtree(self.tmp, ignore_errors=True)
        self.features = lerobot_features(ep, self.use_videos)
        has_video = any(f["dtype"] == "video" for f in self.features.values())
        self.fps = lerobot_fps(ep.fps)
        # a LeRobot source's robot_type and conventions carry over when the profile names none
        self.robot_type = self.robot_type or ep.provenance.get("robot_type")
        self._source_conventions = ep.provenance.get("conventions")
        depth_encoder = _depth_encoder(ep)
        self._depth = ep.provenance.get("depth") or {}
        with _quiet_lerobot():
            # lerobot's streaming encoder DROPS a frame when its queue stays full for 0.1 s;
            # we feed from memory faster than AV1 encodes, so the queue must be unbounded (0).
            # a copy: lerobot records each depth feature's unit into the dict it is given
            self._ds = LeRobotDataset.create(STAGED_REPO, fps=self.fps, features=copy.deepcopy(self.features),
                                             root=self.tmp, robot_type=self.robot_type,
                                             use_videos=self.use_videos, streaming_encoding=has_video,
                                             encoder_queue_maxsize=0, depth_encoder=depth_encoder,
                                             rgb_encoder=video_encoder(self.encoder))

    def add(self, ep: AlignedEpisode) -> None:
        """Append one episode; refuses one whose features or fps differ from the first's."""
        if ep.length == 0:
            raise UserError(f"{ep.label}: empty episode, nothing to write")
        if self._ds is None:
            self._open(ep)
        else:
            features = lerobot_features(ep, self.use_videos)
            if features != self.features or lerobot_fps(ep.fps) != self.fps:
                diff = {k: (self.features.get(k, {}).get("shape"), features.get(k, {}).get("shape"))
                        for k in set(features) | set(self.features) if features.get(k) != self.features.get(k)}
                raise UserError(f"{ep.label}: features differ from the dataset's first episode "
                                f"(feature: (expected shape, got)): {diff}" if diff else
                                f"{ep.label}: fps {ep.fps} differs from the dataset's {self.fps}")
        depth = ep.provenance.get("depth") or {}
        if depth and depth != self._depth:
            raise UserError(f"{ep.label}: depth range {depth} differs from the dataset's first episode {self._depth}")
        arrays = {k: (v if v.dtype == np.uint8 or k in depth else v.astype(np.float32, copy=False).reshape(len(v), -1))
                  for k, v in ep.features.items()}
        with _quiet_lerobot():
            try:
                for t in range(ep.length):
                    frame = {k: v[t] for k, v in arrays.items()}
                    frame["task"] = ep.task
                    self._wait_for_encoder()
                    self._ds.add_frame(frame)
                self._ds.save_episode()
            except (ValueError, TypeError) as e:  # lerobot's frame validation
                self._ds.clear_episode_buffer()
                raise UserError(f"{ep.label}: lerobot refused a frame: {e}") from None
        self.episodes += 1

    def _wait_for_encoder(self) -> None:
        """Hold the next frame while a camera's encoder is ENCODER_BACKLOG frames behind.

        lerobot's streaming encoder copies each frame into a queue that must be unbounded
        (a full queue drops frames), so when reading outpaces AV1 a second copy of the whole
        episode piles up there. Waiting here bounds it without dropping anything: the encoder
        is the pace-setter anyway."""
        encoder = getattr(getattr(self._ds, "writer", None), "_streaming_encoder", None)
        queues = getattr(encoder, "_frame_queues", None) or {}
        threads = getattr(encoder, "_threads", None) or {}
        # a dead encoder thread never drains its queue: add_frame then raises lerobot's error
        while any(q.qsize() > ENCODER_BACKLOG and threads.get(k) is not None and threads[k].is_alive()
                  for k, q in queues.items()):
            time.sleep(0.002)

    def close(self) -> bool:
        """Finalize and rename into place; False (and nothing on disk) when no episode was added."""
        if self._ds is None:
            return False
        with _quiet_lerobot():
            self._ds.finalize()
        info = json.loads((self.tmp / "meta" / "info.json").read_text())
        if declared := conventions.for_written(info, self.conventions, self._source_conventions):
            conventions.write(self.tmp, declared)   # the merge keeps the first segment's info.json
        # a segment lives in the ingest's staging: published whole, fsynced later with the dataset
        with outputs.staged_dir(self.dest, "ingest segment", staging=self.tmp, fsync=False):
            _check_video_lengths(self.tmp)
        return True


def _check_video_lengths(root: Path) -> None:
    """Every video holds exactly as many frames as the episodes it stores (a dropped frame
    would shift every later timestamp of the file)."""
    import av
    import pyarrow.parquet as pq
    rows = pq.read_table(next((root / "meta" / "episodes").glob("*/*.parquet"))).to_pylist()
    frames = sum(r["length"] for r in rows)
    for key_dir in sorted(p for p in (root / "videos").glob("*") if p.is_dir()):
        packets = 0
        for video in sorted(key_dir.rglob("*.mp4")):
            with av.open(str(video)) as container:
                packets += sum(1 for p in container.demux(video=0) if p.size)
        if packets != frames:
            raise RuntimeError(f"{key_dir}: the encoder wrote {packets} frames for {frames} episode frames")


def aggregate(staged: list[Path], out: Path, extra_files: dict[str, str] | None = None,
              command: str = "ingest") -> Path:
    """Merge staged datasets (in this order) into a temp folder and publish it at `out`.

    The caller has claimed `out` (`outputs.claim_output`); the staging is removed on error.
    """
    from wp_data.lerobot.merge import merge_segments

    if not staged:
        raise UserError(f"{out}: no episodes to write (all quarantined or filtered out)")
    with outputs.staged_dir(out, command) as tmp:
        if len(staged) == 1:  # already a complete dataset
            os.replace(staged[0], tmp)
        else:
            merge_segments(staged, tmp)
        rewrite_exact_stats(tmp)   # lerobot's float32 std cancels (see dataset_stats)
        write_fingerprints(tmp)    # first/last frame per episode: a swapped video is caught
        for name, text in (extra_files or {}).items():
            outputs.write_text(tmp / name, text)
    return out


def staging_dir(out: Path) -> Path:
    """Where staged episodes live: beside the output, so the final rename never crosses it."""
    return outputs.staging_name(out, "wp_staging")


def write_dataset(episodes: Iterable[AlignedEpisode], out: str | Path, use_videos: bool = True,
                  robot_type: str | None = None, overwrite: bool = False) -> Path:
    """Write episodes (in order) as a LeRobot v3.0 dataset at `out`; returns `out`.

    The simple library entry point (no filters, no resume); `wp-data ingest` adds those.
    `out` follows the output rule of `wp_data.core.outputs`.
    """
    with outputs.claim_output(out, "ingest", overwrite=overwrite) as out:
        staging = staging_dir(out)
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        with outputs.scratch(staging):
            writer = SegmentWriter(staging / "segment_000000", use_videos, robot_type)
            for ep in episodes:
                writer.add(ep)
            aggregate([writer.dest] if writer.close() else [], out)
    return out
