"""Filters that run during ingest. Each returns the kept-frame mask and is reported by name."""
from __future__ import annotations

import numpy as np

from wp_data.core.episode import AlignedEpisode
from wp_data.core.profile import Filters, IdleTrim, NoopFilter


def noop_mask(action: np.ndarray, cfg: NoopFilter) -> np.ndarray:
    """LIBERO "no_noops": a step is a no-op when its arm action is ~0 and the gripper command
    equals the previous step's (so grasp/release steps are always kept)."""
    arm = np.linalg.norm(action[:, :cfg.arm_dims], axis=1)
    grip = action[:, cfg.gripper_dim]
    same_grip = np.r_[False, grip[1:] == grip[:-1]]
    return ~((arm < cfg.threshold) & same_grip)


def idle_mask(state: np.ndarray, cfg: IdleTrim) -> np.ndarray:
    """Keep the span between the first and last step where the state moves, plus `keep` frames."""
    T = len(state)
    moving = np.flatnonzero(np.abs(np.diff(state, axis=0)).max(axis=1) > cfg.threshold)
    mask = np.zeros(T, dtype=bool)
    if len(moving) == 0:
        mask[:max(cfg.keep, 1)] = True  # an idle episode collapses; validation reports it
        return mask
    mask[max(moving[0] + 1 - cfg.keep, 0):min(moving[-1] + 1 + cfg.keep, T)] = True
    return mask


def select_frames(ep: AlignedEpisode, mask: np.ndarray) -> AlignedEpisode:
    T = ep.length
    features = {k: v[mask] for k, v in ep.features.items()}
    provenance = dict(ep.provenance)
    ages = provenance.get("sample_age_ms")
    if isinstance(ages, dict):
        provenance["sample_age_ms"] = {k: np.asarray(a)[mask] if len(a) == T else a for k, a in ages.items()}
    return AlignedEpisode(fps=ep.fps, features=features, task=ep.task, source=ep.source,
                          source_episode=ep.source_episode, names=ep.names, provenance=provenance,
                          raw_streams=ep.raw_streams)


def apply_filters(ep: AlignedEpisode, cfg: Filters, action_key: str = "action",
                  state_key: str = "observation.state") -> tuple[AlignedEpisode, dict[str, int]]:
    """Run the enabled filters in order: idle head/tail trim, then no-op removal."""
    dropped: dict[str, int] = {}
    if cfg.idle_trim.enabled and state_key in ep.features and ep.length > 1:
        mask = idle_mask(ep.features[state_key], cfg.idle_trim)
        first, last = np.flatnonzero(mask)[[0, -1]]
        dropped["idle_head"], dropped["idle_tail"] = int(first), int(ep.length - 1 - last)
        ep = select_frames(ep, mask)
    if cfg.noops.enabled and action_key in ep.features:
        mask = noop_mask(ep.features[action_key], cfg.noops)
        dropped["noops"] = int((~mask).sum())
        ep = select_frames(ep, mask)
    return ep, dropped


def task_selected(task: str, cfg: Filters) -> bool:
    return not cfg.select.tasks or any(t in task for t in cfg.select.tasks)
