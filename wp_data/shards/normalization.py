"""Action and state normalisation of the training shards, from statistics of the data itself.

`shards build` reads every row, so it computes each dim's min/max/mean/std while reading
(`VectorStats`); the dataset's meta/stats.json is only compared with them, so a stale or
edited file cannot skew the shards. Every dim is scaled, whatever its name; a gripper dim
(its feature name says gripper, or a recipe's `action_skip` names it) is left as it is only
when it already lies in [-1, 1] (LIBERO's {-1, +1}). The manifest says why for each such dim.
"""
from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from wp_data.core.errors import UserError
from wp_data.lerobot.features import vector_names


class NormSpec(BaseModel):
    """How actions and state are scaled; the reference: min-max to [-1, 1] except the gripper."""
    model_config = ConfigDict(extra="forbid")
    mode: Literal["minmax", "meanstd", "none"] = "minmax"
    # action dims left as they are (each must already lie in [-1, 1]); None: the dims whose
    # feature name in meta/info.json says gripper, when they lie in [-1, 1]
    action_skip: list[int] | None = None
    state_skip: list[int] = Field(default_factory=list)


class VectorStats:
    """Per-dim min, max, mean and std of one vector feature, accumulated episode by episode."""

    def __init__(self) -> None:
        self.count, self.sum, self.sumsq, self.min, self.max = 0, 0.0, 0.0, None, None

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape(len(x), -1)
        self.count += len(x)
        self.sum, self.sumsq = self.sum + x.sum(0), self.sumsq + (x * x).sum(0)
        lo, hi = x.min(0), x.max(0)
        self.min = lo if self.min is None else np.minimum(self.min, lo)
        self.max = hi if self.max is None else np.maximum(self.max, hi)

    def as_dict(self) -> dict[str, np.ndarray]:
        mean = self.sum / max(self.count, 1)
        std = np.sqrt(np.maximum(self.sumsq / max(self.count, 1) - mean * mean, 0.0))
        return {"min": self.min, "max": self.max, "mean": mean, "std": std}


def stats_note(computed: dict[str, dict], stats_json: dict | None, frames: int) -> str:
    """What the manifest says about the statistics: computed here, and whether meta/stats.json agrees."""
    note = f"computed by shards build from all {frames} frames"
    if stats_json is None:
        return note + "; the dataset has no meta/stats.json"
    differ = []
    for key, s in computed.items():
        theirs = stats_json.get(key) or {}
        for k in ("min", "max", "mean", "std"):
            v = np.asarray(theirs.get(k, []), np.float64).reshape(-1)
            if v.shape != s[k].shape or not np.allclose(v, s[k], rtol=1e-3, atol=1e-4):
                differ.append(f"{key} {k}")
    if differ:
        return note + f"; meta/stats.json differs from the data ({', '.join(differ)}) and is not used"
    return note + "; meta/stats.json agrees"


def _unscaled(kind: str, key: str, chosen: list[int] | None, names: list[str] | None, s: dict,
              where: str) -> tuple[list[int], dict[str, str], str]:
    """The dims of `key` left as they are, why for each, and a one-line summary.
    `chosen`: the recipe's list (None: the dims whose name says gripper)."""
    n = len(s["min"])
    names = names or [f"{key}[{i}]" for i in range(n)]
    by_name = chosen is None
    if by_name:
        chosen = [i for i, name in enumerate(names) if "gripper" in name.lower()]
    elif bad := [i for i in chosen if not 0 <= i < n]:
        raise UserError(f"{where}: {kind}_skip {bad} out of range: {key} has {n} dims ({', '.join(names)})")
    reason = "its name says gripper" if by_name else f"{kind}_skip names it"
    skip, why, scaled = [], {}, []
    for i in chosen:
        lo, hi = float(s["min"][i]), float(s["max"][i])
        if lo >= -1 and hi <= 1:
            skip.append(i)
            why[f"{key}[{i}] {names[i]}"] = f"{reason} and it already lies in [-1, 1] ({lo:g}..{hi:g})"
        elif by_name:     # a 0..100 gripper is scaled like any other dim
            scaled.append(f"{names[i]} spans {lo:g}..{hi:g}, outside [-1, 1]: scaled")
        else:
            raise UserError(f"{where}: {kind}_skip names {key} dim {i} ({names[i]}), which spans "
                            f"{lo:g}..{hi:g}, outside [-1, 1]: it must be scaled (leave it out of {kind}_skip)")
    if not by_name:
        summary = f"{kind}_skip of the recipe or flag" + ("" if chosen else f": none, every {kind} dim is scaled")
    elif chosen:
        summary = f"{kind} feature names say gripper: {', '.join(names[i] for i in chosen)}"
    else:
        summary = f"no {kind} feature name says gripper: every {kind} dim is scaled"
    return skip, why, "; ".join([summary, *scaled])


