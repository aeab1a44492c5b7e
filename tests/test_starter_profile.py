"""`wp-data inspect --write-profile` on rigs that are not the Panda: a 6-joint arm with a
separate `/gripper/state` Float32 (no header), a Float32 gripper command and a TwistStamped
delta command; and the same arm with no gripper at all. The starter profile is used as
written: validate and ingest run with no edits."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from support.recording_factory import T0_NS, ros_message
from rosbags.typesys import Stores, get_typestore

from wp_data import cli
from wp_data.core.profile import Profile, load_profile

ARM = [f"joint_{i}" for i in range(1, 7)]
OPEN_M = 0.085          # a parallel gripper's width, metres


def _width(t: np.ndarray, seconds: float) -> np.ndarray:
    """Open, closes from 40% of the episode, opens again at 75%."""
    phase = t / seconds
    closing = np.clip((phase - 0.4) / 0.1, 0, 1) * (1 - np.clip((phase - 0.75) / 0.1, 0, 1))
    return OPEN_M * (1 - closing)


def write_rig(path: Path, gripper: bool = True, seconds: float = 3.0) -> Path:
    """A 6-joint arm rig as MCAP written by mcap_ros2: two raw cameras at 30 Hz, arm joint
    states at 100 Hz, a TwistStamped delta command at 50 Hz and, with `gripper`, a Float32
    gripper width on /gripper/state (50 Hz) and a Float32 target width on /gripper/command."""
    from mcap_ros2.writer import Writer
    ts = get_typestore(Stores.ROS2_HUMBLE)
    size = (32, 40)
    msgs = []

    def stamp(ns):
        return {"stamp": {"sec": int(ns) // 10**9, "nanosec": int(ns) % 10**9}, "frame_id": ""}
    for cam, bright in (("/cam_front/image_raw", 60), ("/cam_wrist/image_raw", 160)):
        for k, t in enumerate(np.arange(0, seconds, 1 / 30)):
            img = np.full((*size, 3), bright, np.uint8)
            img[:, (k * 2) % size[1]] = 255          # a bar that moves
            ns = T0_NS + int(t * 1e9)
            msgs.append((ns + 20_000_000, cam, "sensor_msgs/msg/Image", {
                "header": stamp(ns), "height": size[0], "width": size[1], "encoding": "rgb8",
                "step": size[1] * 3, "data": img.tobytes()}))
    for t in np.arange(0, seconds, 0.01):
        ns = T0_NS + int(t * 1e9)
        pos = [float(0.3 * np.sin(t + j)) for j in range(6)]
        msgs.append((ns + 500_000, "/arm/joint_states", "sensor_msgs/msg/JointState", {
            "header": stamp(ns), "name": ARM, "position": pos, "velocity": [0.0] * 6, "effort": [0.0] * 6}))
    for t in np.arange(0, seconds, 0.02):
        ns = T0_NS + int(t * 1e9)
        v = [0.05 * np.sin(t), 0.05 * np.cos(t), 0.02 * np.sin(2 * t)]
        msgs.append((ns + 1_000_000, "/servo/delta_twist", "geometry_msgs/msg/TwistStamped", {
            "header": stamp(ns), "twist": {"linear": dict(zip("xyz", map(float, v))),
                                           "angular": {"x": 0.0, "y": 0.0, "z": float(0.1 * np.sin(t))}}}))
        if gripper:
            msgs.append((ns + 800_000, "/gripper/state", "std_msgs/msg/Float32",
                         {"data": float(_width(np.array([t]), seconds)[0])}))
    if gripper:
        for t in np.arange(0, seconds, 0.1):
            ns = T0_NS + int(t * 1e9)
            msgs.append((ns, "/gripper/command", "std_msgs/msg/Float32",
                         {"data": float(_width(np.array([t + 0.15]), seconds)[0])}))
    msgs.sort(key=lambda m: m[0])
    with open(path, "wb") as f:
        w = Writer(f)
        schemas = {}
        for log_ns, topic, msgtype, d in msgs:
            if msgtype not in schemas:
                schemas[msgtype] = w.register_msgdef(msgtype, ts.generate_msgdef(msgtype, ros_version=2)[0])
            ros_message(ts, msgtype, d)      # the dict is a valid message of its type
            w.write_message(topic, schemas[msgtype], d, log_time=log_ns, publish_time=log_ns)
        w.finish()
    return path


def _starter(tmp_path: Path, rec: Path, capsys) -> tuple[Path, str]:
    out = tmp_path / "my_rig.yaml"
    assert cli.main(["inspect", str(rec), "--write-profile", str(out)]) == 0
    return out, capsys.readouterr().err


def _validate(rec: Path, profile: Path, tmp_path: Path) -> dict:
    report = tmp_path / "report.json"
    cli.main(["validate", str(rec), "--profile", str(profile), "--json", str(report), "--no-progress"])
    return json.loads(report.read_text())


def test_a_separate_gripper_state_topic_is_proposed_explained_and_validates_as_written(tmp_path, capsys):
    rec = write_rig(tmp_path / "rig.mcap")
    path, err = _starter(tmp_path, rec, capsys)
    starter = load_profile(path)
    g = starter.gripper
    assert g is not None and g.topic == "/gripper/state" and g.field == "data" and g.clock == "log"
    assert g.open == pytest.approx(OPEN_M, abs=1e-6) and g.closed == pytest.approx(0.0, abs=1e-6)
    assert starter.action.topic == "/servo/delta_twist" and starter.action.gripper_topic == "/gripper/command"
    assert [s.topic for s in starter.state] == ["/arm/joint_states"] and starter.state[0].names == ARM
    text = path.read_text()
    assert "# guessed: gripper state -> /gripper/state (std_msgs/Float32 named like a gripper state" in text
    assert "# undecided: gripper: which end is open" in text and "docs/profile.md" in text
    # the comment sits above the section it explains
    assert text.index("# guessed: gripper state") < text.index("\ngripper:") < text.index("\naction:")
    assert "guessed: gripper state -> /gripper/state" in err and "profile reference: docs/profile.md" in err
    report = _validate(rec, path, tmp_path)
    checks = {c["id"]: c["status"] for c in report["checks"]}
    assert checks["GRIPPER_LAG"] != "skipped" and checks["GRIPPER_RANGE"] != "skipped"
    assert [f for f in report["findings"] if f["check"].startswith("GRIPPER")] == []
    out = tmp_path / "dataset"
    assert cli.main(["ingest", str(rec), "--profile", str(path), "--out", str(out)]) == 0
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["features"]["observation.state"]["names"][-1] == "gripper"
    assert info["features"]["action"]["names"][-1] == "gripper"


def test_no_gripper_found_is_said_and_the_gripper_checks_are_not_judged(tmp_path, capsys):
    rec = write_rig(tmp_path / "arm.mcap", gripper=False)
    path, err = _starter(tmp_path, rec, capsys)
    assert load_profile(path).gripper is None
    assert "no gripper found" in path.read_text() and "undecided: gripper: no gripper found" in err
    report = _validate(rec, path, tmp_path)
    gripper_checks = [c for c in report["checks"] if c["id"].startswith("GRIPPER")]
    assert gripper_checks and all(c["status"] == "skipped" for c in gripper_checks)
    assert not [f for f in report["findings"] if f["check"].startswith("GRIPPER")]
    assert any("GRIPPER_LAG: not judged" in n for n in report["notes"])
    assert cli.main(["ingest", str(rec), "--profile", str(path), "--out", str(tmp_path / "ds")]) == 0


def test_finger_joints_inside_the_arm_joint_states_are_the_gripper():
    from wp_data.ingest.starter_profile import starter_profile
    names = ARM + ["finger_joint"]
    report = {"file": "x", "topics": [{
        "topic": "/joint_states", "type": "sensor_msgs/msg/JointState", "kind": "vector", "count": 10,
        "note": None, "rate_hz": 100.0, "header_minus_log_ms": {"median": 0.0}, "joint_names": names,
        "value_range": [0.0, 0.04]}]}
    guesses, undecided = [], []
    p = starter_profile(report, guesses=guesses, undecided=undecided)
    assert p["gripper"]["topic"] == "/joint_states" and p["gripper"]["names"] == ["finger_joint"]
    assert p["state"][0]["names"] == ARM
    assert any("finger joint finger_joint" in g for g in guesses)


@pytest.mark.parametrize("section, text", [
    ("align", {"overrides": {"front": {"tolerence_ms": 5}}}),
    ("align", {"overrides": {"frnt": {"tolerance_ms": 5}}}),
    ("gripper", {"topic": "/g", "opn": 1.0}),
    ("action", {"from": "command", "topic": "/t", "gripper_topc": "/g"}),
    ("filters", {"noops": {"enable": True}}),
])
def test_every_section_refuses_unknown_keys_naming_the_valid_ones(tmp_path, section, text):
    from wp_data.core.profile import ProfileError
    spec = {"cameras": [{"name": "front", "topic": "/cam"}], section: text}
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(spec))
    with pytest.raises(ProfileError) as e:
        load_profile(path)
    msg = str(e.value)
    assert "valid" in msg and ("tolerance_ms" in msg or "front" in msg or "open" in msg
                               or "gripper_topic" in msg or "enabled" in msg)
    assert Profile.model_validate({"cameras": spec["cameras"]})    # the same profile without the typo loads
