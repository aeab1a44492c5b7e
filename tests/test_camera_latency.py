"""CAMERA_LATENCY against the recorder's truth: an agentview lag is found at 20 and 30 fps,
where CAMERA_SKEW against the unlagged wrist camera aliases it below its tolerance (35 ms
reads as 15 ms at 20 fps, 1.7 ms at 30 fps); a small lag is not flagged."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from wp_data.cli import main

PROFILE = Path(__file__).resolve().parents[1] / "pipelines" / "sim_mcap.yaml"
LAGS = (0.0, 5.0, 35.0)
EPISODES = 2


@pytest.fixture(scope="module", params=[20, 30])
def recordings(request, tmp_path_factory):
    """Per fps: the same two expert episodes written once per agentview lag by the recorder's rig."""
    from wp_data.sim.recording.bag_writers import write_mcap
    from wp_data.sim.recording.recorder import EPOCH_NS, Knobs, rig_messages, simulate
    from wp_data.sim.envs.tasks import SimTask
    fps = request.param
    task = SimTask("lift", 64, control_hz=fps)
    logs = [simulate(task, seed) for seed in range(EPISODES)]
    task.close()
    assert all(log.success and log.fps == fps for log in logs)
    root = tmp_path_factory.mktemp(f"lat{fps}")
    out = {}
    for lag in LAGS:
        folder = root / f"lag{lag:g}"
        folder.mkdir()
        knobs = Knobs(camera_lag_ms={"agentview": lag})
        for i, log in enumerate(logs):
            msgs, truth = rig_messages(log, task.instruction, knobs, EPOCH_NS + i * 100 * 10**9)
            assert truth["cameras"]["agentview"]["lag_ms"] == lag
            write_mcap(folder / f"episode_{i:04d}.mcap", msgs)
        out[lag] = folder
    return fps, out


def _latency(folder: Path, tmp_path: Path) -> tuple[list[dict], dict]:
    report = tmp_path / f"{folder.name}.json"
    assert main(["validate", str(folder), "--profile", str(PROFILE), "--json", str(report)]) in (0, 1)
    found = json.loads(report.read_text())["findings"]
    return [f for f in found if f["check"] == "CAMERA_LATENCY"], [f for f in found if f["check"] == "CAMERA_SKEW"]


@pytest.mark.mujoco
@pytest.mark.slow
@pytest.mark.parametrize("lag", LAGS)
def test_camera_latency_matches_the_recorder_truth(recordings, lag, tmp_path):
    fps, folders = recordings
    latency, skew = _latency(folders[lag], tmp_path)
    flagged = {f["stream"]: f["value"] for f in latency}
    assert not skew            # the issue: nearest-frame skew reads 35 ms as 15 (20 fps) or 1.7 ms (30 fps)
    if lag > 20:
        assert set(flagged) == {"agentview"}, latency
        assert flagged["agentview"] == pytest.approx(lag, abs=8.0), latency
        assert "older than their stamps" in latency[0]["message"]
    else:
        assert not flagged, latency


@pytest.mark.mujoco
@pytest.mark.slow
def test_measured_latency_and_header_offset_go_to_the_evidence(recordings):
    from wp_data.core.profile import load_profile
    from wp_data.validate.run import validate
    fps, folders = recordings
    result = validate(folders[35.0], load_profile(PROFILE), progress=False)
    m = result.evidence.latency["agentview"]
    assert m["episodes"] == EPISODES and m["frames"] >= 20 and m["fit"] > 0.5
    assert m["header_minus_log_ms"] == pytest.approx(-1.0)              # the 1 ms transport
    per_file = [v["latency_ms"] for k, v in result.evidence.latency.items() if k.endswith(": agentview")]
    assert len(per_file) == EPISODES and np.all(np.abs(np.array(per_file) - 35) < 15), per_file


