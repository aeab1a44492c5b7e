"""`wp-data serve wam WAM_DIR --port P`: the tiny WAM behind the Cosmos / World Pilot protocol.

Request and response are exactly Cosmos Policy's protocol (NVlabs/cosmos-policy,
`cosmos_policy/experiments/robot/`: `type: infer`, one frame:
primary, wrist, lang, proprio, flip_images -> action_chunk, future_image_latents,
future_primary, future_wrist, value), so a client written for a Cosmos Policy server works
here and ours works there. That is the two-view Panda case; a WAM trained on another rig's
cameras takes each of its views the same way, a uint8 image under the view's name (e.g.
`laptop`, `phone`), and answers `future_<view>`. The metadata says the views (`views`, in
the WAM's order; `view_keys`, the dataset camera each was trained on; `view_sizes`, the side
the WAM resizes each to), so a client can map its cameras by name; a request that lacks one
is refused, naming both lists. On top, the metadata advertises `batch_request: infer_batch`
and `max_batch`: the same fields with a leading batch axis (lang: one string or a list),
answered with batched arrays and, unless `return_images` is set, no decoded images.

One request computes at a time (a lock); a request whose compute, waiting for the lock
included, passes `timeout_s` gets a "compute timeout" error answer and the server stays up.
"""
from __future__ import annotations

import asyncio
import logging
from typing import Any

import numpy as np

from wp_data.core.errors import UserError
from wp_data.wire.protocol import ComputeLock, error_response, frame_limit, ok_response, serve
from wp_data.wam.interface import WamBatch

log = logging.getLogger(__name__)

BATCH_REQUEST = "infer_batch"
COMPUTE_TIMEOUT_S = 30.0
MAX_REQUEST_BYTES = 32_000_000   # a batch of 64 frames of two 224 px views is 19 MB
# request fields that are not views; a view of one of these names could not be sent
FIELDS = ("type", "lang", "proprio", "flip_images", "request_id", "return_images")


def wam_metadata(wam, timeout_s: float = COMPUTE_TIMEOUT_S, max_bytes: int = MAX_REQUEST_BYTES) -> dict:
    s = wam.spec
    return {"env": "wp_data_tiny_wam", "name": s.name, "chunk_size": s.horizon, "action_dim": s.action_dim,
            "views": s.views, "view_keys": s.view_keys,
            "view_sizes": {v: [s.preprocessing.get("size")] * 2 for v in s.views},   # after the WAM's own resize
            "latent_shape": s.latent_shape, "proprio_dim": s.proprio_dim,
            "weights_sha256": s.weights_sha256, "preprocessing": s.preprocessing,
            "trajectory_normalisation": s.trajectory_normalisation,
            "batch_request": BATCH_REQUEST, "max_batch": s.max_batch, "timeout_s": timeout_s,
            "max_request_bytes": max_bytes}


def check_view_names(spec) -> None:
    """Each view travels as a request field `<view>` and an answer field `future_<view>`."""
    bad = [v for v in spec.views if v in FIELDS or v == "image_latents"]
    if bad:
        raise UserError(f"WAM views {bad} cannot be served: the protocol's fields {list(FIELDS)} and "
                        "'future_image_latents' take those names")


def _image(request: dict, key: str, batched: bool) -> np.ndarray:
    img = request.get(key)
    ndim = 4 if batched else 3
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != ndim or img.shape[-1] != 3:
        got = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
        raise UserError(f"{key!r} must be a uint8 {'BxHxWx3' if batched else 'HxWx3'} array, got {got}")
    return img if batched else img[None]


