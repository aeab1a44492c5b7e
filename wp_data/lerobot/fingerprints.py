"""What a LeRobot dataset's metadata claims, checked against its data.

Two lies pass every structural check: an `info.json` fps that is not the data's rate, and a
video replaced by another recording's with fitting frame counts. So:

- timestamps against fps: frame i must sit at from + i/fps; a drift beyond one frame
  period means fps (or the timestamps) lie, and every video seek would land elsewhere;
- frame fingerprints: our writer records, per episode and video key, a 16x16 thumbnail of
  up to STORED_FRAMES evenly spaced decoded frames (`meta/wp_frames.json`: "first" and
  "last", the frames between under "frames" by frame index; files written before that
  hold first and last only). Readers compare the frames they decode with them:
  `video_lie` the first and the last, `wp_data.lerobot.open` a seeded sample, against its
  own camera's thumbnails and the other cameras' (a swap). A dataset written elsewhere has
  no fingerprints: then the decoded frames' per-channel mean is compared with the
  episode's own image stats, which catches a replacement whose colours differ, not one of
  the same scene.
"""
from __future__ import annotations

import base64
import json
from functools import lru_cache
from pathlib import Path

import numpy as np

FINGERPRINTS = "meta/wp_frames.json"
THUMB = 16
THUMB_TOL = 4.0        # mean |difference| of two thumbnails, 0..255 (the same video: 0)
STORED_FRAMES = 6      # thumbnails per episode and video key, first and last among them
MEAN_TOL = 0.1         # per-channel mean, 0..1 scale: lerobot samples frames for image stats


def fps_drift(timestamps_s: np.ndarray, fps: float) -> tuple[int, float] | None:
    """(frame, drift in s) of the first frame further than one frame period from from + i/fps."""
    ts = np.asarray(timestamps_s, np.float64).reshape(-1)
    if len(ts) < 2 or fps <= 0:
        return None
    drift = ts - ts[0] - np.arange(len(ts)) / fps
    beyond = np.flatnonzero(np.abs(drift) > 1.0 / fps + 1e-6)
    return (int(beyond[0]), float(drift[beyond[0]])) if beyond.size else None


def fps_lie(timestamps_s: np.ndarray, fps: float) -> str | None:
    """A message when the timestamps disagree with `fps` beyond a frame."""
    hit = fps_drift(timestamps_s, fps)
    if hit is None:
        return None
    k, d = hit
    ts = np.asarray(timestamps_s, np.float64).reshape(-1)
    rate = (len(ts) - 1) / (ts[-1] - ts[0]) if ts[-1] > ts[0] else float("nan")
    return (f"frame {k} is at {ts[k]:.6f}s, {d * 1e3:+.1f} ms from frame_index / fps (info.json fps {fps:g}; "
            f"the timestamps step at {rate:.2f} Hz)")


def thumbnail(frame: np.ndarray) -> np.ndarray:
    """16x16x3 uint8 area average: a fingerprint robust to re-encoding noise."""
    import cv2
    return cv2.resize(np.ascontiguousarray(frame), (THUMB, THUMB), interpolation=cv2.INTER_AREA)


def fingerprints_of(frames: np.ndarray) -> dict[str, str]:
    """First and last frame thumbnails, base64 of their uint8 bytes."""
    return {which: base64.b64encode(thumbnail(f).tobytes()).decode()
            for which, f in (("first", frames[0]), ("last", frames[-1]))}


def _thumb(text: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(text), np.uint8).reshape(THUMB, THUMB, 3)


def thumb_difference(frame: np.ndarray, thumb: np.ndarray) -> float:
    """Mean |difference| (0..255) of a decoded frame's thumbnail and a stored one."""
    return float(np.abs(thumbnail(frame).astype(np.int16) - thumb.astype(np.int16)).mean())


def stored_frames(length: int) -> list[int]:
    """The frame indices whose thumbnails the writer keeps for an episode of `length` frames."""
    return sorted({int(round(x)) for x in np.linspace(0, length - 1, min(STORED_FRAMES, length))})


def thumbnails(entry: dict, length: int) -> dict[int, np.ndarray]:
    """frame index -> stored thumbnail of one episode's entry in meta/wp_frames.json.
    ValueError when the entry cannot be read."""
    try:
        texts = {0: entry["first"], length - 1: entry["last"],
                 **{int(k): v for k, v in (entry.get("frames") or {}).items()}}
        return {k: _thumb(v) for k, v in texts.items()}
    except (KeyError, TypeError, AttributeError, ValueError) as e:
        raise ValueError(f"unreadable fingerprint entry: {type(e).__name__}: {e}") from None


