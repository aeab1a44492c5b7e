"""The Cosmos / World Pilot serving protocol: websockets + msgpack with numpy arrays.

Arrays travel as openpi-style msgpack_numpy maps whose keys are msgpack BYTES:
{b"__ndarray__": True, b"data": bytes, b"dtype": str, b"shape": list}; numpy scalars as
{b"__npgeneric__": True, b"data": value, b"dtype": str}. Object, void and complex dtypes
are refused in both directions. On connect the server sends a metadata map; then each
request map gets one response map. Both `serve wam` and `serve policy` use this module.
"""
from __future__ import annotations

import asyncio
import logging
import threading
import time
from contextlib import contextmanager
from typing import Any, Callable, Iterator

import msgpack
import numpy as np

from wp_data.core.errors import UserError

log = logging.getLogger(__name__)

MAX_MESSAGE_BYTES = 64 * 1024 * 1024   # a 2-view 224 px batch of 64 frames fits easily
FRAMING_BYTES = 1_000_000              # msgpack keys, strings and lists around a request's arrays
_REFUSED_KINDS = "OVc"                 # object, void, complex


class ProtocolError(UserError):
    pass


def _check_dtype(dtype: np.dtype) -> None:
    if dtype.kind in _REFUSED_KINDS:
        raise ProtocolError(f"refused numpy dtype {dtype.str!r} (object, void and complex are not allowed)")


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype)
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(),
                b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype)
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        try:
            dtype = np.dtype(obj[b"dtype"])
            _check_dtype(dtype)
            shape = tuple(int(s) for s in obj[b"shape"])
            data = obj[b"data"]
            if any(s < 0 for s in shape) or int(np.prod(shape, dtype=np.int64)) * dtype.itemsize != len(data):
                raise ProtocolError(f"array payload of {len(data)} bytes does not match shape {shape} {dtype.str}")
            return np.frombuffer(data, dtype=dtype).reshape(shape)
        except (KeyError, TypeError, ValueError) as e:
            raise ProtocolError(f"malformed array: {e}") from None
    if b"__npgeneric__" in obj:
        try:
            dtype = np.dtype(obj[b"dtype"])
            _check_dtype(dtype)
            return dtype.type(obj[b"data"])
        except (KeyError, TypeError, ValueError) as e:
            raise ProtocolError(f"malformed numpy scalar: {e}") from None
    return obj


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    except ProtocolError:
        raise
    except Exception as e:  # msgpack raises several unrelated types on garbage
        raise ProtocolError(f"malformed msgpack message: {type(e).__name__}: {e}") from None


def frame_limit(max_array_bytes: int) -> int:
    """The websocket frame limit (`serve`'s max_size) for requests of `max_array_bytes` of arrays."""
    return max_array_bytes + FRAMING_BYTES


def error_response(message: str, request_id: Any = None) -> dict:
    return {"status": "error", "ok": False, "type": "error", "request_id": request_id, "error": message}


def ok_response(kind: str, request_id: Any = None, data: dict | None = None) -> dict:
    """The success envelope both servers answer with: `type` says what was done."""
    reply = {"status": "ok", "ok": True, "type": kind, "request_id": request_id}
    if data is not None:
        reply["data"] = data
    return reply


class ComputeLock:
    """One compute at a time (a model, or a policy with per-episode state); a request that
    cannot get it before its deadline is refused with a "compute timeout" UserError."""

    def __init__(self, what: str, timeout_s: float):
        self.what, self.timeout_s, self._lock = what, timeout_s, threading.Lock()

    def deadline(self) -> float:
        """When a request arriving now must be done, waiting for the lock included."""
        return time.monotonic() + self.timeout_s

    def acquire(self, deadline: float) -> None:
        if not self._lock.acquire(timeout=max(0.0, deadline - time.monotonic())):
            raise UserError(f"compute timeout: the {self.what} stayed busy with other requests for "
                            f"{self.timeout_s:g} s")

    def release(self) -> None:
        self._lock.release()

    @contextmanager
    def held(self, deadline: float) -> Iterator[None]:
        self.acquire(deadline)
        try:
            yield
        finally:
            self.release()


def decode_request(raw: bytes | str) -> dict:
    """One request frame -> its map; anything else raises ProtocolError (the server then
    answers with an error and closes the connection)."""
    if isinstance(raw, str):
        raise ProtocolError("text frames are not part of the protocol; send msgpack bytes")
    request = unpackb(raw)
    if not isinstance(request, dict):
        raise ProtocolError(f"a request must be a map, got {type(request).__name__}")
    return request


