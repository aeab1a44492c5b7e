"""Image, video and statistics checks.

Per episode: degenerate (black, saturated, constant) frames, frozen cameras while the robot
moves, video frame counts and decode errors (reported by the dataset reader). Dataset
wide: constant dimensions (a normalisation divide-by-zero) and stats.json against the data,
from running sums (memory: a few vectors per feature).
"""
from __future__ import annotations

import numpy as np

from wp_data.core.episode import AlignedEpisode
from wp_data.validate.camera_sync import FROZEN_CAMERA
from wp_data.validate.evidence import Evidence
from wp_data.validate.findings import (Config, DatasetCheck, DatasetRun, Finding, capped, frame_runs, frames_at,
                                       register, register_check)

DEGENERATE = register("DEGENERATE_IMAGE", "warning", "episode",
                      "Black, saturated or constant images", black=8.0, saturated=247.0,
                      min_std=2.0)
VIDEO_LENGTH = register("VIDEO_LENGTH_MISMATCH", "error", "episode",
                        "Video frame count differs from the episode length", tol_frames=0)
DECODE = register("DECODE_ERROR", "error", "episode", "Video or episode data cannot be decoded")
CONSTANT = register("CONSTANT_DIM", "warning", "dataset",
                    "Dimension with zero spread (normalisation divides by zero)", min_std=1e-8)
VIDEO_MISMATCH = register("VIDEO_MISMATCH", "error", "episode",
                          "Decoded video is not the episode's (fingerprints or image stats disagree)")
STATS = register("STATS_MISMATCH", "error", "dataset", "stats.json disagrees with the data",
                 rel_tol=0.01)


@register_check("episode", order=40)
def check_images(ep: AlignedEpisode, cfg: Config, episode: str,
                 evidence: Evidence | None = None) -> list[Finding]:
    found: list[Finding] = []
    for key in ep.image_keys():
        frames = ep.features[key]
        if not len(frames):
            continue
        step = max(1, frames.shape[1] // 32)              # a ~32 px grid is enough for these stats
        small = frames[:, ::step, ::step].astype(np.float32)
        if cfg.enabled(DEGENERATE):
            found += capped(degenerate(small, frames, ep, cfg, episode, key, evidence))
        if cfg.enabled(FROZEN_CAMERA):
            found += capped(frozen(small, frames, ep, cfg, episode, key, evidence))
    return found


def degenerate(small, frames, ep, cfg: Config, episode: str, key: str,
               evidence: Evidence | None) -> list[Finding]:
    p = cfg.params(DEGENERATE)
    mean = small.mean(axis=(1, 2, 3))
    std = small.reshape(len(small), -1).std(axis=1)
    out = []
    for kind, mask, value, thr in (("black", mean < p["black"], mean, p["black"]),
                                   ("saturated", mean > p["saturated"], mean, p["saturated"]),
                                   ("constant", (std < p["min_std"]) & (mean >= p["black"])
                                    & (mean <= p["saturated"]), std, p["min_std"])):
        for a, b in frame_runs(mask):
            out.append(cfg.finding(DEGENERATE, f"{b - a + 1} {kind} frame(s)", episode=episode,
                                   stream=key, value=round(float(value[a]), 3), threshold=thr,
                                   **frames_at(ep, a, b)))
            if evidence is not None:
                evidence.add_thumb(f"{kind}: episode {episode} {key} frame {a}", frames[a])
    return sorted(out, key=lambda f: f.frame_start)


def frozen(small, frames, ep, cfg: Config, episode: str, key: str,
           evidence: Evidence | None) -> list[Finding]:
    """Unchanged images while the state moves: the camera (not the robot) stopped."""
    p = cfg.params(FROZEN_CAMERA)
    if len(small) < 3:
        return []
    same = np.abs(np.diff(small, axis=0)).mean(axis=(1, 2, 3)) <= p["pixel_tol"]
    state = ep.features.get("observation.state")
    min_frames = max(3, int(np.ceil(p["min_seconds"] * ep.fps)))
    out = []
    for a, b in frame_runs(same):
        a, b = a, b + 1                                   # frames a..b look the same
        if b - a + 1 < min_frames:
            continue
        if state is not None and state.ndim == 2:
            if np.ptp(state[a:b + 1].astype(np.float64), axis=0).max() < 1e-3:
                continue                                  # the robot is still too: not frozen
        out.append(cfg.finding(FROZEN_CAMERA, f"{b - a + 1} frames unchanged "
                               f"({(b - a + 1) / ep.fps:.2f} s) while the state moves",
                               episode=episode, stream=key, value=round((b - a + 1) / ep.fps, 6),
                               threshold=p["min_seconds"], **frames_at(ep, a, b)))
        if evidence is not None:
            evidence.add_thumb(f"frozen: episode {episode} {key} frames {a}-{b}", frames[a])
    return out


def video_problems(episode: str, length: int, video_frames: dict[str, int],
                   decode_errors: dict[str, str], cfg: Config) -> list[Finding]:
    """Findings from what the reader saw while decoding this episode's videos."""
    out = []
    for key, msg in decode_errors.items():
        if cfg.enabled(DECODE):
            out.append(cfg.finding(DECODE, msg, episode=episode, stream=key))
    tol = cfg.params(VIDEO_LENGTH)["tol_frames"]
    for key, n in video_frames.items():
        if key not in decode_errors and abs(n - length) > tol and cfg.enabled(VIDEO_LENGTH):
            out.append(cfg.finding(VIDEO_LENGTH, f"video has {n} frames for an episode of "
                                   f"{length}", episode=episode, stream=key, value=float(n),
                                   threshold=float(length), frame_start=min(n, length),
                                   frame_end=max(n, length) - 1))
    return out


class RunningStats:
    """min / max / mean / std per dimension over many episodes (Chan's parallel update)."""

    def __init__(self):
        self.n, self.mean, self.m2, self.min, self.max = 0, None, None, None, None

    def add(self, x: np.ndarray) -> None:
        x = x.reshape(len(x), -1).astype(np.float64)
        x = x[np.isfinite(x).all(axis=1)]
        if not len(x):
            return
        n, mean, m2 = len(x), x.mean(0), ((x - x.mean(0)) ** 2).sum(0)
        if self.mean is None:
            self.n, self.mean, self.m2, self.min, self.max = n, mean, m2, x.min(0), x.max(0)
            return
        if mean.shape != self.mean.shape:
            return                                        # ACTION_DIM_MISMATCH reports it
        d, total = mean - self.mean, self.n + n
        self.mean = self.mean + d * n / total
        self.m2 = self.m2 + m2 + d ** 2 * self.n * n / total
        self.n = total
        self.min, self.max = np.minimum(self.min, x.min(0)), np.maximum(self.max, x.max(0))

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.m2 / max(self.n, 1))


