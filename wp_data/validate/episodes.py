"""Episode and label checks, and the dataset-wide checks that need every episode.

Per-episode checks run as each episode streams past; `DatasetChecks` keeps a few numbers
per episode (length, task, initial state) and runs the cross-episode checks at the end.
"""
from __future__ import annotations

from collections import Counter

import numpy as np

from wp_data.core.episode import AlignedEpisode
from wp_data.validate import chunks
from wp_data.validate.findings import (Config, DatasetCheck, DatasetRun, Finding, frame_runs, frames_at, register,
                                       register_check)

SHORT = register("SHORT_EPISODE", "warning", "episode", "Episode shorter than a minimum duration",
                 min_seconds=1.0)
OUTLIER = register("DURATION_OUTLIER", "warning", "dataset",
                   "Episode length far from the rest (robust z-score)", max_z=3.5, min_episodes=5)
NOOP = register("NOOP_STEPS", "warning", "episode",
                "Steps whose arm action is ~0 and gripper unchanged", threshold=1e-4,
                arm_dims=6, max_share=0.1)
IDLE = register("IDLE_HEAD_TAIL", "warning", "episode",
                "Idle frames at the start or end of an episode", threshold=1e-3, max_seconds=1.0)
MISSING_TASK = register("MISSING_TASK", "error", "episode", "Episode without a task string")
IMBALANCE = register("TASK_IMBALANCE", "warning", "dataset",
                     "Episodes per task badly unbalanced", max_ratio=5.0)
RESET = register("RESET_STATE_SPREAD", "warning", "dataset",
                 "Initial state far from the other episodes'", max_z=6.0, min_episodes=5,
                 min_scale=0.1)


@register_check("episode", order=10)
def check_episode_labels(ep: AlignedEpisode, cfg: Config, episode: str, evidence=None) -> list[Finding]:
    found: list[Finding] = []
    T = ep.length
    if cfg.enabled(SHORT):
        min_s = cfg.params(SHORT)["min_seconds"]
        if T < min_s * ep.fps:
            found.append(cfg.finding(SHORT, f"{T} frames = {T / ep.fps:.2f} s < {min_s} s",
                                     episode=episode, value=round(T / ep.fps, 6), threshold=min_s,
                                     **frames_at(ep, 0, max(T - 1, 0))))
    if cfg.enabled(MISSING_TASK) and not (ep.task or "").strip():
        found.append(cfg.finding(MISSING_TASK, "no task / language instruction", episode=episode))
    if cfg.enabled(NOOP):
        found += noop_steps(ep, cfg, episode)
    if cfg.enabled(IDLE):
        found += idle_head_tail(ep, cfg, episode)
    return found


def noop_steps(ep: AlignedEpisode, cfg: Config, episode: str) -> list[Finding]:
    act = ep.features.get("action")
    if act is None or act.ndim != 2 or len(act) < 2:
        return []
    p = cfg.params(NOOP)
    arm = int(min(p["arm_dims"], act.shape[1] - 1))
    still = np.abs(act[:, :arm]).max(axis=1) < p["threshold"]
    same_grip = np.concatenate([[True], act[1:, -1] == act[:-1, -1]])
    runs = frame_runs(still & same_grip)
    n = sum(b - a + 1 for a, b in runs)
    if n / len(act) <= p["max_share"]:
        return []
    listed = ", ".join(f"{a}-{b}" for a, b in runs[:5]) + (" ..." if len(runs) > 5 else "")
    return [cfg.finding(NOOP, f"{n} no-op steps ({n / len(act):.0%}) at frames {listed}",
                        episode=episode, stream="action", value=round(n / len(act), 4),
                        threshold=p["max_share"], **frames_at(ep, runs[0][0], runs[-1][1]))]


def idle_head_tail(ep: AlignedEpisode, cfg: Config, episode: str) -> list[Finding]:
    state = ep.features.get("observation.state")
    if state is None or state.ndim != 2 or len(state) < 3:
        return []
    p = cfg.params(IDLE)
    moving = np.abs(np.diff(state.astype(np.float64), axis=0)).max(axis=1) >= p["threshold"]
    if not moving.any():
        return []                # never moves: the gripper/divergence checks say more
    head = int(np.argmax(moving))                    # idle steps before the first move
    tail = int(np.argmax(moving[::-1]))
    limit = p["max_seconds"] * ep.fps
    out = []
    for name, n, a, b in (("start", head, 0, head), ("end", tail, len(state) - 1 - tail,
                                                     len(state) - 1)):
        if n > limit:
            out.append(cfg.finding(IDLE, f"{n} idle steps ({n / ep.fps:.2f} s) at the {name}",
                                   episode=episode, stream="observation.state",
                                   value=round(n / ep.fps, 6), threshold=p["max_seconds"],
                                   **frames_at(ep, a, b)))
    return out