def test_no_motion_is_not_judged(tmp_path):
    """A camera that sees nothing move gets no finding, and the report says why."""
    from wp_data.core.episode import RawStream
    from wp_data.validate.camera_latency import LatencyCheck
    from wp_data.validate.evidence import Evidence
    from wp_data.validate.findings import Config
    t_cam = np.arange(40) * 50_000_000
    t_arm = np.arange(200) * 10_000_000
    cam = RawStream("cam", "image", t_cam, [np.full((16, 16, 3), 90, np.uint8)] * 40, clock="header")
    arm = RawStream("/joint_states", "vector", t_arm, np.sin(t_arm / 3e8)[:, None] * np.ones(7),
                    msgtype="sensor_msgs/msg/JointState")
    evidence = Evidence()
    check = LatencyCheck(Config(), evidence)
    check.add([cam, arm])
    assert check.finish() == [] and "too little image motion" in evidence.latency["cam"]["reason"]


# --- tests/support/rigs.py's arm6 recorded one ROS 2 bag per 15 s episode, cameras that see the arm ---

SIDE = "/cam_side/image_raw"


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """Four arm6 episodes and the starter profile inspect writes for them."""
    from support.rigs import write_episode_bags
    root = tmp_path_factory.mktemp("rig")
    write_episode_bags(root / "bags", "arm6", n=4, seconds=15.0)
    assert main(["inspect", str(root / "bags" / "episode_000"), "--write-profile", str(root / "p.yaml")]) == 0
    return root / "bags", root / "p.yaml"


def _side_name(profile: Path) -> str:
    import yaml
    return next(c["name"] for c in yaml.safe_load(profile.read_text())["cameras"] if c["topic"] == SIDE)


def test_40ms_camera_found_on_per_episode_bags_with_defaults(rig, tmp_path, capsys):
    """The issue's rig: 30/30/15 Hz cameras, the side one stamped 40 ms after exposure."""
    from support.rigs import LATENCY_MS
    bags, profile = rig
    side = _side_name(profile)
    report = tmp_path / "report.json"
    main(["validate", str(bags), "--profile", str(profile), "--json", str(report), "--html",
          str(tmp_path / "r.html"), "--no-progress"])
    r = json.loads(report.read_text())
    latency = [f for f in r["findings"] if f["check"] == "CAMERA_LATENCY"]
    assert [f["stream"] for f in latency] == [side], latency
    assert latency[0]["value"] == pytest.approx(LATENCY_MS, abs=8.0)
    assert f"cameras.{side}.latency_ms:" in latency[0]["message"]
    out = capsys.readouterr().out
    assert f"{side}: camera {side}: images older than their stamps by" in out
    # mixed rates are normal: no camera against the average rate, no 15-vs-30 Hz pairing as skew
    assert not [f for f in r["findings"] if f["check"] in ("FPS_MISMATCH", "CAMERA_SKEW")]


def test_camera_not_judged_is_shown_not_passed(rig, tmp_path, capsys, monkeypatch):
    """A fit under min_fit: status 'not judged' with the reason, in the terminal and the HTML."""
    from wp_data.validate.findings import CHECKS
    bags, profile = rig
    monkeypatch.setitem(CHECKS["CAMERA_LATENCY"].defaults, "min_fit", 0.99)
    report, html = tmp_path / "report.json", tmp_path / "report.html"
    main(["validate", str(bags), "--profile", str(profile), "--json", str(report), "--html", str(html),
          "--no-progress"])
    check = next(c for c in json.loads(report.read_text())["checks"] if c["id"] == "CAMERA_LATENCY")
    assert check["status"] == "not judged" and len(check["not_judged"]) == 3
    assert all("latency not judged" in why for why in check["not_judged"].values())
    out = capsys.readouterr().out
    side = _side_name(profile)
    assert "not judged CAMERA_LATENCY" in out and f"{side}: image motion follows" in out
    page = html.read_text()
    assert ">not judged<" in page and "wrist: not judged (image motion follows" in page


def test_action_range_message_prints_plain_numbers():
    from wp_data.validate.findings import indices
    assert indices([np.int64(4), np.int64(0)]) == "[4, 0]" and indices([]) == "[]"


# --- every camera ends judged or 'not judged' with the reason; never a confident wrong number ---

FAST = "/cam_fast/image_raw/compressed"