def constant_dims(running: dict[str, RunningStats], cfg: Config) -> list[Finding]:
    p = cfg.params(CONSTANT)
    out = []
    for key, rs in running.items():
        if rs.mean is None:
            continue
        for d in np.flatnonzero(rs.std < p["min_std"]):
            out.append(cfg.finding(CONSTANT, f"dim {d} is constant ({rs.mean[d]:.6g}) over "
                                   f"{rs.n} frames", stream=f"{key}[{d}]",
                                   value=float(rs.std[d]), threshold=p["min_std"]))
    return out


@register_check("dataset", order=40, check=CONSTANT)
class ConstantDims(DatasetCheck):
    def finish(self, run: DatasetRun | None = None) -> list[Finding]:
        return constant_dims(run.running, self.cfg)


@register_check("dataset", order=50, check=STATS)
class StatsMismatch(DatasetCheck):
    def finish(self, run: DatasetRun | None = None) -> list[Finding]:
        return stats_mismatch(run.running, run.declared, self.cfg)


def stats_mismatch(running: dict[str, RunningStats], stats: dict | None,
                   cfg: Config) -> list[Finding]:
    """Compare meta/stats.json with the data (numeric features only; LeRobot samples images)."""
    if stats is None:
        return []
    tol = cfg.params(STATS)["rel_tol"]
    out = []
    for key, rs in running.items():
        if rs.mean is None:
            continue
        if key not in stats:
            out.append(cfg.finding(STATS, "feature missing from stats.json", stream=key))
            continue
        scale = np.maximum(rs.std, np.maximum(rs.max - rs.min, 1e-6))
        for name, have in (("min", rs.min), ("max", rs.max), ("mean", rs.mean), ("std", rs.std)):
            want = stats[key].get(name)
            try:
                want = np.asarray(want, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                want = None
            if want is None or want.shape != have.shape:
                out.append(cfg.finding(STATS, f"stats.json {name} has shape "
                                       f"{None if want is None else want.shape}, data has {have.shape}",
                                       stream=key))
                continue
            if not np.isfinite(want).all():
                out.append(cfg.finding(STATS, f"stats.json {name} holds NaN/inf", stream=key))
                continue
            err = np.abs(want - have) / scale
            d = int(err.argmax())
            if err[d] > tol:
                out.append(cfg.finding(STATS, f"{name}[{d}] is {want[d]:.6g} in stats.json, "
                                       f"{have[d]:.6g} in the data", stream=key,
                                       value=round(float(want[d]), 6), threshold=round(float(have[d]), 6)))
    return out


def video_mismatch(ep: AlignedEpisode, keys: list[str], fingerprints: dict | None, episode_stats: dict,
                   cfg: Config, episode: str) -> list[Finding]:
    """Each video's decoded frames against the fingerprints / stats the dataset carries."""
    from wp_data.lerobot.fingerprints import video_lie
    out = []
    for key in keys:
        frames = ep.features.get(key)
        if frames is None or frames.ndim != 4 or not len(frames):
            continue
        lie = video_lie(frames, key, int(episode), fingerprints, episode_stats.get(key))
        if lie:
            out.append(cfg.finding(VIDEO_MISMATCH, lie, episode=episode, stream=key))
    return out
