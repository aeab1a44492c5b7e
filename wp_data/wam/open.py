"""Open a WAM by where it lives: a tiny-WAM directory or a Cosmos-protocol server URL."""
from __future__ import annotations

from wp_data.wam.client import RemoteWam
from wp_data.wam.interface import Wam


def is_server(source: str) -> bool:
    return str(source).startswith(("ws://", "wss://"))


def open_wam(source: str, batch_size: int = 32, in_flight: int = 4, retries: int = 3,
             timeout_s: float = 60.0) -> Wam:
    """A `Wam` for a tiny-WAM directory (embedded, CPU) or a `ws://host:port` server.

    Use it as a context manager. `batch_size` is frames per forward pass (embedded) or per
    request (a batch-capable server; a plain Cosmos server takes one frame per request);
    `in_flight`, `retries` and `timeout_s` only concern a server.
    """
    if is_server(source):
        return RemoteWam(str(source), batch_size=batch_size, in_flight=in_flight, retries=retries,
                         timeout_s=timeout_s)
    from wp_data.wam.tiny import TinyWam   # torch: only when the WAM is embedded
    return TinyWam.load(source, batch_size=batch_size)