class Normalization(BaseModel):
    """Per-dimension affine maps y = (x - offset) / scale, from the data's own statistics."""
    model_config = ConfigDict(extra="forbid")
    mode: str
    action_offset: list[float]
    action_scale: list[float]
    state_offset: list[float]
    state_scale: list[float]
    action_skip: list[int] | None = None     # dims left unscaled (None: a manifest from before it was kept)
    state_skip: list[int] | None = None
    skip_from: str | None = None             # why those dims (the recipe, feature names, or none found)
    unscaled: dict[str, str] | None = None   # "action[6] gripper" -> why that dim is left as it is
    stats_from: str | None = None            # where the statistics came from (None: meta/stats.json, before)

    @classmethod
    def from_stats(cls, stats: dict, spec: NormSpec, state_key: str = "observation.state",
                   features: dict | None = None, where: str = "dataset", stats_from: str | None = None
                   ) -> Normalization:
        """`stats`: {"action": {min, max, mean, std}, state_key: {...}}, per dim."""
        def affine(key: str, skip: list[int]) -> tuple[list[float], list[float]]:
            s = {k: np.asarray(v, np.float64).reshape(-1) for k, v in stats[key].items()}
            if spec.mode == "minmax":     # [min, max] -> [-1, 1]
                offset, scale = (s["max"] + s["min"]) / 2, (s["max"] - s["min"]) / 2
            elif spec.mode == "meanstd":
                offset, scale = s["mean"], s["std"]
            else:
                offset, scale = np.zeros_like(s["mean"]), np.ones_like(s["mean"])
            scale = np.where(scale < 1e-6, 1.0, scale)    # constant dims (a locked gripper) stay finite
            offset[skip], scale[skip] = 0.0, 1.0
            return offset.tolist(), scale.tolist()
        a_skip, a_why, a_from = _unscaled("action", "action", spec.action_skip,
                                          vector_names(features or {}, "action"), stats["action"], where)
        s_skip, s_why, _ = _unscaled("state", state_key, spec.state_skip,
                                     vector_names(features or {}, state_key), stats[state_key], where)
        a_off, a_scale = affine("action", a_skip)
        s_off, s_scale = affine(state_key, s_skip)
        return cls(mode=spec.mode, action_offset=a_off, action_scale=a_scale, state_offset=s_off,
                   state_scale=s_scale, action_skip=a_skip, state_skip=s_skip, skip_from=a_from,
                   unscaled={**a_why, **s_why}, stats_from=stats_from)

    def actions(self, x: np.ndarray) -> np.ndarray:
        return ((x - np.float32(self.action_offset)) / np.float32(self.action_scale)).astype(np.float32)

    def unactions(self, y: np.ndarray) -> np.ndarray:
        return (y * np.float32(self.action_scale) + np.float32(self.action_offset)).astype(np.float32)

    def state(self, x: np.ndarray) -> np.ndarray:
        return ((x - np.float32(self.state_offset)) / np.float32(self.state_scale)).astype(np.float32)
