"""Cross-episode checks: do the demonstrations of a task agree, repeat, or cover anything?

`Consistency` keeps a small summary per episode as the episodes stream past (the state and
action resampled to `STEPS` points along normalised time, the first and last state, the
state's mean, min and max): memory is a few KB per episode, never the episodes. At the end,
every state dimension is scaled by its dataset-wide range (so joints in radians and a
gripper in metres weigh alike) and:

- TRAJECTORY_INCONSISTENT: an episode's path is far from its task's median path (robust z
  of the RMS distance, and at least `min_distance` of the range);
- ENDPOINT_DISAGREEMENT: its final state is far from its task's median final state;
- NEAR_DUPLICATE_EPISODES: two episodes whose resampled state and action nearly coincide
  (a demo saved twice, a replayed log);
- LOW_DIVERSITY: lerobot-lint's test: the mean pairwise distance between the episodes'
  state centroids is under `min_spread` of the norm of the dataset's state range.

`drift` compares a run's per-feature statistics (report.json's `stats`) with a previous
report's: DRIFT names each dimension whose mean moved by more than `max_shift` of the
baseline's std, or whose std changed by more than `max_std_ratio`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wp_data.core.errors import UserError
from wp_data.core.episode import AlignedEpisode
from wp_data.validate.findings import Config, DatasetCheck, DatasetRun, Finding, register, register_check

TRAJECTORY = register("TRAJECTORY_INCONSISTENT", "warning", "dataset",
                      "Episode path far from its task's median path (robust z)",
                      max_z=6.0, min_distance=0.1, min_scale=0.05, min_episodes=10)
ENDPOINT = register("ENDPOINT_DISAGREEMENT", "warning", "dataset",
                    "Final state far from its task's median final state (robust z)",
                    max_z=6.0, min_distance=0.1, min_scale=0.05, min_episodes=10)
DUPLICATE = register("NEAR_DUPLICATE_EPISODES", "warning", "dataset",
                     "Episodes whose state and action nearly coincide with another's",
                     max_distance=0.005, min_length_ratio=0.95)
LOW_DIVERSITY = register("LOW_DIVERSITY", "warning", "dataset",
                         "Episodes' state centroids barely spread (lerobot-lint's LOW_DIVERSITY)",
                         min_spread=0.05, min_episodes=5, max_pairs_episodes=500)
DRIFT = register("DRIFT", "warning", "dataset",
                 "Per-feature statistics moved against a baseline report (--baseline)",
                 max_shift=0.5, max_std_ratio=2.0, min_std=1e-6)

STEPS = 32                # points along normalised time in a resampled path


def resample(x: np.ndarray, steps: int = STEPS) -> np.ndarray:
    """(T, D) -> (steps, D), linear in normalised time (start and end kept)."""
    t = np.linspace(0.0, 1.0, len(x))
    q = np.linspace(0.0, 1.0, steps)
    return np.stack([np.interp(q, t, x[:, d]) for d in range(x.shape[1])], axis=1)


@dataclass
class _Summary:
    task: str
    length: int
    state_path: np.ndarray       # (STEPS, Ds)
    action_path: np.ndarray | None
    end: np.ndarray
    mean: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


def _robust_outliers(dist: np.ndarray, max_z: float, min_distance: float,
                     min_scale: float) -> list[tuple[int, int, float]]:
    """(episode, worst dimension, robust z) for episodes far from the others.

    `dist` is episodes x dimensions, in range units. Per dimension, an episode's robust z
    is its distance above the median distance in units of the episodes' spread (1.4826 MAD,
    at least `min_scale`: a dimension every demo repeats exactly would otherwise turn any
    difference into a huge z). Flagged: z above `max_z` and at least `min_distance` away."""
    med = np.median(dist, axis=0)
    scale = np.maximum(1.4826 * np.median(np.abs(dist - med), axis=0), min_scale)
    z = np.where(dist >= min_distance, (dist - med) / scale, 0.0)
    worst = z.argmax(axis=1)
    return [(i, int(worst[i]), float(z[i, worst[i]])) for i in np.flatnonzero(z.max(axis=1) > max_z)]


@register_check("dataset", order=20)
class Consistency(DatasetCheck):
    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.episodes: dict[str, _Summary] = {}

    def add(self, ep: AlignedEpisode, episode: str) -> None:
        s = ep.features.get("observation.state")
        if s is None or s.ndim != 2 or len(s) < 2:
            return
        s = s.astype(np.float64)
        if not np.isfinite(s).all():
            return                                   # ACTION_NAN reports it
        a = ep.features.get("action")
        a = a.astype(np.float64) if a is not None and a.ndim == 2 and len(a) == len(s) else None
        if a is not None and not np.isfinite(a).all():
            a = None
        self.episodes[episode] = _Summary((ep.task or "").strip(), len(s), resample(s),
                                          None if a is None else resample(a), s[-1], s.mean(0),
                                          s.min(0), s.max(0))

    def finish(self, run: DatasetRun | None = None) -> list[Finding]:
        dims = {s.state_path.shape[1] for s in self.episodes.values()}
        if len(dims) != 1:
            return []                               # mixed state widths: ACTION_DIM_MISMATCH territory
        found: list[Finding] = []
        for check, fn in ((TRAJECTORY, self._trajectory), (ENDPOINT, self._endpoint),
                          (DUPLICATE, self._duplicates), (LOW_DIVERSITY, self._diversity)):
            if self.cfg.enabled(check):
                found += fn()
        return found

    def _scale(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        """Dataset-wide (low, range) per dimension of the state or the action path."""
        if key == "state":
            lo = np.min([s.lo for s in self.episodes.values()], axis=0)
            hi = np.max([s.hi for s in self.episodes.values()], axis=0)
        else:
            paths = np.concatenate([s.action_path for s in self.episodes.values()])
            lo, hi = paths.min(0), paths.max(0)
        rng = hi - lo
        return lo, np.where(rng > 1e-9, rng, np.inf)    # a constant dimension weighs nothing

    def _groups(self, min_episodes: int) -> dict[str, list[str]]:
        groups: dict[str, list[str]] = {}
        for label, s in self.episodes.items():
            groups.setdefault(s.task, []).append(label)
        return {t: g for t, g in groups.items() if len(g) >= min_episodes}

    def _per_task(self, check: str, values, what: str) -> list[Finding]:
        p = self.cfg.params(check)
        lo, rng = self._scale("state")
        out = []
        for task, labels in self._groups(p["min_episodes"]).items():
            x = np.stack([(values(self.episodes[k]) - lo) / rng for k in labels])
            # per state dimension: RMS over time (a path) or the gap (an endpoint) to the median
            dist = np.sqrt(((x - np.median(x, axis=0)) ** 2).reshape(len(x), -1, x.shape[-1]).mean(axis=1))
            for i, d, z in _robust_outliers(dist, p["max_z"], p["min_distance"], p["min_scale"]):
                out.append(self.cfg.finding(
                    check, f"{what} in state dim {d} is {dist[i, d]:.2f} of its range from task {task!r}'s "
                    f"median (robust z {z:.1f} over {len(labels)} episodes)", episode=labels[i],
                    stream=f"observation.state[{d}]", value=round(float(dist[i, d]), 4),
                    threshold=p["min_distance"]))
        return out

    def _trajectory(self) -> list[Finding]:
        return self._per_task(TRAJECTORY, lambda s: s.state_path, "path (RMS over time)")

    def _endpoint(self) -> list[Finding]:
        return self._per_task(ENDPOINT, lambda s: s.end, "final state")

    def _duplicates(self) -> list[Finding]:
        p = self.cfg.params(DUPLICATE)
        labels = list(self.episodes)
        if len(labels) < 2:
            return []
        lo, rng = self._scale("state")
        parts = [np.stack([((self.episodes[k].state_path - lo) / rng).ravel() for k in labels])]
        if all(self.episodes[k].action_path is not None for k in labels):
            alo, arng = self._scale("action")
            parts.append(np.stack([((self.episodes[k].action_path - alo) / arng).ravel() for k in labels]))
        sig = np.concatenate(parts, axis=1)
        lengths = np.array([self.episodes[k].length for k in labels], float)
        out, seen = [], set()
        for i in range(len(labels)):          # rows one at a time: memory O(n), time O(n^2 * STEPS)
            if i in seen:
                continue
            d = np.sqrt(((sig[i + 1:] - sig[i]) ** 2).mean(axis=1))
            ratio = np.minimum(lengths[i + 1:], lengths[i]) / np.maximum(lengths[i + 1:], lengths[i])
            for j in np.flatnonzero((d <= p["max_distance"]) & (ratio >= p["min_length_ratio"])) + i + 1:
                if j in seen:
                    continue
                seen.add(int(j))
                out.append(self.cfg.finding(
                    DUPLICATE, f"nearly the same state and action as episode {labels[i]} (RMS distance "
                    f"{d[j - i - 1]:.4f} of the range, {int(lengths[j])} vs {int(lengths[i])} frames)",
                    episode=labels[j], value=round(float(d[j - i - 1]), 6), threshold=p["max_distance"]))
        return out

    def _diversity(self) -> list[Finding]:
        p = self.cfg.params(LOW_DIVERSITY)
        labels = list(self.episodes)
        if len(labels) < max(2, p["min_episodes"]):
            return []
        lo = np.min([s.lo for s in self.episodes.values()], axis=0)
        hi = np.max([s.hi for s in self.episodes.values()], axis=0)
        span = float(np.linalg.norm(hi - lo))
        if span == 0.0:
            return []                                  # nothing moves: CONSTANT_DIM says it
        if len(labels) > p["max_pairs_episodes"]:      # pairs are O(n^2): a seeded subset
            labels = list(np.random.default_rng(0).choice(labels, p["max_pairs_episodes"], replace=False))
        c = np.stack([self.episodes[k].mean for k in labels])
        d = np.sqrt(((c[:, None] - c[None]) ** 2).sum(-1))[np.triu_indices(len(c), 1)]
        spread = float(d.mean()) / span
        if spread >= p["min_spread"]:
            return []
        return [self.cfg.finding(LOW_DIVERSITY, f"episodes' state centroids are {spread:.1%} of the state "
                                 f"range apart on average ({len(labels)} episodes): near-identical demos",
                                 stream="observation.state", value=round(spread, 5), threshold=p["min_spread"])]


@register_check("dataset", order=30, check=DRIFT)
class Drift(DatasetCheck):
    def finish(self, run: DatasetRun | None = None) -> list[Finding]:
        if run.baseline is None:
            return []
        return drift(run.stats, run.baseline, self.cfg, run.baseline_name)


def drift(current: dict, baseline: dict, cfg: Config, baseline_name: str) -> list[Finding]:
    """DRIFT findings: `current` and `baseline` are report `stats` maps
    (feature -> {n, mean, std, min, max})."""
    p = cfg.params(DRIFT)
    out = []
    for key, old in baseline.items():
        new = current.get(key)
        if new is None:
            out.append(cfg.finding(DRIFT, f"{key} is in the baseline {baseline_name} but not in this run",
                                   stream=key))
            continue
        m0, s0, m1, s1 = (np.asarray(v, float) for v in (old["mean"], old["std"], new["mean"], new["std"]))
        if m0.shape != m1.shape:
            out.append(cfg.finding(DRIFT, f"{key} has {m1.size} dims, {m0.size} in the baseline", stream=key))
            continue
        scale = np.maximum(s0, p["min_std"])
        shift = np.abs(m1 - m0) / scale
        ratio = np.maximum(s1, p["min_std"]) / scale
        ratio = np.maximum(ratio, 1 / ratio)
        for d in range(m0.size):
            name = key if m0.size == 1 else f"{key}[{d}]"
            if shift[d] > p["max_shift"]:
                out.append(cfg.finding(DRIFT, f"mean {m0[d]:.4g} -> {m1[d]:.4g} ({shift[d]:.1f} baseline stds)",
                                       stream=name, value=round(float(shift[d]), 4), threshold=p["max_shift"]))
            elif ratio[d] > p["max_std_ratio"]:
                out.append(cfg.finding(DRIFT, f"std {s0[d]:.4g} -> {s1[d]:.4g} ({ratio[d]:.1f}x)",
                                       stream=name, value=round(float(ratio[d]), 4), threshold=p["max_std_ratio"]))
    return out


def read_baseline(path) -> dict:
    """A previous report.json's per-feature stats; a clear error when it has none."""
    import json
    from pathlib import Path
    try:
        report = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise UserError(f"--baseline {path}: cannot read a report.json ({e})") from None
    stats = report.get("stats") if isinstance(report, dict) else None
    if not isinstance(stats, dict) or not stats:
        raise UserError(f"--baseline {path}: no per-feature 'stats' (a report from an older "
                        "wp-data validate, or not a report); rerun validate on the baseline data")
    for key, s in stats.items():
        if not isinstance(s, dict) or not {"mean", "std"} <= set(s):
            raise UserError(f"--baseline {path}: stats.{key} lacks mean / std")
    return stats
