"""`serve policy` and `serve wam` with a request whose compute hangs: the client gets a
"compute timeout" error answer in about the timeout, other clients still connect, and the
next request is served once the model is free again. Real servers (websockets + msgpack
through wp_data.wire.protocol) in threads of this process; the models are real ones whose
forward pass blocks on an event the test controls (a stuck GPU call, a deadlocked driver)."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from wp_data.wire.protocol import Client
from wp_data.policies.adapters import RandomPolicy


def _start(target, **kwargs) -> str:
    ready, port = threading.Event(), {}
    threading.Thread(target=target, daemon=True, kwargs={
        **kwargs, "port": 0, "ready": lambda p: (port.setdefault("p", p), ready.set())}).start()
    assert ready.wait(60)
    return f"ws://127.0.0.1:{port['p']}"


class StuckPolicy(RandomPolicy):
    """A policy whose `act` blocks until released when the instruction says "hang"."""

    def __init__(self):
        super().__init__(chunk=4)
        self.release = threading.Event()

    def act(self, obs: dict) -> np.ndarray:
        if obs["instruction"] == "hang":
            self.release.wait(30)
        return super().act(obs)


def _example(lang: str) -> dict:
    img = np.zeros((16, 16, 3), np.uint8)
    return {"image": [img, img], "lang": lang, "state": np.zeros(8, np.float32)}


def test_serve_policy_answers_a_stuck_request_with_a_timeout_and_stays_up():
    from wp_data.serving.policy_server import GRACE_S, serve_policy
    policy = StuckPolicy()
    url = _start(serve_policy, checkpoint="stuck", policy=policy, timeout_s=0.5)
    with Client(url, timeout_s=10) as c:
        assert c.metadata["timeout_s"] == 0.5
        start = time.monotonic()
        r = c.call({"type": "infer", "examples": [_example("hang")], "request_id": 41})
        waited = time.monotonic() - start
        assert r["ok"] is False and r["request_id"] == 41
        assert r["error"].startswith("compute timeout: no answer within") and "server is still up" in r["error"]
        assert 0.5 <= waited < 0.5 + GRACE_S + 1.5
        # still stuck: a second client connects, and its request is refused in its own time budget
        with Client(url, timeout_s=10) as other:
            busy = other.call({"type": "infer", "examples": [_example("pick")]})
            assert busy["ok"] is False and "compute timeout: the policy stayed busy" in busy["error"]
        policy.release.set()                 # the stuck call returns; its answer is dropped
        r = c.call({"type": "infer", "examples": [_example("pick")], "request_id": 42})
        assert r["ok"] and r["request_id"] == 42 and r["data"]["normalized_actions"].shape == (1, 4, 7)


@pytest.fixture(scope="module")
def wam_dir(tmp_path_factory):
    torch = pytest.importorskip("torch")
    from wp_data.wam.tiny import TinyWam, TinyWamConfig, TinyWamNet
    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("wam") / "wam"
    TinyWam(TinyWamNet(TinyWamConfig(image_size=32, width=16, action_dim=7, proprio_dim=8))).save(out)
    return out


def test_serve_wam_answers_a_stuck_request_with_a_timeout_and_stays_up(wam_dir):
    from wp_data.serving.wam_server import serve_wam
    from wp_data.wam.tiny import TinyWam

    class StuckWam(TinyWam):
        release = threading.Event()

        def predict_with_images(self, batch):
            if batch.instructions[0] == "hang":
                self.release.wait(30)
            return super().predict_with_images(batch)

    loaded = TinyWam.load(wam_dir)
    wam = StuckWam(loaded.net, loaded.spec.weights_sha256, loaded.preprocessing)
    url = _start(serve_wam, wam_dir=str(wam_dir), wam=wam, timeout_s=0.5)
    frame = np.zeros((32, 32, 3), np.uint8)
    request = {"type": "infer", "primary": frame, "wrist": frame, "proprio": np.zeros(8, np.float32)}
    with Client(url, timeout_s=10) as c:
        assert c.metadata["timeout_s"] == 0.5
        start = time.monotonic()
        r = c.call({**request, "lang": "hang", "request_id": "a"})
        assert r["ok"] is False and r["request_id"] == "a" and "compute timeout" in r["error"]
        assert time.monotonic() - start < 2.0
        with Client(url, timeout_s=10) as other:           # the server is up while one call is stuck
            busy = other.call({**request, "lang": "open the drawer"})
            assert busy["ok"] is False and "compute timeout" in busy["error"]
        wam.release.set()
        r = c.call({**request, "lang": "open the drawer", "request_id": "b"})
        assert r["ok"] and r["request_id"] == "b" and r["data"]["action_chunk"].shape == (16, 7)


def test_both_servers_take_a_timeout_flag():
    from wp_data.cli import build_parser
    assert build_parser().parse_args(["serve", "wam", "wam/tiny", "--timeout", "5"]).timeout == 5.0
    assert build_parser().parse_args(["serve", "wam", "wam/tiny"]).timeout == 30.0
    assert build_parser().parse_args(["serve", "policy", "runs/x", "--timeout", "2"]).timeout == 2.0