@pytest.fixture(scope="module")
def fast_rig(tmp_path_factory):
    """arm6 (100 Hz joint states) with a 60 Hz camera beside its 40 ms side camera: two 15 s bags."""
    from dataclasses import replace
    from support.rigs import RIGS, Camera, write_episode_bags
    rig = replace(RIGS["arm6"], name="arm6_fast", cameras=[*RIGS["arm6"].cameras, Camera("fast", FAST, 60.0)])
    root = tmp_path_factory.mktemp("fast")
    write_episode_bags(root / "bags", rig, n=2, seconds=15.0)
    return root / "bags"


def _check(report: Path) -> tuple[dict, list[dict]]:
    r = json.loads(report.read_text())
    return (next(c for c in r["checks"] if c["id"] == "CAMERA_LATENCY"),
            [f for f in r["findings"] if f["check"] == "CAMERA_LATENCY"])


def test_a_60hz_camera_does_not_take_the_reference_from_the_others(fast_rig, tmp_path):
    """Cause 1a: the 60 Hz camera has no arm state at twice its rate; the 30 Hz side camera
    still has one (100 Hz joint states) and its 40 ms is found."""
    main(["validate", str(fast_rig), "--json", str(tmp_path / "r.json"), "--no-progress"])
    check, found = _check(tmp_path / "r.json")
    assert [f["stream"] for f in found] == [SIDE], found
    assert found[0]["value"] == pytest.approx(40.0, abs=8.0)
    assert "twice the camera's rate (60 Hz)" in check["not_judged"][FAST]


def test_a_camera_no_recording_could_fit_is_not_judged_across_files(fast_rig, tmp_path):
    """Cause 1b: with several files, the 60 Hz camera's reason is per file only; it must still
    end in not_judged (naming the files), never pass."""
    main(["validate", str(fast_rig), "--json", str(tmp_path / "r.json"), "--no-progress"])
    check, _ = _check(tmp_path / "r.json")
    why = check["not_judged"][FAST]      # the check fails (side is 40 ms late) and says this one
    assert "episode_000:" in why and "episode_001:" in why, why


def test_a_camera_without_motion_in_every_file_is_not_judged():
    """Cause 1b at the check: two recordings, neither with image motion: not judged, both named."""
    from wp_data.core.episode import RawStream
    from wp_data.validate.camera_latency import LatencyCheck
    from wp_data.validate.evidence import Evidence
    from wp_data.validate.findings import Config
    t_cam = np.arange(40) * 50_000_000
    t_arm = np.arange(200) * 10_000_000
    check = LatencyCheck(Config(), Evidence())
    for label in ("a.mcap", "b.mcap"):
        cam = RawStream("cam", "image", t_cam, [np.full((16, 16, 3), 90, np.uint8)] * 40, clock="header")
        arm = RawStream("/joint_states", "vector", t_arm, np.sin(t_arm / 3e8)[:, None] * np.ones(7),
                        msgtype="sensor_msgs/msg/JointState")
        check.add([cam, arm], label)
    assert check.finish() == []
    assert "a.mcap: too little image motion" in check.not_judged["cam"] and "b.mcap:" in check.not_judged["cam"]


def test_a_slow_camera_is_right_or_not_judged(tmp_path):
    """A 10 Hz camera with no latency on two 5 s recordings of small images (zoo draw 14): its
    fit curve is flat over tens of ms, so the old pooled peak read 43 ms. It must not be
    flagged; it is judged within 8 ms of 0 or said not judged."""
    from support import zoo
    d = zoo.draw(14)
    zoo.write(d, tmp_path / "rec", n=2, seconds=5.0)
    main(["validate", str(tmp_path / "rec"), "--json", str(tmp_path / "r.json"), "--no-progress"])
    check, found = _check(tmp_path / "r.json")
    slow = "/left_view/image_raw/compressed"
    assert d.truth["cameras"]["left_view"] == {"topic": slow, "hz": 10.0, "latency_ms": 0.0}
    assert not [f for f in found if f["stream"] == slow], found
    assert slow in check["not_judged"], check