def read_fingerprints(root: str | Path) -> dict | None:
    """meta/wp_frames.json (None when absent), read once per version of the file."""
    path = Path(root) / FINGERPRINTS
    try:
        return _read_cached(str(path), path.stat().st_mtime_ns)
    except (OSError, ValueError):
        return None


@lru_cache(maxsize=4)
def _read_cached(path: str, mtime_ns: int) -> dict:
    return json.loads(Path(path).read_text())


def video_lie(frames: np.ndarray, key: str, episode: int, fingerprints: dict | None,
              episode_stats: dict | None) -> str | None:
    """A message when decoded `frames` [T, H, W, 3] are not the episode's video."""
    want = (fingerprints or {}).get(key, {}).get(str(episode))
    if want is not None:
        for which, frame in (("first", frames[0]), ("last", frames[-1])):
            try:
                _thumb(want[which])
            except (KeyError, TypeError, ValueError):
                return f"{FINGERPRINTS}: the {which}-frame fingerprint of this video is unreadable"
            diff = float(np.abs(thumbnail(frame).astype(np.int16) - _thumb(want[which]).astype(np.int16)).mean())
            if diff > THUMB_TOL:
                return (f"the {which} decoded frame differs from its fingerprint in {FINGERPRINTS} "
                        f"(mean |difference| {diff:.1f} of 255 > {THUMB_TOL:g}): the video does not hold this "
                        "episode's frames (replaced by another recording's, or misplaced by lying timestamps)")
        return None
    mean = (episode_stats or {}).get("mean")
    if mean is None:
        return None
    want_mean = np.asarray(mean, np.float64).reshape(-1)
    have = frames.reshape(-1, frames.shape[-1]).mean(0) / 255.0
    if want_mean.shape != have.shape:
        return None
    c = int(np.abs(have - want_mean).argmax())
    if abs(have[c] - want_mean[c]) > MEAN_TOL:
        return (f"decoded frames have channel {c} mean {have[c]:.3f}, the episode's stats say {want_mean[c]:.3f}: "
                "the video is not this episode's")
    return None


def episode_image_stats(root: str | Path, info: dict) -> dict[int, dict[str, dict]]:
    """episode_index -> video/image key -> that episode's stats (v3.0 meta/episodes, v2.1
    meta/episodes_stats.jsonl); empty when the dataset has none."""
    root = Path(root)
    keys = [k for k, f in info["features"].items() if f.get("dtype") in ("video", "image")]
    out: dict[int, dict[str, dict]] = {}
    try:
        if str(info.get("codebase_version", "")).startswith("v3"):
            import pyarrow.parquet as pq
            for f in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
                names = set(pq.read_schema(f).names)
                cols = [f"stats/{k}/mean" for k in keys if f"stats/{k}/mean" in names]
                for r in pq.read_table(f, columns=["episode_index", *cols]).to_pylist():
                    out[int(r["episode_index"])] = {c.split("/")[1]: {"mean": r[c]} for c in cols}
        elif (root / "meta" / "episodes_stats.jsonl").exists():
            for line in (root / "meta" / "episodes_stats.jsonl").read_text().splitlines():
                if line.strip():
                    r = json.loads(line)
                    out[int(r["episode_index"])] = {k: v for k, v in (r.get("stats") or {}).items() if k in keys}
    except (OSError, ValueError, KeyError, TypeError, ImportError):
        return {}
    return out


def write_fingerprints(root: str | Path) -> None:
    """Thumbnail each episode's `stored_frames` of every video, decoded by the dataset reader
    (the frames every stage sees); write meta/wp_frames.json."""
    from wp_data.core import outputs
    from wp_data.lerobot.reader import DatasetReader
    root = Path(root)
    out: dict[str, dict] = {}
    with DatasetReader(root) as reader:
        for key in reader.video_keys:
            for ep in reader.episodes:
                frames = {k: reader.frames(ep, key, k, k + 1)[0] for k in stored_frames(reader.length(ep))}
                last = max(frames)
                entry = fingerprints_of(np.stack([frames[0], frames[last]]))
                entry["frames"] = {str(k): base64.b64encode(thumbnail(f).tobytes()).decode()
                                   for k, f in frames.items() if k not in (0, last)}
                out.setdefault(key, {})[str(ep)] = entry
    if out:
        outputs.write_json(root / FINGERPRINTS, out, indent=None)
