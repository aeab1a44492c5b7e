"""Rigs the project has never seen, from their bags to a served policy, as the README says.

For each rig of tests/support/rigs.py (a 6-joint arm with a bare Float32 gripper topic and
mixed-rate cameras, a bimanual rig, an arm on a mobile base) the user's path, in a tmp
folder, with the README's lines: `inspect --write-profile`, `validate` the recordings with
that profile, `ingest`, load with lerobot, `wam train` (with proprio), `precompute`,
`shards build`, `train --smoke`, a short `train`, `serve policy` answering a request of
the rig's shape, `hub push --dry-run`. No hand edits to the starter profile. Each step is
its own test (a later one skips when the step it needs failed), so a run lists exactly
which steps break. Then the camera latency (40 ms on arm6's `side` camera, found within
+-8 ms with default settings on 15 s per-episode bags), the ROS 1 session bag, and causal
alignment (`age_ms.min >= 0` per camera and state stream).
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

from support.rigs import LATENCY_MS, RIGS, rig_dims, write_episode_bags, write_rig, write_session_bag

pytestmark = pytest.mark.slow   # minutes on 2 cores

MODEL = ["model.d_model=32", "model.n_heads=2", "model.conv_channels=[8,16]", "model.prior_hidden=64",
         "train.batch_size=8", "train.log_every=1", "train.warmup_steps=2"]
WAM_TINY = ["--steps", "20", "--batch-size", "8", "--width", "8"]
STEPS = ["inspect", "starter_profile", "validate", "ingest", "causal", "load", "wam_train", "precompute",
         "repo_id", "shards", "smoke", "train", "serve", "hub"]
NEEDS = {"starter_profile": "inspect", "validate": "inspect", "ingest": "inspect", "causal": "ingest",
         "repo_id": "precompute", "load": "ingest", "wam_train": "ingest",
         "precompute": "wam_train", "shards": "precompute", "smoke": "shards", "train": "shards",
         "serve": "train", "hub": "ingest"}


def wp(args: list[str], cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    """`wp-data ARGS` as the user types it, from `cwd`."""
    p = subprocess.run([sys.executable, "-m", "wp_data.cli", *args], cwd=cwd, capture_output=True, text=True,
                       timeout=timeout, env=_env())
    p.output = p.stdout + p.stderr
    return p


def _env() -> dict:
    import os
    return {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}


def ok(p: subprocess.CompletedProcess, what: str) -> str:
    assert p.returncode == 0, f"{what}: exit {p.returncode}\n{p.output[-3000:]}"
    assert "Traceback" not in p.output, f"{what}\n{p.output[-3000:]}"
    return p.output


def make_recordings(rig: str, rec: Path, seconds: float = 3.0) -> list[dict]:
    """arm6: ROS 2 bag folders, one per episode; bimanual: MCAP files (mcap_ros2);
    mobile: ROS 2 bags with mcap storage."""
    if rig == "arm6":
        return write_episode_bags(rec, "arm6", n=3, seconds=seconds)
    rec.mkdir(parents=True)
    if rig == "bimanual":
        return [write_rig(rec / f"take_{i}.mcap", rig, "mcap", seconds, seed=i) for i in range(3)]
    return [write_rig(rec / f"take_{i}", rig, "rosbag2_mcap", seconds, seed=i) for i in range(3)]


class Path_:
    """One rig's workspace and which steps have passed."""

    def __init__(self, rig: str, here: Path):
        self.rig, self.here, self.passed, self.failed = rig, here, set(), set()
        self.truth = make_recordings(rig, here / "rec")
        self.first = Path(self.truth[0]["path"]).relative_to(here)
        self.dims = rig_dims(rig)

    def run(self, step: str) -> None:
        """Run `step`, first the steps it needs that have not run (so any one step can be
        selected on its own, in any order); a step after a failed one is skipped."""
        if step in self.passed:
            return
        if step in self.failed:
            pytest.skip(f"the {step} step failed")
        if before := NEEDS.get(step):
            if before in self.failed:
                pytest.skip(f"needs the {before} step, which failed")
            self.run(before)
        try:
            globals()[f"step_{step}"](self)
        except BaseException:
            self.failed.add(step)
            raise
        self.passed.add(step)

    def profile(self) -> dict:
        return yaml.safe_load((self.here / "prof.yaml").read_text())


