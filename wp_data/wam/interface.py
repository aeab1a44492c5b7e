"""The World-Action Model (WAM) interface every backend speaks.

A WAM takes a batch of observations (uint8 images per view, an instruction per frame,
optional proprio) and returns scene-evolution latents [B, V, C, h, w], an anticipated
trajectory [B, H, A] in the WAM's declared normalisation, and a value [B] in [0, 1].
Each backend declares a `WamSpec`: its name and weights hash, horizon, action dim,
views order, latent shape, proprio size and input preprocessing. Backends: the embedded
tiny WAM (`wp_data.wam.tiny`) and any Cosmos-protocol server (`wp_data.wam.client`);
`wp_data.wam.open.open_wam` opens either. What the WAM is fed is decided in one place,
`wp_data.wam.transform`.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np

from wp_data.core.errors import UserError

WAM_VIEWS = ["wrist", "primary"]   # Cosmos order; "primary" is the agent view


@dataclass
class WamSpec:
    name: str
    horizon: int
    action_dim: int
    latent_shape: list[int]                      # [V, C, h, w]
    views: list[str] = field(default_factory=lambda: list(WAM_VIEWS))
    view_keys: dict[str, str] = field(default_factory=dict)   # view -> dataset image key it was trained on
    proprio_dim: int | None = None              # None: the WAM takes no proprio
    weights_sha256: str | None = None
    # size: side the WAM sees; crop: centre-crop area fraction; flip: rotate 180 first;
    # image_orientation: how the frames it was trained on were stored.
    preprocessing: dict[str, Any] = field(default_factory=lambda: {
        "size": 224, "crop": 1.0, "flip": False, "image_orientation": "upright"})
    # min-max per action dim to [-1, 1]; dims in `unscaled` (the gripper) pass through.
    trajectory_normalisation: dict[str, Any] = field(default_factory=dict)
    max_batch: int = 1

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class WamBatch:
    images: dict[str, np.ndarray]               # view -> uint8 [B, H, W, 3], upright
    instructions: list[str]
    proprio: np.ndarray | None = None           # float32 [B, D]

    def __len__(self) -> int:
        return len(self.instructions)

    def slice(self, start: int, stop: int) -> "WamBatch":
        return WamBatch({k: v[start:stop] for k, v in self.images.items()}, self.instructions[start:stop],
                        None if self.proprio is None else self.proprio[start:stop])


@dataclass
class WamOutput:
    latents: np.ndarray                          # float32 [B, V, C, h, w]
    trajectory: np.ndarray                       # float32 [B, H, A], normalised
    value: np.ndarray                            # float32 [B]

    @staticmethod
    def concat(parts: list["WamOutput"]) -> "WamOutput":
        return WamOutput(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("latents", "trajectory", "value")))


class Wam(Protocol):
    """What every backend is: `with open_wam(...) as wam: wam.predict(batch)`.

    `predict` answers every frame of the batch, in order, however long the batch is: the
    backend splits it into passes (or requests) of `batch_size` frames that never mix two
    calls, so the same call gives the same bytes on every backend and every run.
    Non-finite values are passed through; the stage that keeps them decides.
    """
    spec: WamSpec
    batch_size: int

    def predict(self, batch: WamBatch) -> WamOutput: ...

    def close(self) -> None: ...

    def __enter__(self) -> "Wam": ...

    def __exit__(self, *exc) -> None: ...


class WamBackend:
    """Shared by the backends: the context manager over `close`."""

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def check_wam_output(spec: WamSpec, out: WamOutput, n: int, where: str) -> WamOutput:
    """Shapes of a backend's answer; a malformed one is a clear error."""
    want = {"latents": (n, *spec.latent_shape), "trajectory": (n, spec.horizon, spec.action_dim), "value": (n,)}
    for key, shape in want.items():
        arr = getattr(out, key)
        if not isinstance(arr, np.ndarray) or arr.shape != shape:
            got = getattr(arr, "shape", type(arr).__name__)
            raise UserError(f"{where}: WAM {key} has shape {got}, expected {shape}")
    return out


def normalise_actions(actions: np.ndarray, norm: dict) -> np.ndarray:
    """Actions -> the WAM's [-1, 1] space (min-max per dim; `unscaled` dims pass through)."""
    lo, hi = np.asarray(norm["min"], np.float32), np.asarray(norm["max"], np.float32)
    span = hi - lo
    # a constant dim (e.g. unused rotation) maps to 0 instead of dividing by zero
    scaled = np.where(span > 1e-8, 2 * (actions - lo) / np.maximum(span, 1e-8) - 1, 0.0)
    keep = list(norm.get("unscaled", []))
    scaled[..., keep] = actions[..., keep]
    return np.clip(scaled, -1, 1).astype(np.float32)
