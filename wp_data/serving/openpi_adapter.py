"""openpi's policy protocol, answered by `wp-data serve policy` beside World Pilot's.

openpi's `WebsocketClientPolicy(host, port)` reads the metadata map sent on connect, then
`infer(obs)` sends the bare observation map (msgpack with the same numpy convention as
wp_data.serving.protocol) and returns the bare reply map; a text frame is raised on the client as a
server error. Its LIBERO example sends

    {"observation/image": HxWx3 uint8, "observation/wrist_image": HxWx3 uint8,
     "observation/state": (8,) eef xyz + axis-angle + finger qpos 2, "prompt": str}

with both images upright (the raw render rotated 180 degrees: our LIBERO convention, see
libero_env) and reads `reply["actions"]`, a (K, 7) chunk of OSC deltas + gripper. So
openpi's LIBERO client runs against our policies unchanged.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from wp_data.errors import UserError

IMAGE, WRIST, STATE, PROMPT = "observation/image", "observation/wrist_image", "observation/state", "prompt"


def is_openpi_request(request: dict) -> bool:
    """An openpi observation map (it has no "type" and carries openpi's image key)."""
    return IMAGE in request and "type" not in request


def observation(request: dict) -> dict:
    """The policy observation (agentview, wrist, state, instruction) of an openpi request."""
    obs = {}
    for key, view in ((IMAGE, "agentview"), (WRIST, "wrist")):
        img = np.asarray(request.get(key))
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise UserError(f"{key} must be HxWx3 uint8, got {img.dtype} {img.shape}")
        obs[view] = img
    state = np.asarray(request.get(STATE, np.zeros(8)), np.float32).reshape(-1)
    if state.shape != (8,) or not np.isfinite(state).all():
        raise UserError(f"{STATE} must be 8 finite floats, got shape {state.shape}")
    prompt = request.get(PROMPT)
    if not isinstance(prompt, str):
        raise UserError(f"{PROMPT} must be a string")
    obs.update(state=state, instruction=prompt)
    return obs


def answer(policy, request: dict, acquire: Callable[[], None], release: Callable[[], None]) -> dict | str:
    """`{"actions": (K, 7) float32}`, or a text frame naming what was wrong (openpi's errors).
    `acquire` takes the policy (raising UserError past the request's deadline), `release` frees it."""
    try:
        obs = observation(request)
        acquire()
        try:
            actions = np.asarray(policy.act(obs), np.float32).reshape(-1, 7)
        finally:
            release()
    except (UserError, TypeError, ValueError) as e:
        return f"wp_data policy server: {e}"
    return {"actions": actions}