@pytest.fixture(scope="module")
def paths(tmp_path_factory):
    return {}


def _path(paths: dict, rig: str, tmp_path_factory) -> Path_:
    if rig not in paths:
        paths[rig] = Path_(rig, tmp_path_factory.mktemp(rig))
    return paths[rig]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def camera_names(profile: dict) -> dict[str, str]:
    """topic -> the camera name the profile gives it."""
    return {c["topic"]: c["name"] for c in profile.get("cameras", [])}


def ages(report: dict) -> dict[str, dict]:
    """Every `age_ms` in an ingest report, keyed by where it sits (stream names in the path)."""
    found = {}

    def walk(node, where: str):
        if isinstance(node, dict):
            if "age_ms" in node and isinstance(node["age_ms"], dict):
                found[where] = node["age_ms"]
            for k, v in node.items():
                walk(v, f"{where}/{k}")
        elif isinstance(node, list):
            for i, v in enumerate(node):
                walk(v, f"{where}[{i}]")
    walk(report, "")
    return found


# ---- the user's path, one step a test ----

def step_inspect(p: Path_) -> None:
    ok(wp(["inspect", str(p.first), "--write-profile", "prof.yaml"], p.here), "inspect")
    assert p.profile(), "no starter profile"


def step_starter_profile(p: Path_) -> None:
    """What the starter profile should have guessed (issue 23, 2): no step depends on it."""
    prof = p.profile()
    out = (p.here / "prof.yaml").read_text()
    topics = set(camera_names(prof))
    assert topics == {c["topic"] for c in p.dims["cameras"].values()}, (topics, out)
    if p.rig == "arm6":
        # the bare Float32 /gripper/state is the gripper's state, not its command (issue 23, 2)
        assert (prof.get("gripper") or {}).get("topic") == "/gripper/state", prof
        assert prof["action"].get("gripper_topic") == "/gripper/command", prof["action"]
    if p.rig == "mobile":
        text = json.dumps(prof)
        assert "/odom" in text and "/cmd_vel" in text, prof
    for section in ("state", "action"):
        assert prof.get(section), f"starter profile has no {section}: {prof}"


def step_validate(p: Path_) -> None:
    out = ok(wp(["validate", "rec/", "--profile", "prof.yaml", "--json", "raw.json", "--html", "raw.html",
                 "--fail-on", "error"], p.here), "validate raw recordings")
    report = json.loads((p.here / "raw.json").read_text())
    checks = {f["check"] for f in report["findings"]}
    # mixed camera rates are normal; the gripper is a real gripper (issue 23, 2 and 5)
    for check in ("FPS_MISMATCH", "GRIPPER_RANGE", "GRIPPER_LAG"):
        assert check not in checks, (check, [f for f in report["findings"] if f["check"] == check], out[-2000:])
    skew = [f for f in report["findings"] if f["check"] == "CAMERA_SKEW"]
    assert not skew, skew
    for f in report["findings"]:
        assert "np.int64" not in f["message"] and "np.float64" not in f["message"], f


def step_ingest(p: Path_) -> None:
    ok(wp(["ingest", "rec/", "--profile", "prof.yaml", "--out", f"data/{p.rig}", "--repo-id", f"me/{p.rig}",
           "--workers", "2"], p.here), "ingest")
    assert (p.here / "data" / p.rig / "meta" / "info.json").exists()


