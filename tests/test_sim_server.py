"""`wp-data serve policy`: metadata on connect, the request/response shapes of the
Cosmos / World Pilot policy protocol, clear errors for bad requests, loopback by default."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from support.servers import in_thread, serve_policy_in_thread
from wp_data.cli import build_parser
from wp_data.wire.protocol import Client
from wp_data.serving.policy_server import policy_handler
from wp_data.policies.adapters import RandomPolicy


@pytest.fixture(scope="module")
def url():
    return serve_policy_in_thread("random")


def _example(size: int = 24) -> dict:
    img = np.zeros((size, size, 3), np.uint8)
    return {"image": [img, img], "lang": "pick up the red cube", "state": np.zeros(8, np.float32)}


def test_metadata_and_inference(url):
    with Client(url) as c:
        assert c.metadata["views"] == ["wrist", "agentview"] and c.metadata["action_dim"] == 7
        assert c.metadata["chunk_size"] == 8 and c.metadata["image_orientation"] == "upright"
        assert (c.metadata["max_examples"], c.metadata["max_request_bytes"]) == (16, 16_000_000)
        r = c.call({"type": "infer", "examples": [_example()], "request_id": 7})
        assert r["ok"] and r["type"] == "inference_result" and r["request_id"] == 7
        actions = r["data"]["normalized_actions"]
        assert actions.shape == (1, 8, 7) and actions.dtype == np.float32 and np.abs(actions).max() <= 1
        assert c.call({"type": "infer", "examples": [_example(), _example()]})["data"]["normalized_actions"].shape == (2, 8, 7)
        assert c.call({"type": "reset"})["ok"]


@pytest.mark.parametrize("request_, message", [
    ({"type": "infer"}, "non-empty list 'examples'"),
    ({"type": "infer", "examples": [{"image": [np.zeros((4, 4), np.uint8)] * 2, "lang": "x"}]}, "HxWx3 uint8"),
    ({"type": "infer", "examples": [{**_example(), "lang": 3}]}, "lang must be a string"),
    ({"type": "infer", "examples": [{**_example(), "state": np.full(8, np.nan)}]}, "8 finite floats"),
    ({"type": "infer", "examples": [{**_example(), "image": [np.zeros((4, 4, 3), np.uint8)]}]}, "list of 2 views"),
    ({"type": "dance"}, "unknown request type"),
])
def test_bad_requests_get_errors_and_the_connection_survives(url, request_, message):
    with Client(url) as c:
        r = c.call(request_)
        assert r["ok"] is False and message in r["error"]
        assert c.call({"type": "infer", "examples": [_example()]})["ok"]


def test_handler_is_plain_function():
    handle = policy_handler(RandomPolicy(chunk=4))
    assert handle({"examples": [_example()]})["data"]["normalized_actions"].shape == (1, 4, 7)


def test_cli_binds_loopback_by_default():
    args = build_parser().parse_args(["serve", "policy", "runs/x", "--port", "9000"])
    assert args.host == "127.0.0.1" and args.port == 9000 and args.checkpoint == "runs/x"


def test_missing_run_folder_is_a_user_error(capsys):
    from wp_data.cli import main
    assert main(["serve", "policy", "/nonexistent/run", "--port", "0"]) == 2
    assert "not a training run folder" in capsys.readouterr().err


class SlowPolicy(RandomPolicy):
    """A policy that takes 50 ms per example (a real one on a loaded box)."""

    def act(self, obs: dict) -> np.ndarray:
        import time
        time.sleep(0.05)
        return super().act(obs)


def _serve_in_thread(policy, **limits) -> str:
    import asyncio
    from wp_data.wire.protocol import serve
    handler = policy_handler(policy, **limits)
    return in_thread(lambda ready: asyncio.run(serve(handler, {"env": "test"}, port=0, ready=ready)))


def test_a_1000_example_request_is_refused_at_once_and_others_are_served():
    import time
    url = _serve_in_thread(SlowPolicy(), max_examples=16)
    with Client(url) as greedy, Client(url) as other:
        start = time.monotonic()
        r = greedy.call({"type": "infer", "examples": [_example(8)] * 1000, "request_id": 1})
        # 1000 x 50 ms would hold the policy for 50 s
        assert time.monotonic() - start < 5
        assert r["ok"] is False and r["request_id"] == 1
        assert "request holds 1000 examples; this server takes at most 16 per request" in r["error"]
        assert other.call({"type": "infer", "examples": [_example()]})["ok"]
        assert greedy.call({"type": "infer", "examples": [_example()] * 16})["ok"]


def test_bytes_per_request_are_capped():
    url = _serve_in_thread(RandomPolicy(), max_bytes=100_000)
    with Client(url) as c:
        r = c.call({"type": "infer", "examples": [_example(224)]})   # 2 x 224 x 224 x 3 = 301 kB
        assert r["ok"] is False and "request carries 0.3 MB of arrays; this server takes at most 0.1 MB" in r["error"]
        assert c.call({"type": "infer", "examples": [_example(64)]})["ok"]


def test_compute_timeout_is_per_request_and_frees_the_policy_for_the_next_client():
    import time
    url = _serve_in_thread(SlowPolicy(), max_examples=100, timeout_s=1.0)
    results = {}

    def slow_client():
        with Client(url) as c:
            results["slow"] = c.call({"type": "infer", "examples": [_example(8)] * 100})   # 5 s of compute

    t = threading.Thread(target=slow_client)
    t.start()
    time.sleep(0.5)   # the slow request holds the policy now
    with Client(url) as c:
        start = time.monotonic()
        r = c.call({"type": "infer", "examples": [_example(8)]})
        waited = time.monotonic() - start
    t.join(10)
    assert results["slow"]["ok"] is False and "compute timeout:" in results["slow"]["error"]
    assert "of 100 examples done in 1 s; send fewer examples per request" in results["slow"]["error"]
    assert r["ok"] and waited < 2   # served within its own 1 s budget, once the slow one stopped
