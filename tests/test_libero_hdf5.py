"""The user's story: record scripted LIBERO demos as LIBERO HDF5 (`wp-data sim record
--suite`), check the file is LIBERO's layout, replay its states and actions through a fresh
env, then `wp-data ingest` it with the shipped LIBERO profile into a LeRobot v3.0 dataset
that lerobot loads."""
from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from wp_data.cli import main

pytestmark = pytest.mark.slow   # minutes on 2 cores: `./wp test --fast` leaves it out


ROOT = Path(__file__).resolve().parents[1]
LIBERO_PROFILE = ROOT / "pipelines" / "libero_hdf5.yaml"
SIZE = 64
SUITE, TASK = "libero_object", 0
INSTRUCTION = "pick up the alphabet soup and place it in the basket"
FILE = "pick_up_the_alphabet_soup_and_place_it_in_the_basket_demo.hdf5"
CODEC_TOL = 12.0   # mean abs error per pixel allowed after the video codec


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("libero") / "demos"
    assert main(["sim", "record", "--suite", SUITE, "--tasks", str(TASK), "--episodes", "1",
                 "--image-size", str(SIZE), "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def demo(recorded):
    with h5py.File(recorded / FILE, "r") as f:
        d = f["data/demo_0"]
        return {"attrs": dict(f["data"].attrs), "demo_attrs": dict(d.attrs),
                **{k: d[k][()] for k in ("actions", "states", "robot_states", "rewards", "dones")},
                **{f"obs/{k}": d["obs"][k][()] for k in d["obs"]}}


@pytest.mark.libero
def test_record_writes_one_file_per_task_in_libero_layout(recorded, demo):
    assert sorted(p.name for p in recorded.iterdir() if not p.name.startswith(".")) == [FILE, "record.json"]
    summary = json.loads((recorded / "record.json").read_text())
    assert summary["tasks"][0]["demos"] == 1 and summary["tasks"][0]["tried"][0]["success"]

    a = demo["attrs"]
    assert set(a) == {"env_name", "problem_info", "macros_image_convention", "bddl_file_name",
                      "bddl_file_content", "env_args", "num_demos", "total"}
    info = json.loads(a["problem_info"])
    assert info == {"problem_name": "libero_floor_manipulation", "domain_name": "robosuite",
                    "language_instruction": INSTRUCTION}
    assert a["macros_image_convention"] == "opengl" and a["num_demos"] == 1
    assert a["bddl_file_name"].endswith("libero_object/pick_up_the_alphabet_soup_and_place_it_in_the_basket.bddl")
    assert "(In alphabet_soup_1 basket_1_contain_region)" in a["bddl_file_content"]
    assert json.loads(a["env_args"])["env_kwargs"]["camera_heights"] == SIZE

    T = len(demo["actions"])
    assert a["total"] == demo["demo_attrs"]["num_samples"] == T
    assert demo["actions"].shape == (T, 7) and demo["states"].shape[0] == T
    assert demo["robot_states"].shape == (T, 9)
    for cam in ("obs/agentview_rgb", "obs/eye_in_hand_rgb"):
        assert demo[cam].shape == (T, SIZE, SIZE, 3) and demo[cam].dtype == np.uint8
    for key, dim in {"joint_states": 7, "gripper_states": 2, "ee_states": 6, "ee_pos": 3, "ee_ori": 3}.items():
        assert demo[f"obs/{key}"].shape == (T, dim), key
    np.testing.assert_array_equal(demo["obs/ee_states"], np.hstack([demo["obs/ee_pos"], demo["obs/ee_ori"]]))
    assert demo["dones"].dtype == demo["rewards"].dtype == np.uint8
    assert demo["dones"].tolist() == demo["rewards"].tolist() == [0] * (T - 1) + [1]
    np.testing.assert_array_equal(demo["demo_attrs"]["init_state"], demo["states"][0])
    assert demo["demo_attrs"]["model_file"].startswith("<mujoco")


@pytest.mark.libero
def test_two_workers_record_the_same_demos_in_task_order(demo, tmp_path):
    out = tmp_path / "two"
    assert main(["sim", "record", "--suite", SUITE, "--tasks", "0,1", "--episodes", "1", "--image-size", "32",
                 "--workers", "2", "--out", str(out)]) == 0
    summary = json.loads((out / "record.json").read_text())
    assert [t["task_id"] for t in summary["tasks"]] == [0, 1] and all(t["demos"] == 1 for t in summary["tasks"])
    assert sorted(p.name for p in out.glob("*.hdf5")) == sorted(t["file"] for t in summary["tasks"])
    with h5py.File(out / FILE, "r") as f:   # task 0 as the one-worker fixture recorded it (64 px there)
        np.testing.assert_array_equal(f["data/demo_0/actions"][()], demo["actions"])
        np.testing.assert_array_equal(f["data/demo_0/states"][()], demo["states"])


@pytest.mark.libero
def test_replaying_states_and_actions_reproduces_the_demo(demo):
    from wp_data.sim.envs.libero_env import LiberoTask
    task = LiberoTask(SUITE, TASK, image_size=SIZE, cameras=())
    try:
        sim = task.robosuite_env.sim
        T = len(demo["actions"])
        for t in (0, T // 2, T - 1):   # states -> the same frames, bit for bit
            task.env.set_init_state(demo["states"][t])
            for key, cam in (("obs/agentview_rgb", "agentview"), ("obs/eye_in_hand_rgb", "robot0_eye_in_hand")):
                np.testing.assert_array_equal(sim.render(width=SIZE, height=SIZE, camera_name=cam), demo[key][t])
        # actions from init_state -> the recorded states (LIBERO's create_dataset.py check)
        task.reset(0, render=False)
        np.testing.assert_allclose(task.sim_state(), demo["states"][0])
        for t, action in enumerate(demo["actions"][:-1]):
            task.step(action, render=False)
            assert np.linalg.norm(task.sim_state() - demo["states"][t + 1]) < 0.01, f"diverged at step {t + 1}"
        task.step(demo["actions"][-1], render=False)
        assert task.success()
    finally:
        task.close()


@pytest.mark.libero
def test_ingest_with_the_shipped_profile_gives_the_public_lerobot_layout(recorded, demo, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    out = tmp_path / "dataset"
    assert main(["ingest", str(recorded / FILE), "--profile", str(LIBERO_PROFILE), "--out", str(out)]) == 0
    ds = LeRobotDataset("local/dataset", root=out, video_backend="pyav")
    assert ds.meta.info.codebase_version == "v3.0" and ds.num_episodes == 1
    actions = demo["actions"]
    # LIBERO "no_noops": the settling steps (zero arm action, gripper unchanged) go, but the first
    keep = np.r_[True, ~((np.linalg.norm(actions[1:, :6], axis=1) < 1e-4) & (actions[1:, 6] == actions[:-1, 6]))]
    assert (~keep).sum() >= 9
    assert ds.meta.total_frames == keep.sum()
    assert tuple(ds.meta.features["observation.state"]["shape"]) == (8,)
    assert tuple(ds.meta.features["action"]["shape"]) == (7,)
    frames = [ds[i] for i in range(len(ds))]
    assert {f["task"] for f in frames} == {INSTRUCTION}
    np.testing.assert_allclose(np.stack([f["action"].numpy() for f in frames]), actions[keep], rtol=1e-6)
    state = np.hstack([demo["obs/ee_states"], demo["obs/gripper_states"]])[keep]
    np.testing.assert_allclose(np.stack([f["observation.state"].numpy() for f in frames]), state, rtol=1e-6)
    # upright: the raw OpenGL render turned 180 degrees, as the public LIBERO LeRobot sets
    img = np.stack([(f["observation.images.image"].numpy().transpose(1, 2, 0) * 255).round() for f in frames])
    raw = demo["obs/agentview_rgb"][keep].astype(float)
    upright_err = np.abs(img - raw[:, ::-1, ::-1]).mean()
    assert upright_err < CODEC_TOL and upright_err < np.abs(img - raw).mean() / 2
    assert frames[0]["observation.images.wrist_image"].shape == (3, SIZE, SIZE)


@pytest.mark.libero
def test_record_lerobot_format_writes_the_same_demo_straight_to_a_dataset(demo, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    out = tmp_path / "rec"
    assert main(["sim", "record", "--suite", SUITE, "--tasks", str(TASK), "--episodes", "1", "--format", "lerobot",
                 "--image-size", str(SIZE), "--out", str(out)]) == 0
    ds = LeRobotDataset(f"local/{SUITE}", root=out / "dataset", video_backend="pyav")
    assert ds.num_episodes == 1 and len(ds) == len(demo["actions"])   # every frame, as the HDF5 has them
    frames = [ds[i] for i in range(len(ds))]
    assert {f["task"] for f in frames} == {INSTRUCTION}
    # the same init state replays the same episode: the HDF5 demo's actions and upright frames
    np.testing.assert_allclose(np.stack([f["action"].numpy() for f in frames]), demo["actions"], rtol=1e-6)
    img = np.stack([(f["observation.images.image"].numpy().transpose(1, 2, 0) * 255).round() for f in frames])
    assert np.abs(img - demo["obs/agentview_rgb"][:, ::-1, ::-1].astype(float)).mean() < CODEC_TOL