def step_causal(p: Path_) -> None:
    """No default alignment uses a future sample (issue 23, 3)."""
    report = json.loads((p.here / "data" / p.rig / "ingest_report.json").read_text())
    found = ages(report)
    assert found, "ingest_report.json gives no age_ms per stream (issue 23, 3)"
    prof = p.profile()
    streams = [c["name"] for c in prof["cameras"]] + [s["topic"] for s in prof["state"]]
    for name in streams:
        assert any(name in where for where in found), (name, list(found))
    # per camera and state stream (issue 23, done when): commands keep nearest by design (wp_data.sources.align)
    future = {where: a for where, a in found.items() if a["min"] < 0 and "/alignment/action" not in where}
    assert not future, f"default alignment used future samples: {future}"


def step_load(p: Path_) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    ds = LeRobotDataset(f"me/{p.rig}", root=p.here / "data" / p.rig)
    assert ds.num_episodes == len(p.truth)
    feats = ds.meta.features
    cams = [k for k, f in feats.items() if f["dtype"] in ("video", "image")]
    assert len(cams) == len(p.dims["cameras"]), cams
    state, action = feats["observation.state"]["shape"][0], feats["action"]["shape"][0]
    if p.rig == "mobile":      # the base is in both: odometry in the state, velocity commands in the action
        assert state > 7 and action > 7, (state, action)
    else:
        assert (state, action) == (p.dims["state_dim"], p.dims["action_dim"]), (state, action)
    item = ds[len(ds) // 2]
    assert item["observation.state"].shape == (state,) and item["action"].shape == (action,)
    assert item[cams[0]].shape[0] == 3


def step_wam_train(p: Path_) -> None:
    ok(wp(["wam", "train", f"data/{p.rig}", "--out", "wam/tiny", *WAM_TINY], p.here), "wam train (with proprio)")


def step_precompute(p: Path_) -> None:
    ok(wp(["precompute", f"data/{p.rig}", "--wam", "wam/tiny", "--out", f"cache/{p.rig}", "--batch-size", "8"],
          p.here), "precompute")


def step_repo_id(p: Path_) -> None:
    manifest = json.loads((p.here / "cache" / p.rig / "manifest.json").read_text())
    assert f"me/{p.rig}" in json.dumps(manifest), "the cache manifest does not record --repo-id (issue 23, 7)"


def step_shards(p: Path_) -> None:
    ok(wp(["shards", "build", f"data/{p.rig}", "--cache", f"cache/{p.rig}", "--out", f"shards/{p.rig}",
           "--image-size", "64", "--horizon", "8"], p.here), "shards build")


def _recipe(p: Path_) -> list[str]:
    return ["--recipe", "train/tiny_cpu.yaml", f"data.dataset=data/{p.rig}", f"data.cache=cache/{p.rig}",
            f"data.shards=shards/{p.rig}", "data.val_episodes=1"]


def step_smoke(p: Path_) -> None:
    ok(wp(["train", *_recipe(p), "--smoke", "--smoke-steps", "80", *MODEL], p.here), "train --smoke")


def step_train(p: Path_) -> None:
    ok(wp(["train", *_recipe(p), "--out", f"runs/{p.rig}", "train.steps=4", *MODEL], p.here), "train")


def step_serve(p: Path_) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from wp_data.wire.protocol import Client
    ds = LeRobotDataset(f"me/{p.rig}", root=p.here / "data" / p.rig)
    feats = ds.meta.features
    state_dim, action_dim = feats["observation.state"]["shape"][0], feats["action"]["shape"][0]
    port = free_port()
    log = p.here / "serve_policy.log"
    with open(log, "w") as f:
        server = subprocess.Popen([sys.executable, "-m", "wp_data.cli", "serve", "policy", f"runs/{p.rig}",
                                   "--no-priors", "--port", str(port)], cwd=p.here, env=_env(),
                                  stdout=f, stderr=subprocess.STDOUT)
    try:
        end = time.time() + 120
        while True:
            assert server.poll() is None, f"serve policy exited {server.returncode}: {log.read_text()[-3000:]}"
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert time.time() < end, log.read_text()[-3000:]
            time.sleep(0.3)
        with Client(f"ws://127.0.0.1:{port}") as c:
            meta = c.metadata
            assert meta["state_dim"] == state_dim and meta["action_dim"] == action_dim, meta
            views = meta["views"]
            keys = [k.removeprefix("observation.images.") for k, f in feats.items() if f["dtype"] in ("video", "image")]
            # the views the run trained on: the recipe names none, so every camera of this dataset,
            # named as the dataset names them
            assert sorted(views) == sorted(keys), (views, keys)
            h, w = p.truth[0]["size"]
            image = [np.zeros((h, w, 3), np.uint8) for _ in views]
            reply = c.call({"type": "infer", "request_id": 1, "examples": [
                {"image": image, "lang": p.truth[0]["task"], "state": np.zeros(state_dim, np.float32)}]})
            assert reply.get("ok"), reply
            actions = np.asarray(reply["data"]["normalized_actions"])
            assert actions.shape[0] == 1 and actions.shape[2] == action_dim, actions.shape
    finally:
        server.terminate()
        server.wait(timeout=30)
    assert "Traceback" not in log.read_text(), log.read_text()[-3000:]


def step_hub(p: Path_) -> None:
    ok(wp(["hub", "push", f"data/{p.rig}", "--repo-id", f"me/{p.rig}", "--dry-run"], p.here), "hub push --dry-run")


@pytest.mark.parametrize("step", STEPS)
@pytest.mark.parametrize("rig", list(RIGS))
def test_a_new_rig_goes_from_bags_to_a_served_policy(rig, step, paths, tmp_path_factory):
    p = _path(paths, rig, tmp_path_factory)
    p.run(step)
    assert step in p.passed


# ---- camera latency, the ROS 1 session bag ----

def test_the_40ms_camera_is_found_with_default_settings_on_15s_episode_bags(tmp_path):
    truth = write_episode_bags(tmp_path / "rec", "arm6", n=3, seconds=15.0)
    ok(wp(["inspect", "rec/episode_000", "--write-profile", "prof.yaml"], tmp_path), "inspect")
    prof = yaml.safe_load((tmp_path / "prof.yaml").read_text())
    names = camera_names(prof)
    side = names[truth[0]["cameras"]["side"]["topic"]]
    p = wp(["validate", "rec/", "--profile", "prof.yaml", "--json", "raw.json"], tmp_path)
    assert p.returncode in (0, 1), p.output[-3000:]
    report = json.loads((tmp_path / "raw.json").read_text())
    latency = [f for f in report["findings"] if f["check"] == "CAMERA_LATENCY"]
    assert [f["stream"] for f in latency] == [side], (latency, report["notes"])
    assert abs(latency[0]["value"] - LATENCY_MS) <= 8, latency
    # the terminal names the camera and the lag
    assert side in p.output and f"{latency[0]['value']:.0f}" in p.output, p.output[-3000:]
    check = next(c for c in report["checks"] if c["id"] == "CAMERA_LATENCY")
    assert check["status"] == "fail", check


def test_the_ros1_session_bag_splits_at_its_markers_and_finds_the_latency(tmp_path):
    write_session_bag(tmp_path / "session_01.bag", "arm6", n=3, seconds=15.0)
    ok(wp(["inspect", "session_01.bag", "--write-profile", "prof.yaml"], tmp_path), "inspect")
    prof = yaml.safe_load((tmp_path / "prof.yaml").read_text())
    assert prof["episodes"]["split"] == "marker", prof.get("episodes")
    side = camera_names(prof)["/cam_side/image_raw"]
    p = wp(["validate", "session_01.bag", "--profile", "prof.yaml", "--json", "raw.json"], tmp_path)
    report = json.loads((tmp_path / "raw.json").read_text())
    latency = [f for f in report["findings"] if f["check"] == "CAMERA_LATENCY"]
    assert [f["stream"] for f in latency] == [side], (latency, p.output[-2000:])
    assert abs(latency[0]["value"] - LATENCY_MS) <= 8, latency
    ok(wp(["ingest", "session_01.bag", "--profile", "prof.yaml", "--out", "data/arm6"], tmp_path), "ingest")
    info = json.loads((tmp_path / "data" / "arm6" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 3, info
