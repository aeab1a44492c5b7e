"""`wp-data serve policy`: a trained policy behind the Cosmos / World Pilot websocket protocol.

On connect the server sends metadata (chunk_size, action_dim, views order, image
orientation). Requests:

- `{"type": "infer", "examples": [{"image": [wrist, agentview] HxWx3 uint8 (upright),
  "lang": str, "state": 8 floats}], "request_id": any}` -> `{"status": "ok", "ok": True,
  "type": "inference_result", "request_id", "data": {"normalized_actions": (B, K, 7) f32}}`.
  The actions are in the controller's own units (the OSC_POSE controller's input range
  [-1, 1], gripper -1 open / +1 close), i.e. what the robot executes.
- `{"type": "reset"}` starts a new episode (fresh sampling noise).
- openpi's bare observation map (`observation/image`, ..., `prompt`) -> `{"actions": (K, 7)}`,
  so openpi's LIBERO client works unchanged (wp_data.sim.openpi_adapter).

Bad requests get an error response naming what was wrong; the connection stays usable.
Bound to 127.0.0.1 unless --host says otherwise.
"""
from __future__ import annotations

import asyncio
import threading
from typing import Any, Callable

import numpy as np

from wp_data.errors import UserError
from wp_data.protocol import error_response
from wp_data.sim import openpi_adapter
from wp_data.sim.policies import VIEWS, CheckpointPolicy, RandomPolicy, ZeroPolicy


def load_served_policy(checkpoint: str, wam: str | None = None):
    """A run folder through the trainer's runtime; `zero` / `random` for protocol checks."""
    if checkpoint == "zero":
        return ZeroPolicy()
    if checkpoint == "random":
        return RandomPolicy()
    return CheckpointPolicy(checkpoint, wam)


def metadata_for(policy, checkpoint: str) -> dict:
    inner = getattr(policy, "policy", None)
    meta = dict(getattr(inner, "metadata", {}) or {})
    return {"env": "wp_data_policy", "policy": checkpoint,
            "chunk_size": int(meta.get("horizon", getattr(policy, "chunk", 0)) or 0),
            "action_dim": 7, "state_dim": 8, "views": VIEWS, "image_orientation": "upright",
            "action_space": "osc_delta_normalized"}


def _example_obs(example: Any, i: int) -> dict:
    if not isinstance(example, dict):
        raise UserError(f"examples[{i}] must be a map, got {type(example).__name__}")
    images = example.get("image")
    if not isinstance(images, (list, tuple)) or len(images) != len(VIEWS):
        raise UserError(f"examples[{i}].image must be a list of {len(VIEWS)} views {VIEWS}")
    obs = {}
    for view, img in zip(VIEWS, images):
        img = np.asarray(img)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise UserError(f"examples[{i}].image[{view}] must be HxWx3 uint8, got {img.dtype} {img.shape}")
        obs[view] = img
    lang = example.get("lang")
    if not isinstance(lang, str):
        raise UserError(f"examples[{i}].lang must be a string")
    state = np.asarray(example.get("state", np.zeros(8)), np.float32).reshape(-1)
    if state.shape != (8,) or not np.isfinite(state).all():
        raise UserError(f"examples[{i}].state must be 8 finite floats, got shape {state.shape}")
    obs.update(state=state, instruction=lang)
    return obs


def policy_handler(policy) -> Callable[[dict], dict]:
    """The request -> response function (serialised: a policy holds per-episode state)."""
    lock = threading.Lock()

    def handle(request: dict) -> dict | str:
        if openpi_adapter.is_openpi_request(request):
            return openpi_adapter.answer(policy, request, lock)
        rid = request.get("request_id")
        kind = request.get("type", "infer")
        try:
            if not isinstance(kind, str):
                raise UserError(f"'type' must be a string (infer, reset), got {type(kind).__name__}")
            if kind == "reset":
                with lock:
                    policy.reset()
                return {"status": "ok", "ok": True, "type": "reset", "request_id": rid}
            if kind != "infer":
                raise UserError(f"unknown request type {kind!r} (infer, reset)")
            examples = request.get("examples")
            if not isinstance(examples, list) or not examples:
                raise UserError("request needs a non-empty list 'examples'")
            try:
                observations = [_example_obs(e, i) for i, e in enumerate(examples)]
            except (TypeError, ValueError) as e:   # numpy could not convert a field
                raise UserError(f"examples: a field has the wrong type: {e}") from None
            with lock:
                chunks = [np.asarray(policy.act(o), np.float32).reshape(-1, 7) for o in observations]
        except UserError as e:
            return error_response(str(e), rid)
        return {"status": "ok", "ok": True, "type": "inference_result", "request_id": rid,
                "data": {"normalized_actions": np.stack(chunks)}}

    return handle


def serve_policy(checkpoint: str, host: str = "127.0.0.1", port: int = 8001, wam: str | None = None,
                 ready: Callable[[int], None] | None = None) -> None:
    """Load the policy and serve it until interrupted."""
    policy = load_served_policy(checkpoint, wam)

    def announce(bound: int) -> None:
        print(f"serving policy {checkpoint} on ws://{host}:{bound}", flush=True)
        if ready:
            ready(bound)

    from wp_data.protocol import serve
    try:
        asyncio.run(serve(policy_handler(policy), metadata_for(policy, checkpoint), host, port, ready=announce))
    except OSError as e:
        raise UserError(f"cannot listen on {host}:{port}: {e}") from None