def respond(handler: Callable[[dict], dict | str], request: dict) -> bytes | str:
    """The packed answer to a decoded request. A handler exception or an answer that cannot
    be packed becomes an error answer: the server answers, it does not die."""
    request_id = request.get("request_id")
    try:
        response = handler(request)
        if isinstance(response, str):   # a text frame: how openpi's servers report an error
            return response
        return packb(response)
    except Exception as e:
        log.exception("handler failed")
        try:
            return packb(error_response(f"{type(e).__name__}: {e}", request_id))
        except Exception:   # e.g. an unpackable request_id
            return packb(error_response(f"{type(e).__name__}: {e}"))


async def serve(handler: Callable[[dict], dict], metadata: dict, host: str = "127.0.0.1",
                port: int = 8000, max_size: int = MAX_MESSAGE_BYTES, idle_timeout_s: float = 300.0,
                ready: Callable[[int], None] | None = None, compute_timeout_s: float | None = None) -> None:
    """Serve `handler(request) -> response` until cancelled.

    A malformed request gets an error response and the connection is closed; a frame over
    `max_size` bytes is refused from its header, unread (close code 1009, message too big);
    a handler exception gets an error response and the connection stays open. Never crashes
    the server. `ready(port)` is called once listening (port 0 picks a free one).

    A handler still busy after `compute_timeout_s` gets a "compute timeout" error answer and
    the connection serves the next request; Python cannot stop the stuck thread, so its
    result is dropped when it comes (the handler's own lock keeps it from running twice).
    """
    import websockets

    async def connection(ws) -> None:
        await ws.send(packb(metadata))
        while True:
            try:
                raw = await asyncio.wait_for(ws.recv(), timeout=idle_timeout_s)
            except (asyncio.TimeoutError, websockets.ConnectionClosed):
                return
            try:   # off the event loop: a big request must not stall the other connections
                request = await asyncio.get_running_loop().run_in_executor(None, decode_request, raw)
            except ProtocolError as e:
                try:
                    await ws.send(packb(error_response(str(e))))
                    await ws.close(code=1003, reason="malformed request")
                except websockets.ConnectionClosed:
                    pass
                return
            answer = await _answer(handler, request, compute_timeout_s)
            try:
                await ws.send(answer)
            except websockets.ConnectionClosed:
                return

    async with websockets.serve(connection, host, port, max_size=max_size, compression=None) as server:
        bound = server.sockets[0].getsockname()[1]
        log.info("serving on ws://%s:%d", host, bound)
        if ready:
            ready(bound)
        await asyncio.Future()


async def _answer(handler: Callable[[dict], dict], request: dict, timeout_s: float | None) -> bytes | str:
    work = asyncio.get_running_loop().run_in_executor(None, respond, handler, request)
    if timeout_s is None:
        return await work
    try:
        return await asyncio.wait_for(asyncio.shield(work), timeout_s)
    except asyncio.TimeoutError:
        message = (f"compute timeout: no answer within {timeout_s:g} s; the request was abandoned "
                   "and the server is still up (retry, or send a smaller request)")
        log.warning(message)
        try:
            return packb(error_response(message, request.get("request_id")))
        except Exception:   # an unpackable request_id
            return packb(error_response(message))


class Client:
    """A blocking client: metadata on connect, then `call(request) -> response`."""

    def __init__(self, url: str, timeout_s: float = 60.0, max_size: int = MAX_MESSAGE_BYTES):
        from websockets.sync.client import connect
        self.url = url
        try:
            # entered like a context manager (closed in close()): websockets >= 17.1 warns otherwise
            self._ws = connect(url, max_size=max_size, compression=None, open_timeout=timeout_s).__enter__()
        except Exception as e:
            raise UserError(f"cannot connect to {url}: {e}") from None
        self.timeout_s = timeout_s
        self.metadata = unpackb(self._recv())

    def _recv(self) -> bytes:
        """One frame; a silent or vanished server is a ProtocolError (one clear line), not a hang."""
        from websockets.exceptions import ConnectionClosed
        try:
            return self._ws.recv(timeout=self.timeout_s)
        except TimeoutError:
            raise ProtocolError(f"{self.url}: no answer within {self.timeout_s:g} s") from None
        except ConnectionClosed as e:
            raise ProtocolError(f"{self.url}: connection closed ({e})") from None

    def send(self, request: dict) -> None:
        from websockets.exceptions import ConnectionClosed
        try:
            self._ws.send(packb(request))
        except ConnectionClosed as e:
            raise ProtocolError(f"{self.url}: connection closed ({e})") from None

    def receive(self) -> dict:
        response = unpackb(self._recv())
        if not isinstance(response, dict):
            raise ProtocolError(f"{self.url}: response is not a map")
        return response

    def call(self, request: dict) -> dict:
        self.send(request)
        return self.receive()

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
