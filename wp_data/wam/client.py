"""A Cosmos-protocol WAM client that keeps the server busy.

`RemoteWam(url)` is a `Wam` (open it with `wp_data.wam.open.open_wam`): it reads the server's metadata, batches frames
into `infer_batch` requests when the server advertises them (else one `infer` per frame,
as a Cosmos Policy server expects), and keeps up to `in_flight` requests on the wire so
the server never waits for a round trip. A disconnect, timeout, malformed answer or error
reply reconnects and resends what is unanswered, at most `retries` times per call; then
the call fails with one clear line naming the server (the caller adds the episode).
Images go as given: orientation is the input transform's job, so `flip_images` is False.
Each of the WAM's views (the metadata's `views`; a Cosmos server that names none has
wrist and primary) travels under its own name, so a WAM trained on any rig's cameras
is served the same way; the metadata's `view_keys` (the dataset cameras it was trained on)
go into the spec, where precompute maps the dataset's cameras by them. A request never
passes the server's `max_request_bytes`: large frames go in fewer per request.
"""
from __future__ import annotations

import logging
from collections import deque

import numpy as np

from wp_data.core.errors import UserError
from wp_data.wire.protocol import Client
from wp_data.wam.interface import WAM_VIEWS, WamBackend, WamBatch, WamOutput, WamSpec, check_wam_output

log = logging.getLogger(__name__)

# What a Cosmos Policy server (NVlabs/cosmos-policy, LIBERO settings) does not say in its metadata.
COSMOS_DEFAULTS = {"latent_shape": [2, 16, 28, 28], "proprio_dim": 9,
                   "preprocessing": {"size": 224, "crop": 0.9, "flip": False, "image_orientation": "upright"}}


class WamChanged(UserError):
    """The server behind the URL now runs a different model."""


def spec_from_metadata(meta: dict, url: str) -> WamSpec:
    try:
        return WamSpec(name=str(meta.get("name") or meta.get("env") or url), horizon=int(meta["chunk_size"]),
                       action_dim=int(meta["action_dim"]),
                       latent_shape=list(meta.get("latent_shape") or COSMOS_DEFAULTS["latent_shape"]),
                       views=list(meta.get("views") or WAM_VIEWS),
                       view_keys={str(v): str(k) for v, k in (meta.get("view_keys") or {}).items()},
                       proprio_dim=meta.get("proprio_dim", COSMOS_DEFAULTS["proprio_dim"]),
                       weights_sha256=meta.get("weights_sha256"),
                       preprocessing=dict(meta.get("preprocessing") or COSMOS_DEFAULTS["preprocessing"]),
                       trajectory_normalisation=dict(meta.get("trajectory_normalisation") or {}),
                       max_batch=int(meta.get("max_batch", 1)) if meta.get("batch_request") else 1)
    except (KeyError, TypeError, ValueError) as e:
        raise UserError(f"{url}: server metadata is not a WAM's ({e!r}; got keys {sorted(meta)})") from None


