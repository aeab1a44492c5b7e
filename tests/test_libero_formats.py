"""LIBERO demos as rig recordings: `wp-data sim record --suite ... --format mcap` (and the
same writer for rosbag2), ingested with pipelines/sim_mcap.yaml into LIBERO's 8-D state and
7-D action, loaded by lerobot, checked against a fresh expert rollout of the same init state."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from wp_data.cli import main

ROOT = Path(__file__).resolve().parents[1]
PROFILE = ROOT / "pipelines" / "sim_mcap.yaml"
SIZE = 64
SUITE, TASK = "libero_object", 0
INSTRUCTION = "pick up the alphabet soup and place it in the basket"
CODEC_TOL = 12.0   # mean abs error per pixel allowed after JPEG and the video codec


@pytest.fixture(scope="module")
def expected():
    """The expert's episode from init state 0, rendered: what every recording must hold."""
    from wp_data.sim.envs.libero_env import LiberoTask
    from wp_data.sim.recording.libero_record import rollout, to_demo
    task = LiberoTask(SUITE, TASK, image_size=SIZE, cameras=())
    try:
        run = rollout(task, 0)
        assert run.success
        return to_demo(task, run)
    finally:
        task.close()


def _ingest(rec: Path, out: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    assert main(["ingest", str(rec), "--profile", str(PROFILE), "--out", str(out)]) == 0
    return LeRobotDataset("local/dataset", root=out, video_backend="pyav")


def _check(ds, demo) -> None:
    assert ds.num_episodes == 1 and len(ds) == len(demo.actions)
    frames = [ds[i] for i in range(len(ds))]
    assert {f["task"] for f in frames} == {INSTRUCTION}
    np.testing.assert_allclose(np.stack([f["action"].numpy() for f in frames]), demo.actions, atol=1e-6)
    state = np.hstack([demo.obs["ee_states"], demo.obs["gripper_states"]])
    np.testing.assert_allclose(np.stack([f["observation.state"].numpy() for f in frames]), state, atol=1e-6)
    img = np.stack([(f["observation.images.agentview"].numpy().transpose(1, 2, 0) * 255).round() for f in frames])
    raw = demo.obs["agentview_rgb"].astype(float)
    upright_err = np.abs(img - raw[:, ::-1, ::-1]).mean()          # upright, as the sim profile says
    assert upright_err < CODEC_TOL and upright_err < np.abs(img - raw).mean() / 2
    assert frames[0]["observation.images.wrist"].shape == (3, SIZE, SIZE)


@pytest.mark.libero
@pytest.mark.slow
def test_suite_records_mcap_that_ingests_into_the_libero_layout(expected, tmp_path):
    rec = tmp_path / "rec"
    assert main(["sim", "record", "--suite", SUITE, "--tasks", str(TASK), "--episodes", "1", "--format", "mcap",
                 "--image-size", str(SIZE), "--out", str(rec)]) == 0
    summary = json.loads((rec / "record.json").read_text())
    assert summary["format"] == "mcap" and summary["tasks"][0]["files"] == ["episode_0000.mcap"]
    assert sorted(p.name for p in rec.iterdir() if not p.name.startswith(".")) == ["episode_0000.mcap", "record.json"]
    _check(_ingest(rec, tmp_path / "ds"), expected)


@pytest.mark.libero
@pytest.mark.slow
def test_rosbag2_recording_of_a_libero_demo_ingests_the_same(expected, tmp_path):
    from wp_data.sim.recording.libero_record import write_rig_recording
    rec = tmp_path / "bags"
    rec.mkdir()
    truth = write_rig_recording(rec / "episode_0000", "rosbag2", expected, 0, INSTRUCTION)
    assert truth["frames"] == len(expected.actions) and (rec / "episode_0000" / "metadata.yaml").is_file()
    _check(_ingest(rec, tmp_path / "ds"), expected)