@register_check("dataset", order=10)
class DatasetChecks(DatasetCheck):
    """Cross-episode checks; memory is a few numbers per episode."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.lengths: dict[str, int] = {}
        self.tasks: Counter[str] = Counter()
        self.initial: dict[str, np.ndarray] = {}
        self.padded = 0
        self.chunks = 0
        self.state_sq = self.state_sum = None
        self.state_n = 0

    def add(self, ep: AlignedEpisode, episode: str) -> None:
        self.lengths[episode] = ep.length
        self.tasks[(ep.task or "").strip()] += 1
        K = self.cfg.horizon
        self.padded += min(K - 1, ep.length)
        self.chunks += ep.length
        state = ep.features.get("observation.state")
        if state is not None and state.ndim == 2 and len(state):
            s = np.nan_to_num(state.astype(np.float64))
            self.initial[episode] = s[0]
            if self.state_sum is None or self.state_sum.shape != s.shape[1:]:
                self.state_sum, self.state_sq, self.state_n = 0.0, 0.0, 0
            self.state_sum = self.state_sum + s.sum(0)
            self.state_sq = self.state_sq + (s ** 2).sum(0)
            self.state_n += len(s)

    def finish(self, run: DatasetRun | None = None) -> list[Finding]:
        found: list[Finding] = []
        for check, fn in [(OUTLIER, self._outliers), (IMBALANCE, self._imbalance),
                          (RESET, self._reset), (chunks.PADDING, self._padding)]:
            if self.cfg.enabled(check):
                found += fn()
        return found

    def _outliers(self) -> list[Finding]:
        p = self.cfg.params(OUTLIER)
        if len(self.lengths) < p["min_episodes"]:
            return []
        n = np.array(list(self.lengths.values()), dtype=float)
        med = np.median(n)
        scale = max(1.4826 * np.median(np.abs(n - med)), 0.05 * med, 1.0)
        return [self.cfg.finding(OUTLIER, f"{length} frames vs median {med:.0f} "
                                 f"(robust z {(length - med) / scale:+.1f})", episode=ep,
                                 value=round(abs(length - med) / scale, 3), threshold=p["max_z"])
                for ep, length in self.lengths.items() if abs(length - med) / scale > p["max_z"]]

    def _imbalance(self) -> list[Finding]:
        p = self.cfg.params(IMBALANCE)
        if len(self.tasks) < 2:
            return []
        (most, hi), (least, lo) = self.tasks.most_common()[0], self.tasks.most_common()[-1]
        if hi / lo <= p["max_ratio"]:
            return []
        return [self.cfg.finding(IMBALANCE, f"task {most!r} has {hi} episodes, {least!r} only {lo}",
                                 stream="task", value=round(hi / lo, 3), threshold=p["max_ratio"])]

    def _reset(self) -> list[Finding]:
        p = self.cfg.params(RESET)
        if len(self.initial) < p["min_episodes"] or self.state_n == 0:
            return []
        dims = {len(v) for v in self.initial.values()}
        if len(dims) != 1:
            return []
        s0 = np.stack(list(self.initial.values()))
        med = np.median(s0, axis=0)
        std = np.sqrt(np.maximum(self.state_sq / self.state_n - (self.state_sum / self.state_n) ** 2, 0))
        scale = np.maximum(1.4826 * np.median(np.abs(s0 - med), axis=0),
                           np.maximum(p["min_scale"] * std, 1e-6))
        z = np.abs(s0 - med) / scale
        out = []
        for ep, row in zip(self.initial, z):
            if row.max() > p["max_z"]:
                out.append(self.cfg.finding(
                    RESET, f"initial state dim {int(row.argmax())} is {row.max():.1f} robust "
                    "spreads from the other episodes' median", episode=ep,
                    stream="observation.state", frame_start=0, frame_end=0, t_start_s=0.0,
                    t_end_s=0.0, value=round(float(row.max()), 3), threshold=p["max_z"]))
        return out

    def _padding(self) -> list[Finding]:
        p = self.cfg.params(chunks.PADDING)
        if not self.chunks:
            return []
        share = self.padded / self.chunks
        if share <= p["max_share"]:
            return []
        short = sorted(self.lengths, key=self.lengths.get)[:3]
        return [self.cfg.finding(chunks.PADDING, f"{share:.0%} of K={self.cfg.horizon} chunks run "
                                 f"past the episode end (shortest episodes: {', '.join(short)})",
                                 value=round(share, 4), threshold=p["max_share"])]
