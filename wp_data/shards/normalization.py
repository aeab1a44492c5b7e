"""Action and state normalisation of the training shards, from the dataset's meta/stats.json."""
from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class NormSpec(BaseModel):
    """How actions and state are scaled; the reference: min-max to [-1, 1] except the gripper."""
    model_config = ConfigDict(extra="forbid")
    mode: Literal["minmax", "meanstd", "none"] = "minmax"
    # action dims left as they are (a gripper already in {-1, +1}); None: the dims whose
    # feature name in meta/info.json says gripper (none named: every dim is scaled)
    action_skip: list[int] | None = None
    state_skip: list[int] = Field(default_factory=list)

    def resolved(self, features: dict) -> tuple[NormSpec, str]:
        """This spec with `action_skip` filled in from the dataset's features, and where it came from."""
        if self.action_skip is not None:
            return self, "named by the recipe or flag"
        from wp_data.lerobot.features import gripper_dims, vector_names
        dims = gripper_dims(features, "action")
        names = vector_names(features, "action")
        why = (f"action feature names say gripper: {', '.join(names[i] for i in dims)}" if dims else
               "no action feature name says gripper: every action dim is scaled")
        return self.model_copy(update={"action_skip": dims}), why


class Normalization(BaseModel):
    """Per-dimension affine maps y = (x - offset) / scale, from the dataset's stats."""
    model_config = ConfigDict(extra="forbid")
    mode: str
    action_offset: list[float]
    action_scale: list[float]
    state_offset: list[float]
    state_scale: list[float]
    action_skip: list[int] | None = None     # dims left unscaled (None: a manifest from before it was kept)
    state_skip: list[int] | None = None
    skip_from: str | None = None             # why those dims (the recipe, feature names, or none found)

    @classmethod
    def from_stats(cls, stats: dict, spec: NormSpec, state_key: str = "observation.state",
                   features: dict | None = None) -> Normalization:
        spec, why = spec.resolved(features or {})
        def affine(key: str, skip: list[int]) -> tuple[list[float], list[float]]:
            s = {k: np.asarray(v, np.float64).reshape(-1) for k, v in stats[key].items()}
            if spec.mode == "minmax":     # [min, max] -> [-1, 1]
                offset, scale = (s["max"] + s["min"]) / 2, (s["max"] - s["min"]) / 2
            elif spec.mode == "meanstd":
                offset, scale = s["mean"], s["std"]
            else:
                offset, scale = np.zeros_like(s["mean"]), np.ones_like(s["mean"])
            scale = np.where(scale < 1e-6, 1.0, scale)    # constant dims (a locked gripper) stay finite
            for i in skip:
                if i < len(offset):
                    offset[i], scale[i] = 0.0, 1.0
            return offset.tolist(), scale.tolist()
        a_off, a_scale = affine("action", spec.action_skip)
        s_off, s_scale = affine(state_key, spec.state_skip)
        return cls(mode=spec.mode, action_offset=a_off, action_scale=a_scale,
                   state_offset=s_off, state_scale=s_scale, action_skip=list(spec.action_skip),
                   state_skip=list(spec.state_skip), skip_from=why)

    def actions(self, x: np.ndarray) -> np.ndarray:
        return ((x - np.float32(self.action_offset)) / np.float32(self.action_scale)).astype(np.float32)

    def unactions(self, y: np.ndarray) -> np.ndarray:
        return (y * np.float32(self.action_scale) + np.float32(self.action_offset)).astype(np.float32)

    def state(self, x: np.ndarray) -> np.ndarray:
        return ((x - np.float32(self.state_offset)) / np.float32(self.state_scale)).astype(np.float32)
