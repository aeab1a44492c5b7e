"""`wp-data sim record`: recordings a real rig would write, defects with known ground truth,
and the round trip through `wp-data ingest` into a LeRobot dataset."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import yaml

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from wp_data.cli import main
from wp_data.core.profile import load_profile
from wp_data.sources import recording

PROFILE = Path(__file__).resolve().parents[1] / "pipelines" / "sim_mcap.yaml"
PERIOD_NS = 50_000_000


def _record(out: Path, fmt: str, *extra: str, seed: int = 0) -> dict:
    assert main(["sim", "record", "--task", "lift", "--episodes", "1", "--out", str(out), "--format", fmt,
                 "--image-size", "32", "--seed", str(seed), *extra]) == 0
    return json.loads((out / "truth.json").read_text())


@pytest.fixture(scope="module")
def clean_ros2(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "ros2"
    return out, _record(out, "rosbag2")


@pytest.mark.mujoco
def test_clean_recording_reads_back_exactly(clean_ros2):
    out, truth = clean_ros2
    (ep,) = truth["episodes"]
    assert ep["success"] and truth["knobs"]["drop_rate"] == 0
    profile = load_profile(PROFILE)
    episode = recording.read_episode(out / ep["file"], "0", profile)
    expected = np.load(out / "truth" / "episode_0000.npz")
    assert episode.length == ep["frames"] == len(expected["state"])
    np.testing.assert_array_equal(episode.features["observation.state"], expected["state"])
    np.testing.assert_array_equal(episode.features["action"], expected["action"])
    assert episode.features["observation.images.agentview"].shape == (ep["frames"], 32, 32, 3)
    assert episode.task == "pick up the red cube"
    streams = {s.name: s for s in recording.read_streams(out / ep["file"], profile)}
    assert np.median(np.diff(streams["/eef_state"].timestamps)) == 10_000_000      # 100 Hz


def _validate(path: Path, report: Path, profile: Path = PROFILE) -> list[dict]:
    assert main(["validate", str(path), "--profile", str(profile), "--json", str(report)]) in (0, 1)
    return json.loads(report.read_text())["findings"]


@pytest.mark.mujoco
def test_clean_recording_validates_without_rig_findings(clean_ros2, tmp_path):
    out, truth = clean_ros2
    found = [f["check"] for f in _validate(out / truth["episodes"][0]["file"], tmp_path / "report.json")]
    assert not [f for f in found if f.startswith(("CAMERA", "CLOCK", "FRAME", "GRIPPER", "TIMESTAMP"))], found


@pytest.mark.mujoco
def test_lerobot_format_matches_the_recording(clean_ros2, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    _, truth = clean_ros2
    out = tmp_path / "lr"
    _record(out, "lerobot")
    ds = LeRobotDataset("local/sim_lift", root=out / "dataset")
    expected = np.load(clean_ros2[0] / "truth" / "episode_0000.npz")   # same seed: same episode
    assert ds.num_episodes == 1 and ds.num_frames == truth["episodes"][0]["frames"]
    states = np.stack([ds[i]["observation.state"].numpy() for i in range(ds.num_frames)])
    np.testing.assert_allclose(states, expected["state"], atol=1e-6)
    assert ds[0]["observation.images.agentview"].shape == (3, 32, 32)
    assert ds[0]["task"] == "pick up the red cube"


@pytest.mark.mujoco
def test_defects_round_trip_through_ingest_with_their_truth(tmp_path):
    out = tmp_path / "defects"
    truth = _record(out, "mcap", "--camera-lag-ms", "agentview=35,wrist=5", "--camera-jitter-ms", "1.5",
                    "--drop-rate", "0.15", "--clock-offset-ms", "120", "--invert-gripper", seed=2)
    assert truth["knobs"] == {"camera_jitter_ms": 1.5, "camera_lag_ms": {"agentview": 35.0, "wrist": 5.0},
                              "drop_rate": 0.15, "clock_offset_ms": 120.0, "invert_gripper": True,
                              "randomize": [], "randomize_max_level": 3}
    (ep,) = truth["episodes"]
    path = out / ep["file"]
    streams = {s.name: s for s in recording.read_streams(path, load_profile(PROFILE))}
    drops = 0
    for cam in ("agentview", "wrist"):
        t, s = ep["cameras"][cam], streams[cam]
        # what the recording shows, measured independently of the truth file's numbers
        offset_ms = np.median(s.timestamps - s.log_times) / 1e6
        assert offset_ms == pytest.approx(t["header_minus_log_ms"], abs=0.01) == 119.0
        since = (s.log_times - ep["t0_ns"]) / 1e6 - t["transport_ms"]
        frame = np.round((since - t["lag_ms"]) / 50).astype(int)
        assert sorted(set(range(ep["frames"])) - set(frame)) == t["dropped_frames"]
        residual = since - frame * 50.0
        assert np.median(residual) == pytest.approx(t["lag_ms"], abs=1.0)
        assert 0.5 < np.std(residual) < 3.0                                    # the 1.5 ms jitter
        drops += len(t["dropped_frames"])
    assert drops > 0
    # the gripper command says the opposite of what the expert did
    expected = np.load(out / "truth" / "episode_0000.npz")
    width = streams["action.gripper"].values[:, 0]
    assert np.array_equal(width == 0.0, expected["action"][:, 6] < 0)
    # validation finds the rig defects the truth file names, at the cameras and times it names
    findings = _validate(path, tmp_path / "report.json")
    found = [f["check"] for f in findings]
    assert {"CAMERA_SKEW", "CLOCK_OFFSET", "FRAME_DROP"} <= set(found) and found.count("CLOCK_OFFSET") == 2
    for cam in ("agentview", "wrist"):
        gaps = [f for f in findings if f["check"] == "FRAME_DROP" and f["stream"] == cam]
        missing = sum(round(f["value"] / 50) - 1 for f in gaps)
        assert missing == len(ep["cameras"][cam]["dropped_frames"]), cam
    # a user who saw the findings ingests with log clocks and a wider tolerance: it goes through
    profile = yaml.safe_load(PROFILE.read_text())
    for cam in profile["cameras"]:
        cam["clock"] = "log"
    profile["align"]["tolerance_ms"] = 80           # wrist lags agentview by 30 ms, plus drops
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(profile))
    ds_dir = tmp_path / "ds"
    assert main(["ingest", str(out), "--profile", str(tmp_path / "p.yaml"), "--out", str(ds_dir)]) == 0
    aligned = [f["check"] for f in _validate(path, tmp_path / "aligned.json", tmp_path / "p.yaml")]
    assert "GRIPPER_POLARITY" in aligned                                      # the inverted command
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    ds = LeRobotDataset("local/dataset", root=ds_dir)
    assert ds.num_episodes == 1 and ep["frames"] - 3 <= ds.num_frames <= ep["frames"]
    grip = np.array([ds[i]["action"][6].item() for i in range(ds.num_frames)])
    agree = np.mean(grip == expected["action"][: len(grip), 6])
    assert agree < 0.2                                                         # inverted in the dataset


def test_bad_record_arguments(tmp_path, capsys):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    assert main(["sim", "record", "--out", str(tmp_path / "full")]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["sim", "record", "--out", str(tmp_path / "a"), "--drop-rate", "1.5"]) == 2
    assert main(["sim", "record", "--out", str(tmp_path / "b"), "--format", "lerobot", "--invert-gripper"]) == 2
    assert main(["sim", "record", "--out", str(tmp_path / "c"), "--camera-lag-ms", "top=3"]) == 2
    assert main(["sim", "record", "--out", str(tmp_path / "d"), "--task", "juggle"]) == 2
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())        # no staging left behind


def test_scene_randomisation_is_seeded_and_limited_to_scene_axes():
    from wp_data.core.errors import UserError
    from wp_data.sim.recording.recorder import Knobs, randomization
    picks = [randomization(s, ("camera", "light", "background"), 3) for s in range(60)]
    assert picks == [randomization(s, ("camera", "light", "background"), 3) for s in range(60)]
    assert {p.axis for p in picks} == {"camera", "light", "background"}
    assert {p.level for p in picks} == {1, 2, 3} and all(p.seed == s for s, p in enumerate(picks))
    assert randomization(0, (), 3) is None
    with pytest.raises(UserError, match="layout"):
        Knobs(randomize=("layout",)).check()


@pytest.mark.mujoco
def test_fps_30_records_at_30_hz_with_joint_states_at_100(tmp_path):
    out = tmp_path / "fps30"
    truth = _record(out, "mcap", "--fps", "30", "--camera-lag-ms", "agentview=35")
    (ep,) = truth["episodes"]
    assert truth["fps"] == 30 and ep["success"]                    # the expert still works at 30 Hz
    streams = {s.name: s for s in recording.read_streams(out / ep["file"], None)}
    cam = streams["/cam_wrist/image_raw/compressed"]
    assert len(cam) == ep["frames"]
    assert np.diff(cam.timestamps).min() >= 33_333_333 and np.diff(cam.timestamps).max() <= 33_333_334
    assert np.median(np.diff(streams["/joint_states"].timestamps)) == 10_000_000
    lagged = streams["/cam_agentview/image_raw/compressed"].timestamps - cam.timestamps
    assert np.all(lagged == 35_000_000)
    assert main(["sim", "record", "--out", str(tmp_path / "bad"), "--fps", "25"]) == 2
