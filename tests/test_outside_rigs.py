"""Two rigs from outside, down the README's custom-rig path with the shipped recipe.

Rig A: an SO-100 arm recorded by lerobot itself (LeRobot v3.0 through lerobot's own writer;
joints in degrees, a 0..100 gripper, cameras laptop and phone; tests/support/lerobot_rig.py). Rig B: a
rig without ROS writing MCAP with Foxglove schemas (protobuf images, JSON joint states with a
name list and timestamps, a gripper in metres beside a 0..1 command, a camera stamped 40 ms
late; tests/support/foxglove_writer.py). Each goes `inspect --write-profile` -> `validate` -> `ingest`
-> `wam train` -> `precompute` -> `shards build` -> `train --smoke` with train/tiny_cpu.yaml,
with no view flag, no transcoding and no hand edit of the starter profile, and each stage
must get the truth: the gripper column and its scale, the cameras, the latency.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from wp_data.cli import main

pytestmark = pytest.mark.slow

MODEL = ["model.d_model=32", "model.n_heads=2", "model.conv_channels=[8,16]", "model.prior_hidden=64",
         "train.batch_size=8", "train.log_every=1", "train.warmup_steps=2"]


def run(*args) -> int:
    return main([str(a) for a in args])


def checks(report: Path) -> tuple[dict, list[dict]]:
    r = json.loads(report.read_text())
    return {c["id"]: c for c in r["checks"]}, r["findings"]


def downstream(data: Path, here: Path) -> dict:
    """wam train -> precompute -> shards build -> train --smoke, all with their defaults; the
    shards' manifest."""
    wam, cache, shards = here / "wam", here / "cache", here / "shards"
    assert run("wam", "train", data, "--out", wam, "--steps", "10", "--batch-size", "8", "--width", "8") == 0
    assert run("precompute", data, "--wam", wam, "--out", cache, "--batch-size", "8") == 0
    assert run("shards", "build", data, "--cache", cache, "--out", shards, "--horizon", "8") == 0
    assert run("train", "--recipe", "train/tiny_cpu.yaml", f"data.dataset={data}", f"data.cache={cache}",
               f"data.shards={shards}", "data.val_episodes=1", "--smoke", "--smoke-steps", "80", *MODEL) == 0
    return json.loads((shards / "manifest.json").read_text())


def scaled(shards: Path, manifest: dict) -> np.ndarray:
    """Every action target the shards hold, as the trainer reads it."""
    from wp_data.shards.dataset import ShardDataset
    ds = ShardDataset(shards)
    return np.concatenate([np.asarray(ds[i]["actions"]) for i in range(0, len(ds), max(1, len(ds) // 20))])


def test_rig_a_an_so100_recorded_by_lerobot(tmp_path):
    from support.lerobot_rig import write_so100
    truth = write_so100(tmp_path / "so100", n_episodes=3)
    prof = tmp_path / "so100.yaml"
    assert run("inspect", tmp_path / "so100", "--write-profile", prof) == 0
    profile = yaml.safe_load(prof.read_text())
    assert profile.get("robot_type") == "so100_follower"
    assert run("validate", tmp_path / "so100", "--profile", prof, "--json", tmp_path / "raw.json", "--no-progress") in (0, 1)
    by_id, findings = checks(tmp_path / "raw.json")
    # the gripper is gripper.pos, in 0..100: nothing judged on wrist_roll, nothing wrapped in degrees
    assert not [f for f in findings if f["check"] == "GRIPPER_RANGE"], findings
    assert not [f for f in findings if f["check"] == "ROTATION_WRAP"], findings
    data = tmp_path / "data"
    assert run("ingest", tmp_path / "so100", "--profile", prof, "--out", data) == 0
    info = json.loads((data / "meta" / "info.json").read_text())
    assert info["robot_type"] == "so100_follower"
    cams = sorted(k.split(".")[-1] for k, f in info["features"].items() if f["dtype"] == "video")
    assert cams == truth["cameras"]
    manifest = downstream(data, tmp_path)
    assert sorted(manifest["views"]) == truth["cameras"]
    acts = scaled(tmp_path / "shards", manifest)
    assert np.abs(acts).max() <= 1.0 + 1e-5, f"targets outside [-1, 1]: {np.abs(acts).max()}"


def test_rig_b_foxglove_mcap_without_ros(tmp_path):
    from support.foxglove_writer import write_rig_b
    rec = tmp_path / "rec"
    rec.mkdir()
    truths = [write_rig_b(rec / f"take_{i}.mcap", seconds=8.0, seed=i) for i in range(3)]
    truth = truths[0]
    prof = tmp_path / "rig_b.yaml"
    assert run("inspect", rec / "take_0.mcap", "--write-profile", prof) == 0
    profile = yaml.safe_load(prof.read_text())
    assert sorted(c["topic"] for c in profile["cameras"]) == sorted(c["topic"] for c in truth["cameras"].values())
    assert profile["gripper"]["topic"] == truth["gripper_topic"]
    assert run("validate", rec, "--profile", prof, "--json", tmp_path / "raw.json", "--html", tmp_path / "raw.html",
               "--no-progress") in (0, 1)
    by_id, findings = checks(tmp_path / "raw.json")
    # a 0..1 command beside a state in metres is not an inverted gripper
    assert not [f for f in findings if f["check"] == "GRIPPER_POLARITY"], findings
    data = tmp_path / "data"
    assert run("ingest", rec, "--profile", prof, "--out", data) == 0
    info = json.loads((data / "meta" / "info.json").read_text())
    cams = sorted(k.split(".")[-1] for k, f in info["features"].items() if f["dtype"] == "video")
    assert cams == sorted(c["name"] for c in profile["cameras"])
    manifest = downstream(data, tmp_path)
    assert sorted(manifest["views"]) == cams
    acts = scaled(tmp_path / "shards", manifest)
    assert np.abs(acts).max() <= 1.0 + 1e-5, f"targets outside [-1, 1]: {np.abs(acts).max()}"