def parse_request(request: dict, wam) -> tuple[WamBatch, bool]:
    """A protocol request -> (batch, batched?); bad fields raise UserError naming the field."""
    kind = request.get("type", "infer")
    if not isinstance(kind, str):   # an array here would make `not in` ambiguous, not an answer
        raise UserError(f"'type' must be a string ('infer' or '{BATCH_REQUEST}'), got {type(kind).__name__}")
    if kind not in ("infer", BATCH_REQUEST):
        raise UserError(f"unknown request type {kind!r} (use 'infer' or '{BATCH_REQUEST}')")
    batched = kind == BATCH_REQUEST
    views = wam.spec.views
    missing = [v for v in views if v not in request]
    if missing:
        sent = [k for k, x in request.items() if k not in FIELDS and isinstance(x, np.ndarray)]
        raise UserError(f"request views {sent} differ from the WAM's views {views} (lacks {missing}; "
                        "send each view as a uint8 image under its name)")
    images = {v: _image(request, v, batched) for v in views}
    n = len(images[views[0]])
    if any(len(x) != n for x in images.values()) or n == 0 or n > wam.spec.max_batch:
        counts = " / ".join(f"{len(x)} {v}" for v, x in images.items())
        raise UserError(f"batch of {counts} frames (1..{wam.spec.max_batch})")
    if request.get("flip_images"):
        images = {k: np.ascontiguousarray(v[:, ::-1, ::-1]) for k, v in images.items()}
    lang = request.get("lang", "")
    langs = [lang] * n if isinstance(lang, str) else list(lang) if isinstance(lang, (list, tuple)) else []
    if len(langs) != n or not all(isinstance(t, str) for t in langs):
        raise UserError(f"'lang' must be a string or {n} strings")
    proprio = request.get("proprio")
    if proprio is not None:
        try:
            proprio = np.asarray(proprio, np.float32).reshape(n, -1)
        except (TypeError, ValueError) as e:
            raise UserError(f"'proprio' must be {n} rows of floats: {e}") from None
        bad = np.argwhere(~np.isfinite(proprio))
        if len(bad):
            raise UserError(f"'proprio' must be finite: {len(bad)} NaN/Inf values, first at row {bad[0][0]} "
                            f"column {bad[0][1]}")
    return WamBatch(images, langs, proprio), batched


def compute_lock(timeout_s: float = COMPUTE_TIMEOUT_S) -> ComputeLock:
    return ComputeLock("WAM", timeout_s)


def handle(wam, request: dict, lock: ComputeLock | None = None) -> dict:
    rid = request.get("request_id")
    lock = lock or compute_lock()
    deadline = lock.deadline()
    try:
        batch, batched = parse_request(request, wam)
        want_images = not batched or bool(request.get("return_images"))
        with lock.held(deadline):
            out, future = wam.predict_with_images(batch) if want_images else (wam.predict(batch), None)
    except UserError as e:
        return error_response(str(e), rid)
    data: dict[str, Any] = {"action_chunk": out.trajectory.astype(np.float32),
                            "future_image_latents": out.latents.astype(np.float32),
                            "value": out.value.astype(np.float32)}
    if future is not None:
        data.update({f"future_{v}": future[v] for v in wam.spec.views})
    if not batched:
        data = {k: v[0] for k, v in data.items()}
        data["value"] = float(data["value"])
    return ok_response("inference_result", rid, data)


def serve_wam(wam_dir: str, host: str = "127.0.0.1", port: int = 8000, threads: int | None = None,
              ready=None, timeout_s: float = COMPUTE_TIMEOUT_S, wam=None, max_bytes: int = MAX_REQUEST_BYTES) -> None:
    """Load the tiny WAM (or serve `wam`, a loaded one) and serve it until interrupted; a
    request frame over `max_bytes` is refused (close 1009) before it is read."""
    import torch
    from wp_data.wam.tiny import TinyWam

    if threads:
        torch.set_num_threads(threads)
    if wam is None:
        wam = TinyWam.load(wam_dir, batch_size=TinyWam.max_batch)   # one request, one forward pass
    check_view_names(wam.spec)
    lock = compute_lock(timeout_s)
    asyncio.run(serve(lambda req: handle(wam, req, lock), wam_metadata(wam, timeout_s, max_bytes), host, port,
                      max_size=frame_limit(max_bytes), ready=ready, compute_timeout_s=timeout_s))
