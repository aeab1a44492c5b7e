"""Real websocket servers in a daemon thread of the test process, each on a free port."""
from __future__ import annotations

import threading
from typing import Callable


def in_thread(serve: Callable[[Callable[[int], None]], None], timeout: float = 20) -> str:
    """Run `serve(ready)` (a server that calls `ready(port)` once it listens) in a daemon
    thread; returns its ws:// URL once it listens."""
    ready, port = threading.Event(), {}
    threading.Thread(target=serve, args=(lambda p: (port.setdefault("p", p), ready.set()),), daemon=True).start()
    assert ready.wait(timeout), f"the server did not listen within {timeout} s"
    return f"ws://127.0.0.1:{port['p']}"


def serve_policy_in_thread(spec: str, timeout: float = 20, **kwargs) -> str:
    """`wp-data serve policy SPEC` (wp_data.serving.policy_server.serve_policy) in a thread."""
    from wp_data.serving.policy_server import serve_policy
    return in_thread(lambda ready: serve_policy(spec, port=0, ready=ready, **kwargs), timeout)
