"""Priors from a live observation (eval, `serve policy`, `probe`), fed like precompute fed the cache.

A live observation is a map: each camera by name (HxWx3 uint8, stored as `image_orientation`
says; the simulator's are upright), "state" and "instruction". `LivePriors` builds the WAM
input transform from the WAM's spec and those names, so a frame seen live and the same
frame read from the dataset reach the WAM as the same inputs.
"""
from __future__ import annotations

import numpy as np

from wp_data.core.errors import UserError
from wp_data.core.outputs import require_finite
from wp_data.embodiments import wam_cameras
from wp_data.wam.interface import Wam, WamOutput, WamSpec, check_wam_output
from wp_data.wam.transform import input_transform

# the WAM's view names -> our camera names, when the cache does not record its dataset keys:
# the simulated robots' (wp_data/embodiments/)
LIVE_CAMERA = wam_cameras()
IMAGE_PREFIX = "observation.images."   # a dataset camera key is this + the camera name


def live_cameras(trained_wam: dict | None) -> dict[str, str]:
    """WAM view -> live camera: the dataset keys the cache recorded, without the prefix."""
    views = ((trained_wam or {}).get("preprocessing") or {}).get("views")
    if not views:
        return dict(LIVE_CAMERA)
    return {v: _camera(key) for v, key in views.items()}


def spec_cameras(spec: WamSpec) -> dict[str, str]:
    """WAM view -> live camera for a WAM on its own (`probe`, no cache): the simulator's camera
    for a Cosmos view, else the camera the WAM was trained on (its `view_keys`), else the view's
    own name (a WAM trained on `laptop` sees the live `laptop`)."""
    keys = spec.view_keys or {}
    return {v: LIVE_CAMERA.get(v) or _camera(keys.get(v, v)) for v in spec.views}


def _camera(key: str) -> str:
    return key[len(IMAGE_PREFIX):] if key.startswith(IMAGE_PREFIX) else key


class LivePriors:
    """`priors(obs) -> WamOutput` for one live observation; the answer is checked (shapes,
    finite values)."""

    def __init__(self, wam: Wam, cameras: dict[str, str] | None = None, state_dim: int | None = None,
                 image_orientation: str = "upright"):
        self.wam = wam
        self.transform = input_transform(wam.spec, cameras or spec_cameras(wam.spec), image_orientation,
                                         state_dim if wam.spec.proprio_dim else None, "state")

    def __call__(self, obs: dict) -> WamOutput:
        t, spec = self.transform, self.wam.spec
        missing = [k for k in [*t.views.values(), "instruction"] + (["state"] if t.proprio else []) if k not in obs]
        if missing:
            raise UserError(f"WAM input: observation lacks {missing} (has {sorted(obs)})")
        state = np.asarray(obs["state"], np.float32).reshape(1, -1) if t.proprio else None
        batch = t.apply({k: np.asarray(obs[k], np.uint8)[None] for k in t.views.values()}, state,
                        [obs["instruction"]])
        out = check_wam_output(spec, self.wam.predict(batch), 1, f"WAM {spec.name}")
        for key in ("latents", "trajectory", "value"):
            require_finite(getattr(out, key), f"WAM {spec.name}: online {key}")
        return out
