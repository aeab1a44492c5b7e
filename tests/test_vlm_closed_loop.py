"""A VLM-backbone run closes the loop, as a user takes it from training to the robot: train a
tiny SmolVLM-backbone policy on the sim Panda's embodiment (agentview + wrist, 8-D state, 7-D
action), serve it with `wp-data serve policy` in its own process and ask it through a real
websocket client, then drive `wp-data eval` on Lift with it."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from support.train_synthetic import TASKS, cached_demo
from support.vlm_tiny import eval_lift_once, tiny_vlm
from wp_data.cli import main
from wp_data.wire.protocol import Client

ROOT = Path(__file__).resolve().parents[1]
VLM_RECIPE = ROOT / "train" / "libero_worldpilot_vlm.yaml"
HORIZON = 4
SMALL = ["data.image_size=32", f"data.horizon={HORIZON}", "model.d_model=32", "model.n_heads=2",
         "model.head_layers=1", "model.future_queries=2", "model.prior_hidden=32", "train.batch_size=4",
         "train.warmup_steps=0", "train.num_workers=0", "train.threads=1", "train.noise_draws=1"]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A tiny SmolVLM run (LoRA, as the shipped recipe) with no WAM priors, on the Panda's cameras and dims."""
    ds, _ = cached_demo(tmp_path_factory, cache=False)
    base = tmp_path_factory.mktemp("vlm-loop")
    folder = tiny_vlm("smolvlm", base / "smolvlm")
    out = base / "run"
    assert main(["train", "--recipe", str(VLM_RECIPE), "--out", str(out), f"data.dataset={ds}",
                 f"data.shards={base / 'shards'}", f"model.backbone={folder}", "model.priors=none",
                 "model.vlm_dtype=float32", *SMALL, "train.steps=2", "train.log_every=1",
                 "train.ckpt_every=2"]) == 0
    manifest = json.loads((out / "shards_manifest.json").read_text())
    assert (manifest["state_dim"], manifest["action_dim"]) == (8, 7)
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_serve_policy_answers_a_websocket_client_with_the_run_s_chunks(run, tmp_path):
    port, log = free_port(), tmp_path / "serve.log"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    with open(log, "w") as f:   # its own process: a server forked from a threaded test process can hang
        server = subprocess.Popen([sys.executable, "-m", "wp_data.cli", "serve", "policy", str(run), "--no-priors",
                                   "--port", str(port)], cwd=tmp_path, env=env, stdout=f, stderr=subprocess.STDOUT)
    try:
        end = time.time() + 180
        while "serving policy" not in log.read_text():
            assert server.poll() is None, f"serve policy exited {server.returncode}: {log.read_text()[-3000:]}"
            assert time.time() < end, log.read_text()[-3000:]
            time.sleep(0.3)
        with Client(f"ws://127.0.0.1:{port}") as c:
            meta = c.metadata
            assert (meta["state_dim"], meta["action_dim"], meta["chunk_size"]) == (8, 7, HORIZON), meta
            assert meta["views"] == ["agentview", "wrist"] and meta["priors"] == "none", meta
            rng = np.random.default_rng(0)
            examples = [{"image": [rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for _ in meta["views"]],
                         "lang": task, "state": rng.normal(size=8).astype(np.float32)} for task in TASKS]
            reply = c.call({"type": "infer", "request_id": 3, "examples": examples})
            assert reply.get("ok") and reply["request_id"] == 3, reply
            actions = np.asarray(reply["data"]["normalized_actions"])
            assert actions.shape == (2, HORIZON, 7) and np.isfinite(actions).all(), actions.shape
            bad = c.call({"type": "infer", "request_id": 4, "examples": [{**examples[0], "state": [0.0] * 5}]})
            assert not bad.get("ok") and "state" in json.dumps(bad, default=str), bad
    finally:
        server.terminate()
        server.wait(timeout=30)
    assert "Traceback" not in log.read_text(), log.read_text()[-3000:]


@pytest.mark.slow
@pytest.mark.libero
@pytest.mark.mujoco
def test_eval_runs_the_vlm_run_on_lift_and_counts_the_episode(run, tmp_path):
    eval_lift_once(run, tmp_path / "eval")
