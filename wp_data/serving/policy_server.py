"""`wp-data serve policy`: a trained policy behind the Cosmos / World Pilot websocket protocol.

The request schema is the dataset's: the policy's `io` (wp_data.policies.io.PolicyIO,
built from the run's shard manifest; `zero` / `random` speak the robosuite Panda's) names
the cameras and the state and action dims. On connect the server sends metadata (chunk_size,
views in request order, state_dim / action_dim and their names, image orientation, the
per-request limits). Requests:

- `{"type": "infer", "examples": [{"image": one HxWx3 uint8 (upright) per camera, a list in
  `views` order or a map by camera name, "lang": str, "state": state_dim floats}],
  "request_id": any}` -> `{"status": "ok", "ok": True, "type": "inference_result",
  "request_id", "data": {"normalized_actions": (B, K, action_dim) f32, "server_timing":
  {"infer_ms", "wam_ms"}}}` (what the answer cost here, for the client's profile). The actions are in
  the robot's own units, i.e. what it executes (for the Panda runs: the OSC_POSE controller's
  input range [-1, 1], gripper -1 open / +1 close).
- `{"type": "reset"}` starts a new episode (fresh sampling noise).
- openpi's bare observation map (`observation/image`, ..., `prompt`) -> `{"actions": (K, action_dim)}`,
  so openpi's LIBERO client works unchanged (wp_data.wire.openpi).

Bad requests get an error response naming what was wrong; the connection stays usable.
One client cannot hold the policy for others: a request carries at most `max_examples`
examples and `max_bytes` of arrays, and its compute (waiting for the policy included)
stops after `timeout_s` with an error answer: between examples the handler checks it, and a
single `act` that hangs is answered by the server (`protocol.serve`'s compute timeout, a
grace later) while the connection and the server stay up. Bound to 127.0.0.1 unless
--host says otherwise.
"""
from __future__ import annotations

import asyncio
import time
from typing import Any, Callable

import numpy as np

from wp_data.core.errors import UserError
from wp_data.wire.protocol import ComputeLock, error_response, frame_limit, ok_response
from wp_data.wire import openpi
from wp_data.policies.adapters import CheckpointPolicy, RandomPolicy, ZeroPolicy
from wp_data.policies.io import ActionChunk, CheckState, PolicyIO


MAX_EXAMPLES = 16                      # a closed loop sends 1; a batched evaluator a few envs
MAX_REQUEST_BYTES = 16_000_000         # 16 examples of two 224 px views are 4.8 MB
COMPUTE_TIMEOUT_S = 10.0
GRACE_S = 0.5                          # the handler's own, more precise timeout answers first


def load_served_policy(checkpoint: str, wam: str | None = None):
    """A run folder through the trainer's runtime; `zero` / `random` (the robosuite Panda's
    interface) for protocol checks."""
    if checkpoint == "zero":
        return ZeroPolicy()
    if checkpoint == "random":
        return RandomPolicy()
    return CheckpointPolicy(checkpoint, wam)


def metadata_for(policy, checkpoint: str, max_examples: int = MAX_EXAMPLES, max_bytes: int = MAX_REQUEST_BYTES,
                 timeout_s: float = COMPUTE_TIMEOUT_S) -> dict:
    io: PolicyIO = policy.io
    inner = getattr(policy, "policy", None)    # a run folder's runtime Policy
    meta = dict(inner.metadata) if inner is not None else {}
    return {"env": "wp_data_policy", "policy": checkpoint, **io.describe(),
            "chunk_size": int(meta.get("horizon", io.chunk) or 0), "image_orientation": "upright",
            "action_space": "robot_units",
            "max_examples": max_examples, "max_request_bytes": max_bytes, "timeout_s": timeout_s,
            "priors": meta.get("priors"), "wam": bool(meta.get("wam"))}


def _example_images(images: Any, i: int, cameras: tuple[str, ...]) -> dict:
    """One image per camera: a list in `cameras` order, or a map by camera name."""
    if isinstance(images, dict):
        missing = [c for c in cameras if c not in images]
        if missing:
            raise UserError(f"examples[{i}].image lacks cameras {missing} (the policy's views: {list(cameras)})")
        images = [images[c] for c in cameras]
    if not isinstance(images, (list, tuple)) or len(images) != len(cameras):
        raise UserError(f"examples[{i}].image must be a list of {len(cameras)} views {list(cameras)} "
                        "or a map by camera name")
    obs = {}
    for view, img in zip(cameras, images):
        img = np.asarray(img)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise UserError(f"examples[{i}].image[{view}] must be HxWx3 uint8, got {img.dtype} {img.shape}")
        obs[view] = img
    return obs


def _example_obs(example: Any, i: int, io: PolicyIO) -> dict:
    if not isinstance(example, dict):
        raise UserError(f"examples[{i}] must be a map, got {type(example).__name__}")
    obs = _example_images(example.get("image"), i, io.cameras)
    lang = example.get("lang")
    if not isinstance(lang, str):
        raise UserError(f"examples[{i}].lang must be a string")
    obs.update(CheckState(io.state_dim, f"examples[{i}].state")({k: v for k, v in example.items() if k == "state"}),
               instruction=lang)
    return obs


