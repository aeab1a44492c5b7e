"""Recordings in (MCAP, ROS 1 bag, ROS 2 bags with sqlite3 and mcap storage), episodes out.

Recordings are written by the real writers (tests/support/recording_factory.py); bad input must
come back as one SourceError naming file, topic and time, never a traceback.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from support.recording_factory import FORMATS, JOINTS, TOPICS, frame_id_of, ros_message, write_teleop_recording
from rosbags.typesys import Stores, get_typestore

from wp_data import cli
from wp_data.core.episode import SourceError
from wp_data.core.profile import Profile, load_profile
from wp_data.sources import messages as m
from wp_data.sources import image_decode, payloads
from wp_data.sources import recording

PANDA = Path(__file__).resolve().parents[1] / "pipelines" / "teleop_ros2_panda.yaml"
SUFFIX = {"mcap": ".mcap", "rosbag1": ".bag", "rosbag2_sqlite3": "", "rosbag2_mcap": ""}


def small_panda() -> Profile:
    """The shipped Panda profile with small images, so tests stay fast."""
    p = load_profile(PANDA)
    for c in p.cameras:
        c.resize = (48, 64)
    return p


def write(tmp_path: Path, fmt: str = "mcap", name: str = "rec", **kw) -> dict:
    return write_teleop_recording(tmp_path / f"{name}_{fmt}{SUFFIX[fmt]}", fmt, **kw)


# ---------------------------------------------------------------- the four containers

@pytest.fixture(scope="module")
def four(tmp_path_factory) -> dict[str, dict]:
    d = tmp_path_factory.mktemp("formats")
    return {fmt: write(d, fmt, seconds=1.5, episodes=2, seed=7) for fmt in FORMATS}


def test_every_container_gives_the_same_episodes(four):
    p = small_panda()
    reference = None
    for fmt, truth in four.items():
        assert recording.detect(truth["path"]), fmt
        assert recording.list_episodes(truth["path"], p) == ["0", "1"], fmt
        eps = [recording.read_episode(truth["path"], i, p) for i in ("0", "1")]
        for ep in eps:
            assert ep.features["observation.images.agentview"].shape[1:] == (48, 64, 3)
            assert ep.features["observation.state"].shape[1] == 8 and ep.features["action"].shape[1] == 7
            assert ep.task == "pick up the red block" and ep.fps == 20
            assert ep.provenance["image_orientation"] == {"agentview": "upright", "wrist": "upright"}
        if reference is None:
            reference = eps
            continue
        for a, b in zip(reference, eps):
            assert a.features.keys() == b.features.keys()
            for k in a.features:
                np.testing.assert_array_equal(a.features[k], b.features[k], err_msg=f"{fmt} {k}")


def test_read_streams_without_profile_finds_topics_by_type(four):
    truth = four["rosbag2_sqlite3"]
    streams = {s.name: s for s in recording.read_streams(truth["path"], None)}
    assert streams[TOPICS["front"]].kind == "image" and streams[TOPICS["wrist"]].kind == "image"
    assert streams[TOPICS["joints"]].kind == "vector" and streams[TOPICS["task"]].kind == "text"
    assert streams[TOPICS["task"]].values == ["pick up the red block"] * 2
    for key in ("front", "wrist", "joints"):
        t = truth["topics"][TOPICS[key]]
        np.testing.assert_array_equal(streams[TOPICS[key]].timestamps, t["header_ns"])
        np.testing.assert_array_equal(streams[TOPICS[key]].log_times, t["log_ns"])
    wrist = streams[TOPICS["wrist"]]
    assert frame_id_of(wrist.values[5]) == truth["topics"][TOPICS["wrist"]]["frame_ids"][5]
    np.testing.assert_allclose(streams[TOPICS["joints"]].values, truth["topics"][TOPICS["joints"]]["values"])
    assert streams[TOPICS["joints"]].names == JOINTS


def test_ingest_writes_a_dataset_lerobot_loads_and_quarantines_bad_files(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from wp_data.ingest.run import ingest
    good = write(tmp_path, "mcap", "good", seconds=1.0, episodes=2, seed=2)
    bad = write(tmp_path, "rosbag1", "bad", seconds=1.0, episodes=2, seed=2, defects={"nan": "joints"})
    prof = tmp_path / "profile.yaml"
    spec = yaml.safe_load(PANDA.read_text())
    for c in spec["cameras"]:
        c["resize"] = [48, 64]
    prof.write_text(yaml.safe_dump(spec))
    p = load_profile(prof)
    expected = [recording.read_episode(good["path"], i, p) for i in ("0", "1")]
    out = tmp_path / "ds"
    report = ingest([good["path"], bad["path"]], out, prof, progress=False)
    assert report["totals"]["episodes_written"] == 2
    reasons = [q["reason"] for q in report["quarantined"]]
    nan_t = truth_time_of_nan(bad)
    assert any("NaN" in r and TOPICS["joints"] in r and bad["path"] in r and f"t={nan_t / 1e9:.6f}s" in r
               for r in reasons), reasons
    ds = LeRobotDataset("local/dataset", root=out)
    assert ds.meta.total_episodes == 2 and ds.num_frames == sum(e.length for e in expected)
    frame = ds[expected[0].length + 3]     # episode 1, frame 3
    np.testing.assert_allclose(frame["observation.state"].numpy(), expected[1].features["observation.state"][3],
                               atol=1e-6)
    np.testing.assert_allclose(frame["action"].numpy(), expected[1].features["action"][3], atol=1e-6)
    img = (frame["observation.images.agentview"].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8)
    assert abs(int(img.mean()) - int(expected[1].features["observation.images.agentview"][3].mean())) <= 6
    assert frame["task"] == "pick up the red block"


def truth_time_of_nan(truth: dict) -> int:
    t = truth["topics"][TOPICS["joints"]]
    return int(t["log_ns"][np.flatnonzero(np.isnan(t["values"]).any(axis=1))[0]])


# ---------------------------------------------------------------- bad input

def one_line(e: pytest.ExceptionInfo) -> str:
    msg = str(e.value)
    assert "\n" not in msg and "Traceback" not in msg
    return msg


def stamp(ns: int) -> str:
    return f"t={ns / 1e9:.6f}s"


@pytest.mark.parametrize("fmt", ["mcap", "rosbag2_sqlite3"])
def test_type_change_names_topic_and_time(tmp_path, fmt):
    truth = write(tmp_path, fmt, seconds=1.0, defects={"type_change": "twist"})
    log = truth["topics"][TOPICS["twist"]]["log_ns"]
    with pytest.raises(SourceError) as e:
        recording.read_episode(truth["path"], "0", Profile.model_validate(_per_file()))
    msg = one_line(e)
    assert "type changes from geometry_msgs/msg/TwistStamped to geometry_msgs/msg/Twist" in msg
    assert TOPICS["twist"] in msg and stamp(log[len(log) // 2]) in msg


def _per_file() -> dict:
    spec = yaml.safe_load(PANDA.read_text())
    spec["episodes"] = {"split": "per_file"}
    for c in spec["cameras"]:
        c["resize"] = [48, 64]
    return spec


@pytest.mark.parametrize("defect, key, words, fmt", [
    ("nan", "joints", "NaN or infinite", "mcap"),
    ("non_monotonic", "joints", "header timestamps go backwards", "rosbag1"),
    ("negative_stamp", "gripper", "zero or negative", "rosbag2_mcap"),
    ("size_change", "wrist", "image size changes from 80x64 to 40x32", "mcap"),
    ("size_change", "front", "image size changes from 80x64 to 40x32 mid-episode", "mcap"),
])
def test_bad_streams_name_file_topic_and_time(tmp_path, defect, key, words, fmt):
    truth = write(tmp_path, fmt, seconds=1.0, defects={defect: key})
    # front is resized: a size change must show even though every output frame is 48x64
    p = Profile.model_validate(_per_file() | {"cameras": [{"name": "agentview", "topic": TOPICS["front"],
                                                           "resize": [48, 64]},
                                                          {"name": "wrist", "topic": TOPICS["wrist"]}]})
    with pytest.raises(SourceError) as e:
        recording.read_episode(truth["path"], "0", p)
    msg = one_line(e)
    t = truth["topics"][TOPICS[key]]
    k = len(t["header_ns"]) // 2
    when = t["log_ns"][k + 1 if defect == "non_monotonic" else k]   # errors give the message's log time
    assert words in msg and TOPICS[key] in msg and truth["path"] in msg, msg
    if defect != "size_change" or key == "wrist":   # JPEG sizes are seen at the first decoded frame after k
        assert stamp(when) in msg, msg
    else:
        assert "t=" in msg


def test_missing_topic_and_empty_recording(tmp_path):
    p = Profile.model_validate(_per_file())
    missing = write(tmp_path, "mcap", "missing", seconds=1.0, defects={"missing_topic": "joints"})
    with pytest.raises(SourceError) as e:
        recording.read_episode(missing["path"], "0", p)
    assert "required topic" in one_line(e) and TOPICS["joints"] in str(e.value)
    for fmt in ("mcap", "rosbag1", "rosbag2_sqlite3"):
        empty = write(tmp_path, fmt, "empty", seconds=1.0, defects={"empty": True})
        with pytest.raises(SourceError) as e:
            recording.read_episode(empty["path"], "0", p)
        assert "empty" in one_line(e) and empty["path"] in str(e.value)
        with pytest.raises(SourceError):
            recording.read_streams(empty["path"], None)


def test_truncated_and_bad_crc_files(tmp_path, capsys):
    p = Profile.model_validate(_per_file())
    for fmt in ("mcap", "rosbag1"):
        cut = write(tmp_path, fmt, "cut", seconds=1.0, defects={"truncate": 0.6})
        with pytest.raises(SourceError) as e:
            recording.read_episode(cut["path"], "0", p)
        assert cut["path"] in one_line(e)
        if fmt == "mcap":   # read up to the cut, which inspect reports (issue 16 item 5)
            assert cli.main(["inspect", cut["path"]]) == 0
            assert "RECORDING_TRUNCATED" in capsys.readouterr().err
        else:
            assert cli.main(["inspect", cut["path"]]) == 2
            assert capsys.readouterr().err.count("\n") == 1
    crc = write(tmp_path, "mcap", "crc", seconds=1.0, defects={"bad_crc": True})
    with pytest.raises(SourceError) as e:
        recording.read_episode(crc["path"], "0", p)
    assert "crc validation failed" in one_line(e).lower() and crc["path"] in str(e.value)


def test_mcap_without_summary_is_read_by_linear_scan(tmp_path):
    from mcap.writer import Writer as McapWriter
    truth = write(tmp_path, "mcap", "indexed", seconds=1.0, seed=5)
    # rewrite the same records with no chunks, indexes or summary
    from mcap.reader import make_reader
    bare = tmp_path / "bare.mcap"
    with open(truth["path"], "rb") as src, open(bare, "wb") as dst:
        r = make_reader(src)
        w = McapWriter(dst, use_chunking=False, use_statistics=False, use_summary_offsets=False,
                       repeat_channels=False, repeat_schemas=False)
        w.start(profile="ros2", library="test")
        ids = {}
        for schema, channel, msg in r.iter_messages(log_time_order=False):
            if channel.topic not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.topic] = w.register_channel(channel.topic, channel.message_encoding, sid)
            w.add_message(ids[channel.topic], msg.log_time, msg.data, msg.publish_time)
        w.finish()
    p = Profile.model_validate(_per_file())
    a = recording.read_episode(truth["path"], "0", p)
    b = recording.read_episode(bare, "0", p)
    for k in a.features:
        np.testing.assert_array_equal(a.features[k], b.features[k])


# ---------------------------------------------------------------- messages

def test_json_channels_decode(tmp_path):
    from mcap.writer import Writer as McapWriter
    path = tmp_path / "json.mcap"
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start()
        sid = w.register_schema("sensor_msgs/JointState", "jsonschema", b'{"type": "object"}')
        cid = w.register_channel("/joints", "json", sid)
        for k in range(30):
            stamp_ns = 10**18 + k * 10**7
            msg = {"header": {"stamp": {"sec": stamp_ns // 10**9, "nsec": stamp_ns % 10**9}},
                   "name": ["a", "b"], "position": [k * 0.1, -k * 0.1]}
            w.add_message(cid, stamp_ns + 10**6, json.dumps(msg).encode(), stamp_ns + 10**6)
        w.finish()
    [s] = recording.read_streams(path, None)
    assert s.kind == "vector" and s.clock == "header" and s.timestamps[0] == 10**18
    np.testing.assert_allclose(s.values[:, 1], -np.arange(30) * 0.1)


def _img_msg(ts, encoding: str, img: np.ndarray, pad: int = 4):
    h, w = img.shape[:2]
    row = img.reshape(h, -1).view(np.uint8) if img.dtype != np.uint8 else img.reshape(h, -1)
    step = row.shape[1] + pad
    data = np.zeros((h, step), np.uint8)
    data[:, : row.shape[1]] = row
    return ros_message(ts, "sensor_msgs/msg/Image", {"height": h, "width": w, "encoding": encoding,
                                                     "step": step, "data": data.tobytes()})


def test_image_encodings_decode_to_rgb():
    ts = get_typestore(Stores.ROS2_HUMBLE)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (6, 5, 3), dtype=np.uint8)
    alpha = np.full((6, 5, 1), 200, np.uint8)
    cases = {"rgb8": rgb, "bgr8": rgb[..., ::-1], "rgba8": np.concatenate([rgb, alpha], 2),
             "bgra8": np.concatenate([rgb[..., ::-1], alpha], 2)}
    for enc, px in cases.items():
        msg = _img_msg(ts, enc, np.ascontiguousarray(px))
        np.testing.assert_array_equal(image_decode.decode_image(payloads.image_payload(msg, "sensor_msgs/msg/Image", "/c")), rgb, enc)
    mono = rgb[..., 0].copy()
    got = image_decode.decode_image(payloads.image_payload(_img_msg(ts, "mono8", mono), "sensor_msgs/msg/Image", "/c"))
    np.testing.assert_array_equal(got, np.repeat(mono[..., None], 3, 2))
    depth = rng.integers(0, 5000, (6, 5), dtype=np.uint16)
    got = image_decode.decode_image(payloads.image_payload(_img_msg(ts, "16UC1", depth), "sensor_msgs/msg/Image", "/d"))
    assert got.dtype == np.uint16
    np.testing.assert_array_equal(got, depth)
    import cv2
    ok, png = cv2.imencode(".png", rgb[..., ::-1])
    msg = ros_message(ts, "sensor_msgs/msg/CompressedImage", {"format": "png", "data": png.tobytes()})
    np.testing.assert_array_equal(image_decode.decode_image(payloads.image_payload(msg, "sensor_msgs/msg/CompressedImage", "/c")), rgb)
    for bad, typ in (({"encoding": "yuv422", "height": 1, "width": 1, "step": 2, "data": b"\0\0"}, "sensor_msgs/msg/Image"),
                     ({"format": "theora", "data": b""}, "sensor_msgs/msg/CompressedImage")):
        with pytest.raises(SourceError, match=r"topic/key /cam: .*(yuv422|theora).*not supported"):
            payloads.image_payload(ros_message(ts, typ, bad), typ, "/cam")
    with pytest.raises(SourceError, match="sensor_msgs/msg/JointState is not an image type"):
        payloads.image_payload(ros_message(ts, "sensor_msgs/msg/JointState", {}), "sensor_msgs/msg/JointState", "/cam")


def test_vectors_from_each_message_type():
    ts = get_typestore(Stores.ROS2_HUMBLE)
    pose = ros_message(ts, "geometry_msgs/msg/PoseStamped", {"pose": {
        "position": {"x": 1, "y": 2, "z": 3}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}})
    np.testing.assert_array_equal(m.vector_from(pose, "geometry_msgs/msg/PoseStamped", None), [1, 2, 3, 0, 0, 0, 1])
    np.testing.assert_array_equal(m.vector_from(pose, "geometry_msgs/msg/PoseStamped", "position"), [1, 2, 3])
    twist = ros_message(ts, "geometry_msgs/msg/TwistStamped", {"twist": {"linear": {"x": 1}, "angular": {"z": 2}}})
    np.testing.assert_array_equal(m.vector_from(twist, "geometry_msgs/msg/TwistStamped", None), [1, 0, 0, 0, 0, 2])
    np.testing.assert_array_equal(m.vector_from(twist, "geometry_msgs/msg/TwistStamped", "angular"), [0, 0, 2])
    for typ in ("std_msgs/msg/Float32MultiArray", "std_msgs/msg/Float64MultiArray"):
        arr = ros_message(ts, typ, {"data": [1.5, 2.5]})
        np.testing.assert_array_equal(m.vector_from(arr, typ, "data", index=[1]), [2.5])
    joy = ros_message(ts, "sensor_msgs/msg/Joy", {"axes": [0.1, -0.2], "buttons": [1, 0]})
    np.testing.assert_allclose(m.vector_from(joy, "sensor_msgs/msg/Joy", None), [0.1, -0.2], rtol=1e-6)
    np.testing.assert_array_equal(m.vector_from(joy, "sensor_msgs/msg/Joy", "buttons"), [1, 0])
    js = ros_message(ts, "sensor_msgs/msg/JointState", {"name": ["b", "a"], "position": [2.0, 1.0]})
    np.testing.assert_array_equal(m.vector_from(js, "sensor_msgs/msg/JointState", "position", names=["a", "b"]), [1, 2])
    wrench = ros_message(ts, "geometry_msgs/msg/WrenchStamped", {"wrench": {"force": {"x": 4, "y": 5, "z": 6}}})
    np.testing.assert_array_equal(m.vector_from(wrench, "geometry_msgs/msg/WrenchStamped", "wrench.force"), [4, 5, 6])
    assert m.text_from(ros_message(ts, "std_msgs/msg/String", {"data": "hi"})) == "hi"
    with pytest.raises(ValueError, match="not numbers"):
        m.vector_from(js, "sensor_msgs/msg/JointState", "header.frame_id")


def test_custom_message_definitions_from_the_profile(tmp_path):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import get_types_from_msg
    definition = "std_msgs/Header header\nfloat64 width\nbool grasp\n"
    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(definition, "rig_msgs/msg/GripperCommand"))
    path = tmp_path / "custom_bag"
    with Writer(path, version=9) as w:
        conn = w.add_connection("/rig/gripper", "rig_msgs/msg/GripperCommand", typestore=ts)
        for k in range(5):
            msg = ros_message(ts, "rig_msgs/msg/GripperCommand",
                              {"header": {"stamp": {"sec": 100, "nanosec": k * 1000}}, "width": 0.01 * k, "grasp": True})
            w.write(conn, 100 * 10**9 + k * 1000 + 500, ts.serialize_cdr(msg, "rig_msgs/msg/GripperCommand"))
    # like a bag from before rosbag2 stored message definitions: drop the stored one
    import sqlite3
    with sqlite3.connect(next(path.glob("*.db3"))) as db:
        db.execute("DELETE FROM message_definitions WHERE topic_type = 'rig_msgs/msg/GripperCommand'")
    spec = {"fps": 10, "state": [{"topic": "/rig/gripper", "field": "width"}]}
    with pytest.raises(SourceError, match=r"custom_bag, topic/key /rig/gripper: .*GripperCommand has no definition") as e:
        recording.read_streams(path, Profile.model_validate(spec))
    one_line(e)
    spec["messages"] = {"rig_msgs/msg/GripperCommand": definition}
    [s] = recording.read_streams(path, Profile.model_validate(spec))
    np.testing.assert_allclose(s.values[:, 0], 0.01 * np.arange(5))
    assert s.clock == "header" and s.timestamps[1] == 100 * 10**9 + 1000


# ---------------------------------------------------------------- inspect

def test_inspect_prints_topics_and_writes_a_starter_profile(four, tmp_path, capsys):
    truth = four["rosbag1"]
    out = tmp_path / "starter.yaml"
    assert cli.main(["inspect", truth["path"], "--json", "--write-profile", str(out),
                     "--action-topic", TOPICS["twist"], "--gripper-topic", TOPICS["gripper_cmd"]]) == 0
    report = json.loads(capsys.readouterr().out)
    got = {t["topic"]: t for t in report["topics"]}
    for topic, t in truth["topics"].items():
        assert got[topic]["count"] == len(t["log_ns"])
        assert got[topic]["first_ns"] == t["log_ns"].min() and got[topic]["last_ns"] == t["log_ns"].max()
    assert got[TOPICS["front"]]["rate_hz"] == pytest.approx(30, rel=0.05)
    assert got[TOPICS["front"]]["header_minus_log_ms"]["median"] == pytest.approx(-33.5, abs=1.0)
    assert got[TOPICS["gripper_cmd"]]["header_minus_log_ms"] is None
    starter = load_profile(out)
    assert [c.topic for c in starter.cameras] == sorted([TOPICS["front"], TOPICS["wrist"]], key=lambda t: [
        x["topic"] for x in report["topics"]].index(t))
    assert starter.state[0].topic == TOPICS["joints"] and starter.state[0].names == JOINTS
    assert starter.gripper.topic == TOPICS["gripper"] and starter.task.topic == TOPICS["task"]
    assert starter.episodes.split == "marker" and starter.episodes.topic == TOPICS["marker"]
    assert starter.action.topic == TOPICS["twist"] and starter.action.gripper_topic == TOPICS["gripper_cmd"]
    assert starter.fps == 30
    for c in starter.cameras:
        c.resize = (48, 64)
    ep = recording.read_episode(truth["path"], "1", starter)   # the starter profile reads as written
    assert ep.fps == 30 and ep.features["action"].shape[1] == 7
    assert cli.main(["inspect", truth["path"]]) == 0
    text = capsys.readouterr().out
    assert TOPICS["front"] in text and "sensor_msgs/msg/CompressedImage" in text and "-33." in text


def test_reduced_scale_jpeg_decode_matches_a_full_decode_and_sees_size_changes():
    import cv2
    from support.recording_factory import frame_image
    rng = np.random.default_rng(1)
    texture = cv2.resize(rng.integers(0, 256, (17, 21, 3)).astype(np.uint8), (160, 128))

    def jpeg(k, size=(128, 160)):
        img = frame_image(k, size, texture if size == (128, 160) else None)
        return payloads.ImagePayload(cv2.imencode(".jpg", img[..., ::-1])[1].tobytes(), "jpeg")
    frames = image_decode.ImageFrames([jpeg(k) for k in range(12)])
    assert frames._reduction(0, (32, 40)) == 4
    out, decoded = frames.decode_many(list(range(12)), resize=(32, 40))
    assert out.shape == (12, 32, 40, 3) and (decoded == [32, 40]).all()
    full = np.stack([cv2.resize(frames[k], (40, 32), interpolation=cv2.INTER_AREA) for k in range(12)])
    assert np.abs(out.astype(int) - full).mean() < 3
    assert [frame_id_of(f) for f in out] == list(range(12))
    frames.payloads[7] = jpeg(7, (64, 80))        # a camera that changes resolution mid-way
    out, decoded = frames.decode_many(list(range(12)), resize=(32, 40))
    assert (decoded[7] == [16, 20]).all() and (np.delete(decoded, 7, 0) == [32, 40]).all()
    assert frames.source_size(7) == (64, 80)


def test_json_compressed_images_carry_base64(tmp_path):
    import base64

    import cv2
    from mcap.writer import Writer as McapWriter
    img = np.zeros((8, 10, 3), np.uint8)
    img[..., 0] = 200
    png = base64.b64encode(cv2.imencode(".png", img[..., ::-1])[1].tobytes()).decode()
    path = tmp_path / "json_img.mcap"
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start()
        cid = w.register_channel("/cam", "json", w.register_schema("sensor_msgs/msg/CompressedImage", "jsonschema", b"{}"))
        for k in range(3):
            msg = {"header": {"stamp": {"sec": 5, "nanosec": k}}, "format": "png", "data": png}
            w.add_message(cid, 5 * 10**9 + k + 100, json.dumps(msg).encode(), 5 * 10**9 + k + 100)
        w.finish()
    [s] = recording.read_streams(path, None)
    assert s.kind == "image" and len(s) == 3
    np.testing.assert_array_equal(s.values[2], img)


def test_mcap_with_ros1_channels(tmp_path):
    """What `mcap convert` makes of a ROS 1 bag: ros1 messages with ros1msg schemas."""
    from mcap.writer import Writer as McapWriter
    ts = get_typestore(Stores.ROS1_NOETIC)
    msgdef = ts.generate_msgdef("sensor_msgs/msg/JointState", ros_version=1)[0]
    path = tmp_path / "ros1.mcap"
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start(profile="ros1")
        cid = w.register_channel("/joint_states", "ros1", w.register_schema("sensor_msgs/JointState", "ros1msg",
                                                                           msgdef.encode()))
        for k in range(20):
            msg = ros_message(ts, "sensor_msgs/msg/JointState", {
                "header": {"stamp": {"sec": 7, "nanosec": k * 10**7}}, "name": JOINTS, "position": [k * 0.5] * 7})
            w.add_message(cid, 7 * 10**9 + k * 10**7 + 10**6, ts.serialize_ros1(msg, "sensor_msgs/msg/JointState"),
                          7 * 10**9 + k * 10**7 + 10**6)
        w.finish()
    [s] = recording.read_streams(path, None)
    assert s.clock == "header" and s.timestamps[3] == 7 * 10**9 + 3 * 10**7 and s.names == JOINTS
    np.testing.assert_allclose(s.values[:, 0], np.arange(20) * 0.5)


def test_the_starter_profile_names_cameras_after_their_topics_and_takes_the_recorded_command(four, tmp_path, capsys):
    truth = four["mcap"]
    out = tmp_path / "my_rig.yaml"
    assert cli.main(["inspect", truth["path"], "--write-profile", str(out)]) == 0
    err = capsys.readouterr().err
    starter = load_profile(out)
    names = {c.topic: c.name for c in starter.cameras}
    assert names == {TOPICS["front"]: "cam_front", TOPICS["wrist"]: "cam_wrist"}   # the rig's names, no robot's roles
    assert starter.action.source == "command"
    assert starter.action.topic == TOPICS["twist"] and starter.action.gripper_topic == TOPICS["gripper_cmd"]
    assert f"guessed: action -> command {TOPICS['twist']}" in err and "cam_front (after its topic)" in err
    assert "0msg" not in err                                  # no empty progress bar for a short read
    assert "# guessed: camera" in out.read_text()
    out.write_text("# my edits\n")                              # a second inspect keeps the edited profile
    assert cli.main(["inspect", truth["path"], "--write-profile", str(out)]) == 2
    assert "exists" in capsys.readouterr().err and out.read_text() == "# my edits\n"
    assert cli.main(["inspect", truth["path"], "--write-profile", str(out), "--overwrite"]) == 0


def test_a_misspelled_topic_is_one_grouped_line_that_suggests_the_topic(tmp_path, capsys):
    import yaml
    (tmp_path / "rec").mkdir()
    for i in range(3):
        write_teleop_recording(tmp_path / "rec" / f"s{i}.mcap", "mcap", seconds=0.5, episodes=2)
    spec = yaml.safe_load(PANDA.read_text())
    spec["cameras"][1]["topic"] = "/cam_wirst/image_raw"
    (tmp_path / "typo.yaml").write_text(yaml.safe_dump(spec))
    rc = cli.main(["ingest", str(tmp_path / "rec"), "--profile", str(tmp_path / "typo.yaml"),
                   "--out", str(tmp_path / "ds")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("/cam_wirst/image_raw") == 1, err
    rec = tmp_path / "rec"
    assert f"6 episode(s) in 3 file(s) ({rec / 's0.mcap'}, {rec / 's1.mcap'}, {rec / 's2.mcap'})" in err
    assert f"did you mean {TOPICS['wrist']}?" in err