class RemoteWam(WamBackend):
    def __init__(self, url: str, batch_size: int = 32, in_flight: int = 4, retries: int = 3,
                 timeout_s: float = 60.0):
        self.url, self.in_flight, self.retries, self.timeout_s = url, max(1, in_flight), retries, timeout_s
        self._client: Client | None = None
        self._connect()
        self.batched = bool(self.metadata.get("batch_request"))
        self.batch_size = max(1, min(batch_size, self.spec.max_batch)) if self.batched else 1
        self._next_id = 0

    def _connect(self) -> None:
        if self._client is not None:
            try:
                self._client.close()
            except Exception:
                pass
        self._client = None
        self._client = Client(self.url, timeout_s=self.timeout_s)
        meta = self._client.metadata
        if not isinstance(meta, dict):
            raise UserError(f"{self.url}: server metadata is not a map")
        spec = spec_from_metadata(meta, self.url)
        old = getattr(self, "spec", None)
        if old is not None and (spec.name, spec.weights_sha256) != (old.name, old.weights_sha256):
            # a reconnect reached another model: its priors must not mix into this cache
            self._client.close()
            self._client = None
            raise WamChanged(f"{self.url}: after reconnecting the server runs {spec.name} "
                            f"{str(spec.weights_sha256)[:12]}, not {old.name} {str(old.weights_sha256)[:12]}")
        self.metadata, self.spec = meta, spec

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def request(self, batch: WamBatch, start: int, stop: int) -> dict:
        """The protocol request for frames [start, stop) of `batch`: each view under its name."""
        self._next_id += 1
        if not self.batched:
            return {"type": "infer", **{v: batch.images[v][start] for v in self.spec.views},
                    "lang": batch.instructions[start],
                    "proprio": None if batch.proprio is None else [float(x) for x in batch.proprio[start]],
                    "flip_images": False, "request_id": self._next_id}
        return {"type": self.metadata["batch_request"], **{v: batch.images[v][start:stop] for v in self.spec.views},
                "lang": batch.instructions[start:stop],
                "proprio": None if batch.proprio is None else np.ascontiguousarray(batch.proprio[start:stop]),
                "flip_images": False, "request_id": self._next_id}

    def frames_per_request(self, batch: WamBatch) -> int:
        """`batch_size`, or fewer where the frames are large: a request over the server's
        `max_request_bytes` would be refused unread (close 1009) on every retry."""
        missing = [v for v in self.spec.views if v not in batch.images]
        if missing:
            raise UserError(f"{self.url}: the WAM takes views {self.spec.views}, the batch has {list(batch.images)}")
        limit = self.metadata.get("max_request_bytes")
        if not self.batched or not isinstance(limit, int) or len(batch) == 0:
            return self.batch_size
        frame = sum(batch.images[v][0].nbytes for v in self.spec.views)
        frame += 0 if batch.proprio is None else batch.proprio[0].nbytes
        if frame > limit:
            raise UserError(f"{self.url}: one frame of views {self.spec.views} is {frame} bytes, over the server's "
                            f"max_request_bytes {limit} (serve it with a larger --max-mb)")
        return max(1, min(self.batch_size, limit // frame))

    def _parse(self, response: dict, n: int) -> WamOutput:
        if not response.get("ok", response.get("status") == "ok"):
            raise UserError(f"server error: {response.get('error') or response.get('status')}")
        data = response.get("data")
        if not isinstance(data, dict):
            raise UserError("response has no 'data' map")
        try:
            arrays = [np.asarray(data[k], np.float32) for k in ("future_image_latents", "action_chunk", "value")]
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"malformed response data: {e!r}") from None
        if not self.batched:
            arrays = [a[None] for a in arrays[:2]] + [arrays[2].reshape(1)]
        return check_wam_output(self.spec, WamOutput(*arrays), n, self.url)

    def predict(self, batch: WamBatch) -> WamOutput:
        """Every frame of `batch`, in requests of `frames_per_request`, `in_flight` at a time, retried."""
        step = self.frames_per_request(batch)
        spans = [(s, min(s + step, len(batch))) for s in range(0, len(batch), step)]
        results: dict[int, WamOutput] = {}
        failures = 0
        while len(results) < len(spans):
            try:
                self._pipeline(batch, spans, results)
            except Exception as e:  # disconnect, timeout, malformed or error reply: reconnect, resend the rest
                failures += 1
                msg = str(e).splitlines()[0] if str(e) else type(e).__name__
                if failures > self.retries:
                    raise UserError(f"{self.url}: WAM server failed {failures} times (last: {msg}); giving up"
                                    ) from None
                log.warning("%s: %s; reconnecting (%d/%d)", self.url, msg, failures, self.retries)
                try:
                    self._connect()
                except WamChanged:
                    raise
                except UserError as ce:
                    log.warning("%s", ce)
        return WamOutput.concat([results[i] for i in range(len(spans))])

    def _pipeline(self, batch: WamBatch, spans: list[tuple[int, int]], results: dict) -> None:
        if self._client is None:
            self._connect()
        todo = deque(i for i in range(len(spans)) if i not in results)
        pending: deque[tuple[int, int]] = deque()   # (span number, request id), in send order
        while todo or pending:
            while todo and len(pending) < self.in_flight:
                i = todo.popleft()
                req = self.request(batch, *spans[i])
                self._client.send(req)
                pending.append((i, req["request_id"]))
            i, rid = pending.popleft()
            response = self._client.receive()
            if response.get("request_id") not in (rid, None):
                raise UserError(f"response for request {response.get('request_id')}, expected {rid}")
            results[i] = self._parse(response, spans[i][1] - spans[i][0])
