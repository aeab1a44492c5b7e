"""The tiny WAM: trained here, it beats trivial baselines; served over the Cosmos protocol."""
from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from wp_data.cli import main  # noqa: E402
from wp_data.core.errors import UserError  # noqa: E402
from wp_data.wire.protocol import Client, serve  # noqa: E402
from wp_data.wam.interface import WamBatch  # noqa: E402
from wp_data.serving.wam_server import handle, wam_metadata  # noqa: E402
from wp_data.wam.open import open_wam  # noqa: E402
from wp_data.wam.tiny import TinyWam  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def trained(trained_tiny_wam):
    return trained_tiny_wam


@pytest.fixture(scope="module")
def frames(trained):
    from wp_data.lerobot.reader import DatasetReader
    reader = DatasetReader(trained[0])
    images = {"primary": reader.frames(1, "observation.images.agentview"),
              "wrist": reader.frames(1, "observation.images.wrist")}
    return WamBatch(images, [reader.task(1)] * 40, reader.vectors(1, "observation.state"))


def test_trained_wam_beats_trivial_baselines_on_heldout_episodes(trained):
    dataset, wam = trained
    figures = json.loads((wam / "heldout.json").read_text())
    h = figures["heldout"]
    assert figures["heldout_episodes"] == 1 and h["frames"] == 40
    assert h["future_latent_mse"] < h["future_latent_mse_copy_current"]
    assert h["trajectory_mse"] < h["trajectory_mse_mean_chunk"]
    assert (wam / "heldout.png").stat().st_size > 1000
    spec = TinyWam.load(wam).spec
    assert spec.horizon == 16 and spec.views == ["wrist", "primary"] and spec.latent_shape == [2, 8, 8, 8]
    assert spec.trajectory_normalisation["unscaled"] == [6]   # the gripper stays in {-1, +1}


@pytest.fixture
def server(trained):
    """`wp-data serve wam` in its own process, on a free port."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "wp_data.cli", "serve", "wam", str(trained[1]), "--port", "0"],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline()
    assert "serving WAM" in line, line
    yield proc, line.strip().rsplit(" ", 1)[-1]
    proc.kill()
    proc.wait()


def test_serve_wam_speaks_the_cosmos_protocol(trained, frames, server, tmp_path):
    dataset, wam = trained
    proc, url = server
    local = TinyWam.load(wam)
    with Client(url) as c:
        meta = c.metadata
        assert meta["chunk_size"] == 16 and meta["action_dim"] == 7 and meta["batch_request"] == "infer_batch"
        r = c.call({"type": "infer", "primary": frames.images["primary"][5], "wrist": frames.images["wrist"][5],
                    "lang": frames.instructions[5], "proprio": frames.proprio[5].tolist(), "flip_images": False})
        assert r["status"] == "ok" and r["ok"] is True and r["type"] == "inference_result"
        d = r["data"]
        assert d["action_chunk"].shape == (16, 7) and d["action_chunk"].dtype == np.float32
        assert d["future_image_latents"].shape == (2, 8, 8, 8) and d["future_image_latents"].dtype == np.float32
        assert d["future_primary"].shape == (32, 32, 3) and d["future_wrist"].dtype == np.uint8
        assert isinstance(d["value"], float)
        expect = local.predict(frames.slice(5, 6))
        np.testing.assert_allclose(d["action_chunk"], expect.trajectory[0], atol=1e-5)
        bad = c.call({"type": "infer", "primary": np.zeros((32, 32, 3), np.float32), "wrist": frames.images["wrist"][0],
                      "lang": "x", "proprio": None})
        assert bad["ok"] is False and "'primary' must be a uint8" in bad["error"]

    remote = open_wam(url, batch_size=8, in_flight=3)
    out = remote.predict(frames)
    parts = [local.predict(frames.slice(s, s + 8)) for s in range(0, 40, 8)]
    np.testing.assert_array_equal(out.latents, np.concatenate([p.latents for p in parts]))
    np.testing.assert_array_equal(out.trajectory, np.concatenate([p.trajectory for p in parts]))

    # the server is a drop-in for the WAM directory: the same cache, byte for byte
    a, b = tmp_path / "via_dir", tmp_path / "via_server"
    assert main(["precompute", str(dataset), "--wam", str(wam), "--out", str(a), "--batch-size", "8"]) == 0
    assert main(["precompute", str(dataset), "--wam", url, "--out", str(b), "--batch-size", "8"]) == 0
    for f in ["manifest.json", "index.npy", "shards/shard-00000.npy"]:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f

    proc.kill()
    proc.wait()
    with pytest.raises(UserError, match=r"failed 3 times \(last: cannot connect"):
        remote.retries = 2
        remote.predict(frames)
    remote.close()


class ThreadServer:
    """A protocol server in a thread, for handlers that misbehave on purpose."""

    def __init__(self, handler, metadata):
        self.loop, ready = asyncio.new_event_loop(), threading.Event()

        def run():
            asyncio.set_event_loop(self.loop)
            self.task = self.loop.create_task(serve(handler, metadata, port=0, ready=lambda p: (
                setattr(self, "url", f"ws://127.0.0.1:{p}"), ready.set())))
            try:
                self.loop.run_until_complete(self.task)
            except asyncio.CancelledError:
                pass

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()
        assert ready.wait(10)

    def stop(self):
        self.loop.call_soon_threadsafe(self.task.cancel)
        self.thread.join(10)


def test_client_retries_malformed_answers_then_fails_clearly(trained, frames):
    wam = TinyWam.load(trained[1])
    calls = {"n": 0}

    def flaky(request):
        calls["n"] += 1
        response = handle(wam, request)
        if calls["n"] <= 2:   # the first two answers are malformed: wrong latent shape, then no data
            response["data"]["future_image_latents"] = np.zeros((1, 2, 3), np.float32)
            if calls["n"] == 2:
                del response["data"]
        return response

    srv = ThreadServer(flaky, wam_metadata(wam))
    try:
        with open_wam(srv.url, batch_size=16, retries=3) as remote:
            out = remote.predict(frames)
        assert out.latents.shape == (40, 2, 8, 8, 8) and calls["n"] >= 5
    finally:
        srv.stop()

    srv = ThreadServer(lambda req: {"status": "ok", "ok": True, "data": {"action_chunk": np.zeros(3)}},
                       wam_metadata(wam))
    try:
        malformed = r"failed 3 times \(last: malformed response data: KeyError\('future_image_latents'\)\)"
        with open_wam(srv.url, retries=2) as remote, pytest.raises(UserError, match=malformed):
            remote.predict(frames)
    finally:
        srv.stop()


def test_a_request_type_that_is_not_text_is_an_error_answer(trained):
    """The fuzzer found it: `type` as an empty array raised numpy's ValueError inside the server
    instead of coming back as an error message."""
    wam = TinyWam.load(trained[1])
    for bad in (np.zeros(0), np.zeros(3), 7, ["infer"]):
        response = handle(wam, {"type": bad})
        assert response["ok"] is False and "'type' must be a string" in response["error"], (bad, response)
