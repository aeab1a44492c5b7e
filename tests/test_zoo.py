"""The rig zoo: drawn rigs with known truth (tests/support/zoo.py) through the user's path.

For every draw: `inspect` -> starter profile -> `validate` the raw recordings; the profile and
the report must get the truth right (gripper topic, range and way round, the command's own
range, every camera, each camera's latency within +-8 ms) or say in a line what they could not
decide. A few draws go on through `ingest`, `wam train`, `precompute`, `shards build`,
`train --smoke` and `serve policy`. Five draws are in the fast tier; the sweep of 200 is `slow`.
"""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from support import zoo
from wp_data.cli import main

FAST_DRAWS = [0, 1, 2, 3, 11]      # 11: a gripper command beside no arm command (POLARITY passed on itself)
SWEEP = [s for s in range(205) if s not in FAST_DRAWS]
# the sweep in two files, so the suite's two workers (a file each) share it: here the first half,
# tests/test_zoo_sweep.py the second
SWEEP_HERE, SWEEP_THERE = SWEEP[:100], SWEEP[100:]
FULL_PATH_FAST = 5
FULL_PATH_SLOW = [6, 7, 8, 9]


def run(args: list[str]) -> int:
    return main([str(a) for a in args])


def raw_path(d: zoo.Draw, here: Path, seconds: float = 5.0, n: int = 2) -> tuple[dict, str, dict]:
    """Write the draw, inspect it, write the starter profile and validate the raw recordings."""
    truths = zoo.write(d, here / "rec", n=n, seconds=seconds if d.container != "lerobot" else 2.0)
    assert run(["inspect", truths[0]["path"], "--write-profile", here / "prof.yaml"]) == 0, d
    text = (here / "prof.yaml").read_text()
    profile = yaml.safe_load(text)
    rc = run(["validate", here / "rec", "--profile", here / "prof.yaml", "--json", here / "raw.json",
              "--no-progress"])
    assert rc in (0, 1), f"{d}: validate exit {rc}"
    return profile, text, json.loads((here / "raw.json").read_text())


def judged(d: zoo.Draw, here: Path) -> list[str]:
    profile, text, report = raw_path(d, here)
    if d.container == "lerobot":
        return zoo.judge_lerobot_profile(d, profile, text) + zoo.judge_lerobot_report(d, report)
    return zoo.judge_profile(d, profile, text) + zoo.judge_report(d, profile, report)


@pytest.mark.parametrize("seed", FAST_DRAWS)
def test_a_drawn_rig_is_read_right_or_says_what_it_could_not_decide(seed, tmp_path):
    d = zoo.draw(seed)
    wrong = judged(d, tmp_path)
    assert not wrong, f"{d}:\n" + "\n".join(wrong)


@pytest.mark.slow
@pytest.mark.parametrize("seed", SWEEP_HERE)
def test_the_sweep_is_never_silently_wrong(seed, tmp_path):
    d = zoo.draw(seed)
    wrong = judged(d, tmp_path)
    assert not wrong, f"{d}:\n" + "\n".join(wrong)


MODEL = ["model.d_model=32", "model.n_heads=2", "model.conv_channels=[8,16]", "model.prior_hidden=64",
         "train.batch_size=8", "train.log_every=1", "train.warmup_steps=2"]


def full_path(d: zoo.Draw, here: Path) -> tuple[dict, list[str], dict, np.ndarray]:
    """From the raw recordings to a served policy, with the starter profile as written and the
    shipped recipe; the dataset's state width and cameras must be the rig's. Returns the
    dataset's info.json, the cameras, the served policy's metadata and the actions it answered."""
    profile, _, _ = raw_path(d, here, seconds=4.0, n=3)
    data, wam, cache, shards = here / "data", here / "wam", here / "cache", here / "shards"
    assert run(["ingest", here / "rec", "--profile", here / "prof.yaml", "--out", data]) == 0, d
    info = json.loads((data / "meta" / "info.json").read_text())
    images = sorted(k.split(".")[-1] for k, f in info["features"].items() if f["dtype"] in ("video", "image"))
    cameras = [c["name"] for c in profile.get("cameras") or []] or [c.name for c in d.rig.cameras]  # LeRobot: its own
    assert images == sorted(cameras), d
    if profile.get("gripper") is not None and d.truth["gripper"] is not None:
        assert info["features"]["observation.state"]["shape"] == [d.truth["state_dim"]], d
    assert run(["wam", "train", data, "--out", wam, "--steps", "10", "--batch-size", "8", "--width", "8"]) == 0, d
    assert run(["precompute", data, "--wam", wam, "--out", cache, "--batch-size", "8"]) == 0, d
    assert run(["shards", "build", data, "--cache", cache, "--out", shards, "--horizon", "8"]) == 0, d
    recipe = ["--recipe", "train/tiny_cpu.yaml", f"data.dataset={data}", f"data.cache={cache}",
              f"data.shards={shards}", "data.val_episodes=1"]
    assert run(["train", *recipe, "--smoke", "--smoke-steps", "80", *MODEL]) == 0, d
    assert run(["train", *recipe, "--out", here / "run", "train.steps=2", *MODEL]) == 0, d
    # served from a process of its own: a server thread left in this one would be inherited
    # half-locked by the next test's forked workers (validate, ingest pools)
    from wp_data.wire.protocol import Client
    port = free_port()
    log = open(here / "serve.log", "w")
    server = subprocess.Popen([sys.executable, "-m", "wp_data.cli", "serve", "policy", str(here / "run"),
                               "--wam", str(here / "wam"), "--port", str(port)], stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_for(server, port, here / "serve.log")
        with Client(f"ws://127.0.0.1:{port}") as c:
            meta = c.metadata
            image = [np.zeros((24, 32, 3), np.uint8) for _ in meta["views"]]
            reply = c.call({"type": "infer", "request_id": 1, "examples": [
                {"image": image, "lang": "put the part in the bin", "state": np.zeros(meta["state_dim"], np.float32)}]})
            assert reply.get("ok"), (d, reply)
    finally:
        server.terminate()
        server.wait(timeout=30)
        log.close()
    return info, cameras, meta, np.asarray(reply["data"]["normalized_actions"])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(server: subprocess.Popen, port: int, log: Path, timeout: float = 120) -> None:
    end = time.time() + timeout
    while True:
        assert server.poll() is None, f"serve policy exited {server.returncode}: {log.read_text()[-3000:]}"
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        assert time.time() < end, log.read_text()[-3000:]
        time.sleep(0.3)


@pytest.mark.parametrize("seed", [FULL_PATH_FAST])
def test_a_drawn_rig_goes_from_recordings_to_a_trained_policy(seed, tmp_path):
    d = zoo.draw(seed)
    info, cameras, meta, actions = full_path(d, tmp_path)
    assert set(meta["views"]) <= set(cameras), (d, meta["views"])
    assert meta["state_dim"] == info["features"]["observation.state"]["shape"][0], d
    assert actions.shape[2] == meta["action_dim"], d


@pytest.mark.slow
@pytest.mark.parametrize("seed", FULL_PATH_SLOW)
def test_drawn_rigs_go_from_recordings_to_a_trained_policy(seed, tmp_path):
    d = zoo.draw(seed)
    info, cameras, meta, actions = full_path(d, tmp_path)
    assert set(meta["views"]) <= set(cameras), (d, meta["views"])
    assert meta["state_dim"] == info["features"]["observation.state"]["shape"][0], d
    assert actions.shape[2] == meta["action_dim"], d
