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

Which request key feeds which camera is data (`OPENPI_KEYS`: LIBERO's two keys for the
Panda's camera names, `observation/images/<camera>` for any other); the state and action
dims are the policy's (`PolicyIO`), so a Panda/LIBERO run answers (K, 7) to an (8,) state.
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np

from wp_data.errors import UserError
from wp_data.policy_io import ActionChunk, CheckState, PolicyIO

IMAGE, WRIST, STATE, PROMPT = "observation/image", "observation/wrist_image", "observation/state", "prompt"
# camera name -> openpi request key: LIBERO's keys under our sim names and the LeRobot LIBERO names
OPENPI_KEYS = {"agentview": IMAGE, "image": IMAGE, "wrist": WRIST, "wrist_image": WRIST}


def image_key(camera: str) -> str:
    """The openpi request key that carries `camera`."""
    return OPENPI_KEYS.get(camera, f"observation/images/{camera}")


def is_openpi_request(request: dict) -> bool:
    """An openpi observation map (it has no "type" and carries openpi's `observation/...` keys)."""
    return "type" not in request and any(isinstance(k, str) and k.startswith("observation/") for k in request)


def observation(request: dict, io: PolicyIO) -> dict:
    """The policy observation (each camera by name, state, instruction) of an openpi request."""
    obs = {}
    for view in io.cameras:
        key = image_key(view)
        img = np.asarray(request.get(key))
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise UserError(f"{key} must be HxWx3 uint8, got {img.dtype} {img.shape}")
        obs[view] = img
    state = CheckState(io.state_dim, STATE)({"state": request[STATE]} if STATE in request else {})["state"]
    prompt = request.get(PROMPT)
    if not isinstance(prompt, str):
        raise UserError(f"{PROMPT} must be a string")
    obs.update(state=state, instruction=prompt)
    return obs


def answer(policy, io: PolicyIO, request: dict, acquire: Callable[[], None],
           release: Callable[[], None]) -> dict | str:
    """`{"actions": (K, action_dim) float32}`, or a text frame naming what was wrong (openpi's
    errors). `acquire` takes the policy (raising UserError past the request's deadline), `release` frees it."""
    try:
        obs = observation(request, io)
        acquire()
        try:
            start = time.perf_counter()
            actions = ActionChunk(io.action_dim)({"actions": policy.act(obs)})["actions"]
            infer_ms = 1000 * (time.perf_counter() - start)
        finally:
            release()
    except (UserError, TypeError, ValueError) as e:
        return f"wp_data policy server: {e}"
    return {"actions": actions, "server_timing": {"infer_ms": infer_ms}}   # as openpi's server reports it
