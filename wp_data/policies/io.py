"""A policy's inputs and outputs declared as data, built from the run's shard manifest.

openpi-style: a transform is a frozen dataclass, `transform(data) -> data` over a dict, that
does one thing (validate the state, normalise it, unnormalise the actions, shape the chunk);
`compose` chains them and `PolicyIO` groups what a policy takes and gives. Nothing here
knows a robot: the dims, names and cameras come from the manifest (or a simulator's
declared `Embodiment`), so a 6-D arm with three cameras is served like the Panda.

A policy observation is a map: each camera by name (HxWx3 uint8), "state" and "instruction".
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from wp_data.core.errors import UserError

Transform = Callable[[dict], dict]


def compose(transforms: Sequence[Transform]) -> Transform:
    """Apply `transforms` in order."""
    def apply(data: dict) -> dict:
        for t in transforms:
            data = t(data)
        return data
    return apply


def _names(names: Sequence[str] | None, dim: int, prefix: str) -> tuple[str, ...]:
    return tuple(names) if names and len(names) == dim else tuple(f"{prefix}_{i}" for i in range(dim))


@dataclass(frozen=True)
class CheckImage:
    """Each camera in `cameras` is an HxWx3 uint8 image; `where` names the request's field."""
    cameras: tuple[str, ...]
    where: str = ""

    def __call__(self, data: dict) -> dict:
        for cam in self.cameras:
            img = np.asarray(data.get(cam))
            if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                raise UserError(f"{self.where}{cam} must be HxWx3 uint8, got {img.dtype} {img.shape}")
            data[cam] = img
        return data


@dataclass(frozen=True)
class CheckState:
    """`state` is `dim` finite floats (a missing one reads as zeros); the error names the expected dim."""
    dim: int
    where: str = "state"

    def __call__(self, data: dict) -> dict:
        state = np.asarray(data.get("state", np.zeros(self.dim)), np.float32).reshape(-1)
        if state.shape != (self.dim,) or not np.isfinite(state).all():
            raise UserError(f"{self.where} must be {self.dim} finite floats (the policy's state dim), "
                            f"got shape {state.shape}")
        return {**data, "state": state}


@dataclass(frozen=True)
class NormalizeState:
    """state -> (state - offset) / scale, the training shards' normalisation."""
    offset: tuple[float, ...]
    scale: tuple[float, ...]

    def __call__(self, data: dict) -> dict:
        x = np.asarray(data["state"], np.float32)
        return {**data, "state": ((x - np.float32(self.offset)) / np.float32(self.scale)).astype(np.float32)}


@dataclass(frozen=True)
class UnnormalizeActions:
    """actions -> actions * scale + offset: back to the robot's units."""
    offset: tuple[float, ...]
    scale: tuple[float, ...]

    def __call__(self, data: dict) -> dict:
        y = np.asarray(data["actions"], np.float32)
        return {**data, "actions": (y * np.float32(self.scale) + np.float32(self.offset)).astype(np.float32)}


@dataclass(frozen=True)
class ActionChunk:
    """actions -> a [K, dim] float32 chunk: wider answers are truncated, narrower ones refused."""
    dim: int
    source: str = "policy"

    def __call__(self, data: dict) -> dict:
        a = np.asarray(data["actions"], np.float32)
        a = a.reshape(-1, a.shape[-1]) if a.ndim else a.reshape(0, 0)
        if a.ndim != 2 or a.shape[1] < self.dim:
            raise UserError(f"{self.source}: actions shape {a.shape}, expected (K, >={self.dim})")
        return {**data, "actions": a[:, : self.dim]}


@dataclass(frozen=True)
class PolicyIO:
    """What a policy takes (cameras by name, a state of `state_dim`) and gives (a chunk of
    `chunk` actions of `action_dim`), with the names from the data."""
    cameras: tuple[str, ...]
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    chunk: int
    inputs: tuple[Transform, ...] = field(default=(), compare=False)
    outputs: tuple[Transform, ...] = field(default=(), compare=False)

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    @classmethod
    def from_manifest(cls, manifest: Any) -> PolicyIO:
        """The interface a run was trained on: its shard manifest's views, dims, names and
        normalisation (the state is checked and normalised in, the actions unnormalised out)."""
        norm = manifest.normalization
        state_names = _names(getattr(manifest, "state_names", None), manifest.state_dim, "state")
        action_names = _names(getattr(manifest, "action_names", None), manifest.action_dim, "action")
        return cls(tuple(manifest.views), state_names, action_names, manifest.horizon,
                   inputs=(CheckState(manifest.state_dim, "policy observation state"),
                           NormalizeState(tuple(norm.state_offset), tuple(norm.state_scale))),
                   outputs=(UnnormalizeActions(tuple(norm.action_offset), tuple(norm.action_scale)),
                            ActionChunk(manifest.action_dim)))

    @classmethod
    def from_embodiment(cls, embodiment: Any, chunk: int) -> PolicyIO:
        """A simulator's declared interface (policies that only check a protocol)."""
        return cls(tuple(embodiment.cameras), tuple(embodiment.state_names), tuple(embodiment.action_names), chunk,
                   inputs=(CheckState(embodiment.state_dim),), outputs=(ActionChunk(embodiment.action_dim),))

    def observation(self, obs: dict) -> dict:
        """A live observation through the input transforms (cameras and state checked)."""
        missing = [k for k in [*self.cameras, "state", "instruction"] if k not in obs]
        if missing:
            raise UserError(f"policy observation lacks {missing} (has {sorted(obs)})")
        return compose(self.inputs)(dict(obs))

    def actions(self, actions: np.ndarray) -> np.ndarray:
        """The model's chunk through the output transforms: [K, action_dim] in the robot's units."""
        return compose(self.outputs)({"actions": actions})["actions"]

    def describe(self) -> dict:
        """The request schema, for a server's metadata."""
        return {"views": list(self.cameras), "state_dim": self.state_dim, "action_dim": self.action_dim,
                "state_names": list(self.state_names), "action_names": list(self.action_names),
                "chunk_size": self.chunk}

    def check_env(self, embodiment: Any, policy: str, env: str) -> None:
        """Refuse an env whose declared action, state or cameras differ from the policy's,
        naming both."""
        if self.action_dim != embodiment.action_dim or self.state_dim != embodiment.state_dim:
            raise UserError(f"policy {policy} takes a {self.state_dim}-D state and gives {self.action_dim}-D actions; "
                            f"env {env} gives a {embodiment.state_dim}-D state and takes "
                            f"{embodiment.action_dim}-D actions")
        missing = [c for c in self.cameras if embodiment.rendered(c) is None]
        if missing:
            raise UserError(f"policy {policy} looks at cameras {list(self.cameras)}; env {env} has "
                            f"{list(embodiment.cameras) + [a for a, _ in embodiment.aliases]} (no {missing})")
