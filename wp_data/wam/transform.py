"""The one WAM input transform: what a WAM is fed, from its spec and the source's images.

Precompute (dataset frames), online inference (live observations, in eval and `serve
policy`) and `probe` all build it with `input_transform` and feed the WAM through `apply`,
so the prior a policy sees live comes from the same inputs as the one it trained on. It
is data (a frozen dataclass; `record()` goes into the cache manifest):

- views: WAM view -> the source's image key (a dataset feature, or a live camera name);
- flip: rotate 180 degrees first, because the source stores its frames in another
  orientation than the WAM was trained on (LeRobot LIBERO frames vs the simulator's);
- size, crop: the WAM's own resize and centre crop, from its spec; the WAM (or server)
  applies them itself, after this transform;
- proprio: how the source's state becomes the WAM's proprio: None (the WAM takes none),
  "identity", or a map a simulated robot declares (wp_data/embodiments/: LIBERO's Panda's
  8-D state -> the 9 floats Cosmos takes).
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from wp_data.core.errors import UserError
from wp_data.embodiments import WamProprio, proprio_maps
from wp_data.wam.interface import WamBatch, WamSpec

ORIENTATIONS = ("upright", "rotated_180")


def cosmos_proprio(state: np.ndarray, m: WamProprio) -> np.ndarray:
    """A state [B, D] -> Cosmos's 9 floats (gripper qpos 2, eef pos 3, eef quaternion xyzw 4),
    the slices where the robot's map puts them."""
    aa = state[:, slice(*m.eef_axis_angle)]
    angle = np.linalg.norm(aa, axis=1, keepdims=True)
    axis = np.divide(aa, angle, out=np.zeros_like(aa), where=angle > 1e-12)
    quat = np.concatenate([axis * np.sin(angle / 2), np.cos(angle / 2)], axis=1)
    return np.concatenate([state[:, slice(*m.gripper)], state[:, slice(*m.eef_pos)], quat], axis=1).astype(np.float32)


# name -> (source state dims, WAM proprio dims, function); "identity" takes any equal dims
PROPRIO_MAPS = {name: (dim, 9, lambda s, m=m: cosmos_proprio(s, m)) for name, (dim, m) in proprio_maps().items()}


@dataclass(frozen=True)
class WamInputTransform:
    views: dict[str, str]                 # WAM view -> source image key, in the WAM's view order
    image_orientation: str                # how the source stores its frames
    flip: bool                            # rotate 180 before the WAM
    size: int                             # the WAM's own resize (applied by the WAM)
    crop: float                           # the WAM's own centre-crop area fraction
    state_key: str | None = None          # where the source keeps the state
    state_dim: int | None = None
    proprio: str | None = None            # None | "identity" | a PROPRIO_MAPS name

    def apply(self, images: Mapping[str, np.ndarray], state: np.ndarray | None,
              instructions: list[str]) -> WamBatch:
        """Source frames (image key -> uint8 [B, H, W, 3]) and state [B, D] -> the WAM's batch."""
        missing = [k for k in self.views.values() if k not in images]
        if missing:
            raise UserError(f"WAM input: source lacks images {missing} (has {sorted(images)})")
        batch_images = {}
        for view, key in self.views.items():
            frames = np.asarray(images[key], np.uint8)
            batch_images[view] = np.ascontiguousarray(frames[:, ::-1, ::-1]) if self.flip else frames
        return WamBatch(batch_images, list(instructions), self.proprio_of(state))

    def proprio_of(self, state: np.ndarray | None) -> np.ndarray | None:
        if self.proprio is None:
            return None
        if state is None:
            raise UserError(f"WAM input: the WAM takes proprio but the source gives no state {self.state_key!r}")
        state = np.asarray(state, np.float32)
        if state.ndim != 2 or state.shape[1] != self.state_dim:
            raise UserError(f"WAM input: state {self.state_key!r} has shape {state.shape}, "
                            f"expected [B, {self.state_dim}]")
        return state if self.proprio == "identity" else PROPRIO_MAPS[self.proprio][2](state)

    def record(self) -> dict:
        """What the cache manifest keeps of it."""
        return {"views": dict(self.views), "image_orientation": self.image_orientation, "size": self.size,
                "crop": self.crop, "proprio": self.proprio, "state_key": self.state_key}


def proprio_mapping(spec: WamSpec, state_dim: int | None) -> str | None:
    """How a source state of `state_dim` floats becomes `spec`'s proprio (None: it takes none)."""
    if not spec.proprio_dim:
        return None
    if state_dim == spec.proprio_dim:
        return "identity"
    for name, (src, dst, _) in PROPRIO_MAPS.items():
        if (state_dim, spec.proprio_dim) == (src, dst):
            return name
    raise UserError(f"WAM {spec.name} takes proprio of {spec.proprio_dim} floats; no mapping from a state of "
                    f"{state_dim} (known: identity, " + ", ".join(
                        f"{n} {s}->{d}" for n, (s, d, _) in PROPRIO_MAPS.items()) + ")")


def input_transform(spec: WamSpec, views: Mapping[str, str], image_orientation: str = "upright",
                    state_dim: int | None = None, state_key: str | None = None) -> WamInputTransform:
    """The transform from a source (its image keys per WAM view, the orientation it stores
    frames in, its state size) to `spec`'s WAM. Refuses what cannot be fed."""
    if image_orientation not in ORIENTATIONS:
        raise UserError(f"image orientation {image_orientation!r}: expected one of {ORIENTATIONS}")
    missing = [v for v in spec.views if v not in views]
    if missing:
        raise UserError(f"WAM {spec.name} takes views {spec.views}; no source image for {missing}")
    prep = spec.preprocessing
    return WamInputTransform(
        views={v: views[v] for v in spec.views}, image_orientation=image_orientation,
        flip=image_orientation != prep.get("image_orientation", "upright"),
        size=int(prep.get("size", 0)), crop=float(prep.get("crop", 1.0)), state_key=state_key,
        state_dim=state_dim, proprio=proprio_mapping(spec, state_dim))