def openpi_observation(request: dict, io: PolicyIO) -> dict:
    """The policy observation (each camera by name, state, instruction) of an openpi request."""
    obs = {}
    for view in io.cameras:
        key = openpi.image_key(view)
        img = np.asarray(request.get(key))
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise UserError(f"{key} must be HxWx3 uint8, got {img.dtype} {img.shape}")
        obs[view] = img
    state = CheckState(io.state_dim, openpi.STATE)({"state": request[openpi.STATE]} if openpi.STATE in request else {})["state"]
    prompt = request.get(openpi.PROMPT)
    if not isinstance(prompt, str):
        raise UserError(f"{openpi.PROMPT} must be a string")
    obs.update(state=state, instruction=prompt)
    return obs


def openpi_answer(policy, io: PolicyIO, request: dict, acquire: Callable[[], None],
           release: Callable[[], None]) -> dict | str:
    """`{"actions": (K, action_dim) float32}`, or a text frame naming what was wrong (openpi's
    errors). `acquire` takes the policy (raising UserError past the request's deadline), `release` frees it."""
    try:
        obs = openpi_observation(request, io)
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


def _request_bytes(observations: list[dict]) -> int:
    return sum(v.nbytes for o in observations for v in o.values() if isinstance(v, np.ndarray))


def too_big(size: int, max_bytes: int) -> str:
    return (f"request carries {size / 1e6:.1f} MB of arrays; this server takes at most {max_bytes / 1e6:.1f} MB "
            "per request")


def policy_handler(policy, max_examples: int = MAX_EXAMPLES, max_bytes: int = MAX_REQUEST_BYTES,
                   timeout_s: float = COMPUTE_TIMEOUT_S) -> Callable[[dict], dict]:
    """The request -> response function (serialised: a policy holds per-episode state).

    A request over `max_examples` examples or `max_bytes` of arrays is refused before any
    compute; one whose compute, waiting for the policy included, passes `timeout_s` gets an
    error answer instead of its actions (checked between examples)."""
    lock = ComputeLock("policy", timeout_s)
    io: PolicyIO = policy.io
    chunk = ActionChunk(io.action_dim)

    def act_all(observations: list[dict], deadline: float) -> list[np.ndarray]:
        with lock.held(deadline):
            chunks = []
            for o in observations:
                if time.monotonic() > deadline:
                    raise UserError(f"compute timeout: {len(chunks)} of {len(observations)} examples done in "
                                    f"{timeout_s:g} s; send fewer examples per request")
                chunks.append(chunk({"actions": policy.act(o)})["actions"])
            return chunks

    def handle(request: dict) -> dict | str:
        deadline = lock.deadline()
        if openpi.is_openpi_request(request):
            size = _request_bytes([request])
            if size > max_bytes:
                return f"wp_data policy server: {too_big(size, max_bytes)}"
            return openpi_answer(policy, io, request, lambda: lock.acquire(deadline), lock.release)
        rid = request.get("request_id")
        kind = request.get("type", "infer")
        try:
            if not isinstance(kind, str):
                raise UserError(f"'type' must be a string (infer, reset), got {type(kind).__name__}")
            if kind == "reset":
                with lock.held(deadline):
                    policy.reset()
                return ok_response("reset", rid)
            if kind != "infer":
                raise UserError(f"unknown request type {kind!r} (infer, reset)")
            examples = request.get("examples")
            if not isinstance(examples, list) or not examples:
                raise UserError("request needs a non-empty list 'examples'")
            if len(examples) > max_examples:
                raise UserError(f"request holds {len(examples)} examples; this server takes at most {max_examples} "
                                "per request (send several requests)")
            try:
                observations = [_example_obs(e, i, io) for i, e in enumerate(examples)]
            except (TypeError, ValueError) as e:   # numpy could not convert a field
                raise UserError(f"examples: a field has the wrong type: {e}") from None
            size = _request_bytes(observations)
            if size > max_bytes:
                raise UserError(too_big(size, max_bytes))
            start, wam_before = time.perf_counter(), _wam_seconds(policy)
            chunks = act_all(observations, deadline)
            # what the answer cost here, so a client can tell its transport from our compute
            timing = {"infer_ms": 1000 * (time.perf_counter() - start),
                      "wam_ms": 1000 * (_wam_seconds(policy) - wam_before)}
        except UserError as e:
            return error_response(str(e), rid)
        return ok_response("inference_result", rid, {"normalized_actions": np.stack(chunks), "server_timing": timing})

    return handle


def _wam_seconds(policy) -> float:
    return float(policy.seconds.get("wam", 0.0))


def serve_policy(checkpoint: str, host: str = "127.0.0.1", port: int = 8001, wam: str | None = None,
                 ready: Callable[[int], None] | None = None, max_examples: int = MAX_EXAMPLES,
                 max_bytes: int = MAX_REQUEST_BYTES, timeout_s: float = COMPUTE_TIMEOUT_S, policy=None) -> None:
    """Load the policy (or serve `policy`, a loaded one) until interrupted (limits per
    request: see `policy_handler`)."""
    policy = policy if policy is not None else load_served_policy(checkpoint, wam)

    def announce(bound: int) -> None:
        print(f"serving policy {checkpoint} on ws://{host}:{bound}", flush=True)
        if ready:
            ready(bound)

    from wp_data.wire.protocol import serve
    try:
        asyncio.run(serve(policy_handler(policy, max_examples, max_bytes, timeout_s),
                          metadata_for(policy, checkpoint, max_examples, max_bytes, timeout_s), host, port,
                          max_size=frame_limit(max_bytes), ready=announce, compute_timeout_s=timeout_s + GRACE_S))
    except OSError as e:
        raise UserError(f"cannot listen on {host}:{port}: {e}") from None
