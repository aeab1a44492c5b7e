"""A rig without ROS: MCAP with Foxglove schemas, protobuf images and JSON everything else
(Rig B of the issue "Any rig by construction"). Its images, stamps, joint names, gripper and
task are read as a ROS rig's are, the starter profile is used as written (validate, ingest,
load with LeRobot), and an image topic that cannot be read is said, never dropped silently."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from support.foxglove_writer import RIG_B_LATENCY_MS, write_foxglove_mcap, write_rig_b

from wp_data import cli
from wp_data.core.profile import load_profile
from wp_data.sources import recording

T0 = 1_700_000_000 * 10**9
JOINTS = ["shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3"]


def _header(ns: int) -> dict:
    return {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": "cam"}


def _frames(n: int = 12) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (8, 10, 3), dtype=np.uint8) for _ in range(n)]


def _messages(frames: list[np.ndarray]) -> list[tuple[int, str, str, dict]]:
    """PNG, raw bgr8 and joint states at 30 Hz: frame k and the joint state holding k are
    stamped at k/30 s; the images are logged 2 ms after their stamp, the joint states 37 ms
    (a slow bridge), so on log time frame k would meet joint state k - 1."""
    out = []
    for k, img in enumerate(frames):
        ns = T0 + round(k * 1e9 / 30)
        log = ns + 2_000_000
        out.append((log, "/cam/png", "sensor_msgs/msg/CompressedImage",
                    {"header": _header(ns), "format": "png", "data": cv2.imencode(".png", img[..., ::-1])[1].tobytes()}))
        out.append((log, "/cam/raw", "sensor_msgs/msg/Image",
                    {"header": _header(ns), "height": 8, "width": 10, "encoding": "bgr8", "is_bigendian": 0,
                     "step": 30, "data": np.ascontiguousarray(img[..., ::-1]).tobytes()}))
        out.append((ns + 37_000_000, "/arm/joint_states", "sensor_msgs/msg/JointState",
                    {"header": _header(ns), "name": JOINTS, "position": [float(k)] * 6, "velocity": [0.0] * 6,
                     "effort": [0.0] * 6}))
    return sorted(out, key=lambda m: m[0])


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
def test_foxglove_images_are_read_with_their_timestamps(tmp_path, encoding):
    frames = _frames()
    path = write_foxglove_mcap(tmp_path / "rig.mcap", _messages(frames), encoding)
    streams = {s.name: s for s in recording.read_streams(path, None)}
    stamps = T0 + np.round(np.arange(len(frames)) * 1e9 / 30).astype(np.int64)
    for topic in ("/cam/png", "/cam/raw"):
        s = streams[topic]
        assert s.kind == "image" and s.clock == "header", (topic, s.kind, s.clock)
        np.testing.assert_array_equal(s.timestamps, stamps)         # timestamp{sec,nsec}, not log time
        for k in (0, 5, 11):
            np.testing.assert_array_equal(s.values[k], frames[k])
    assert streams["/cam/png"].msgtype.startswith("foxglove.CompressedImage")
    assert streams["/cam/raw"].msgtype.startswith("foxglove.RawImage")


def test_the_json_timestamp_times_the_aligned_frames_and_the_name_list_names_the_columns(tmp_path):
    frames = _frames()
    path = write_foxglove_mcap(tmp_path / "rig.mcap", _messages(frames), "json")

    def pairs(clock: str) -> list[tuple[int, int]]:
        """(which frame's image, which joint state) at each aligned frame."""
        profile = load_profile(_write(tmp_path / f"{clock}.yaml", {
            "fps": 30, "cameras": [{"name": "front", "topic": "/cam/png", "clock": clock}],
            "state": [{"topic": "/arm/joint_states", "field": "position", "clock": clock}],
            "action": {"from": "state_delta"}, "align": {"reference": "front"}}))
        ep = recording.read_episode(path, "0", profile)
        assert ep.names["observation.state"] == JOINTS          # not /arm/joint_states_0 ...
        images = ep.features["observation.images.front"]
        return [(next(k for k, f in enumerate(frames) if np.array_equal(f, img)), int(s))
                for img, s in zip(images, ep.features["observation.state"][:, 0])]
    # each image meets the joint state stamped with it; on log time, the one before
    on_stamps = pairs("header")
    assert len(on_stamps) >= len(frames) - 1 and all(i == s for i, s in on_stamps), on_stamps
    assert all(i == s + 1 for i, s in pairs("log")), pairs("log")


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
def test_inspect_proposes_rig_bs_cameras_task_and_moving_gripper(tmp_path, capsys, encoding):
    truth = write_rig_b(tmp_path / "rig_b.mcap", 3.0, encoding)
    out = tmp_path / "prof.yaml"
    assert cli.main(["inspect", truth["path"], "--write-profile", str(out)]) == 0
    text = out.read_text()
    p = load_profile(out)
    assert {c.topic for c in p.cameras} == {c["topic"] for c in truth["cameras"].values()}, text
    assert all(c.clock == "header" for c in p.cameras)
    assert p.task.topic == truth["task_topic"], text
    assert [s.topic for s in p.state] == [truth["joint_topic"]] and p.state[0].names == truth["joint_names"]
    g = p.gripper
    assert g is not None and g.topic == truth["gripper_topic"] and g.field == "data" and g.clock == "header", text
    assert g.open == pytest.approx(truth["gripper_open"], abs=1e-6)
    assert g.closed == pytest.approx(truth["gripper_closed"], abs=1e-6)
    assert "never moved" not in text and "undecided: camera" not in text
    assert p.action.topic == "/arm/joint_command" and p.action.gripper_topic == "/gripper/command"


@pytest.mark.slow   # a minute on 2 cores: a 12 s recording validated and ingested
def test_rig_b_goes_from_its_starter_profile_through_validate_and_ingest_to_lerobot(tmp_path, capsys):
    # 12 s at 96x128: enough image motion to fit the camera latency against the arm
    truth = write_rig_b(tmp_path / "rig_b.mcap", 12.0, "protobuf", size=(96, 128))
    prof = tmp_path / "prof.yaml"
    assert cli.main(["inspect", truth["path"], "--write-profile", str(prof)]) == 0
    names = {c["topic"]: c["name"] for c in yaml.safe_load(prof.read_text())["cameras"]}
    front, wrist = names[truth["cameras"]["front"]["topic"]], names[truth["cameras"]["wrist"]["topic"]]
    report = tmp_path / "raw.json"
    assert cli.main(["validate", truth["path"], "--profile", str(prof), "--json", str(report), "--no-progress"]) in (0, 1)
    r = json.loads(report.read_text())
    latency = [f for f in r["findings"] if f["check"] == "CAMERA_LATENCY"]
    unjudged = next(c["not_judged"] for c in r["checks"] if c["id"] == "CAMERA_LATENCY")
    assert wrist not in [f["stream"] for f in latency], latency     # the wrist camera is on time
    # the front camera's 40 ms: found within +-8 ms, or (one 12 s take) not pinned and said so
    assert [f["stream"] for f in latency] == [front] or front in unjudged, (latency, unjudged)
    assert all(abs(f["value"] - RIG_B_LATENCY_MS) <= 8 for f in latency), latency
    out = tmp_path / "ds"
    assert cli.main(["ingest", truth["path"], "--profile", str(prof), "--out", str(out), "--repo-id", "me/rig_b"]) == 0
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    ds = LeRobotDataset("me/rig_b", root=out)
    assert {f"observation.images.{front}", f"observation.images.{wrist}"} <= set(ds.meta.features)
    assert ds.meta.features["observation.state"]["names"] == [*truth["joint_names"], "gripper"]
    assert ds.num_frames > 300 and ds[0][f"observation.images.{wrist}"].shape == (3, 96, 128)
    assert ds.meta.tasks.index.tolist() == [truth["task"]]


def test_an_image_topic_that_cannot_be_read_is_undecided_and_ingest_warns(tmp_path, capsys):
    """foxglove.CompressedVideo frames and a webp CompressedImage: not readable as images,
    so the starter profile has no cameras, says why for each topic, and ingest says the
    dataset gets no images."""
    from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
    from mcap.writer import Writer
    from mcap_protobuf.schema import register_schema
    msgs = [m for m in _messages(_frames(30)) if m[1] == "/arm/joint_states"]
    webp = write_foxglove_mcap(tmp_path / "webp.mcap", [*msgs, *(
        (log, "/cam/webp", "sensor_msgs/msg/CompressedImage", {"header": _header(log), "format": "webp", "data": b"RIFF"})
        for log, *_ in msgs)], "protobuf")
    video = tmp_path / "video.mcap"
    with open(video, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel("/cam/h264", "protobuf", register_schema(w, CompressedVideo))
        jid = w.register_channel("/arm/joint_states", "json", w.register_schema("rig.JointState", "jsonschema", json.dumps(
            {"type": "object", "properties": {"name": {"type": "array"}, "position": {"type": "array"}}}).encode()))
        for log, _, _, d in msgs:
            w.add_message(cid, log, CompressedVideo(format="h264", data=b"\x00\x00\x01").SerializeToString(), log)
            w.add_message(jid, log + 1, json.dumps({"name": d["name"], "position": d["position"]}).encode(), log + 1)
        w.finish()
    for rec, topic in ((webp, "/cam/webp"), (video, "/cam/h264")):
        prof = tmp_path / f"{rec.stem}.yaml"
        assert cli.main(["inspect", str(rec), "--write-profile", str(prof)]) == 0
        err = capsys.readouterr().err
        assert load_profile(prof).cameras == []
        line = next(ln for ln in prof.read_text().splitlines() if ln.startswith("# undecided: camera"))
        assert topic in line and ("webp" in line or "CompressedVideo" in line), line
        assert f"undecided: camera {topic}" in err
        out = tmp_path / f"ds_{rec.stem}"
        assert cli.main(["ingest", str(rec), "--profile", str(prof), "--out", str(out)]) == 0
        warnings = json.loads((out / "ingest_report.json").read_text())["warnings"]
        assert any("no cameras" in w and topic in w for w in warnings), warnings
        assert topic in capsys.readouterr().err


def test_a_foxglove_jpeg_that_declares_a_huge_frame_is_refused_before_decoding(tmp_path):
    jpg = bytearray(cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes())
    sof = jpg.index(b"\xff\xc0")
    jpg[sof + 5:sof + 9] = (30000).to_bytes(2, "big") * 2          # the SOF says 30000 x 30000
    path = write_foxglove_mcap(tmp_path / "bomb.mcap", [
        (T0 + k, "/cam", "sensor_msgs/msg/CompressedImage", {"header": _header(T0 + k), "format": "jpeg",
                                                             "data": bytes(jpg)}) for k in range(3)], "protobuf")
    [s] = recording.read_streams(path, None)
    with pytest.raises(ValueError, match="decompression bomb"):
        s.values[0]


def test_pose_joint_states_and_text_shapes_read_as_their_ros_types(tmp_path):
    """foxglove.PoseInFrame and foxglove.JointStates as protobuf, a JSON {data: str} task."""
    from foxglove_schemas_protobuf.JointState_pb2 import JointState
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
    from foxglove_schemas_protobuf.Pose_pb2 import Pose
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
    from google.protobuf.timestamp_pb2 import Timestamp
    from mcap.writer import Writer
    from mcap_protobuf.schema import register_schema
    path = tmp_path / "shapes.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        pose = w.register_channel("/ee_pose", "protobuf", register_schema(w, PoseInFrame))
        joints = w.register_channel("/joints", "protobuf", register_schema(w, JointStates))
        task = w.register_channel("/instruction", "json", w.register_schema("rig.Instruction", "jsonschema", json.dumps(
            {"type": "object", "properties": {"data": {"type": "string"}}}).encode()))
        for k in range(5):
            ns = T0 + k * 10**8
            ts = Timestamp(seconds=ns // 10**9, nanos=ns % 10**9)
            w.add_message(pose, ns + 5, PoseInFrame(timestamp=ts, pose=Pose(
                position=Vector3(x=k, y=1, z=2), orientation=Quaternion(w=1))).SerializeToString(), ns + 5)
            w.add_message(joints, ns + 5, JointStates(timestamp=ts, joints=[
                JointState(name="a", position=k), JointState(name="b", position=-k)]).SerializeToString(), ns + 5)
        w.add_message(task, T0, json.dumps({"data": "stack the cups"}).encode(), T0)
        w.finish()
    s = {x.name: x for x in recording.read_streams(path, None)}
    np.testing.assert_array_equal(s["/ee_pose"].values[:, :4], [[k, 1, 2, 0] for k in range(5)])
    assert s["/ee_pose"].values.shape[1] == 7 and s["/ee_pose"].clock == "header"
    assert s["/joints"].names == ["a", "b"] and s["/joints"].timestamps[1] == T0 + 10**8
    np.testing.assert_array_equal(s["/joints"].values[:, 1], -np.arange(5))
    assert s["/instruction"].kind == "text" and s["/instruction"].values == ["stack the cups"]


def _write(path: Path, spec: dict) -> Path:
    path.write_text(yaml.safe_dump(spec))
    return path
