"""Depth cameras: sensor_msgs/Image 16UC1 (mm) and 32FC1 (m) topics in an MCAP recording,
written with mcap_ros2's Writer as a RealSense-style driver publishes them, ingested into a
LeRobot depth feature (lerobot's DepthEncoderConfig: 12-bit codes, lossless HEVC Main 12)
that lerobot itself loads; the round trip is measured in millimetres."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from support.recording_factory import T0_NS
from wp_data.core.errors import UserError
from wp_data.ingest.run import ingest
from wp_data.core.episode import SourceError
from wp_data.core.profile import load_profile
from wp_data.sources import recording

H, W, HZ, FRAMES = 48, 64, 10, 12
DEPTH_MIN, DEPTH_MAX = 0.2, 10.0            # a 2.39 mm quantisation step: coarser than 16UC1's 1 mm
STEP_MM = (DEPTH_MAX - DEPTH_MIN) * 1000 / 4095


def depth_mm(k: int) -> np.ndarray:
    """A floor sloping away (0.6-2.5 m), a box moving across it at 0.45 m, and holes (0)."""
    rows = np.linspace(600, 2500, H)[:, None] + np.linspace(0, 37, W)[None, :]
    d = np.rint(rows).astype(np.uint16)
    d[10:30, 4 + 3 * k:24 + 3 * k] = 450 + k
    d[H - 4:, :5] = 0                          # no return: the driver writes 0
    return d


def write_depth_recording(path: Path, encoding: str = "16UC1", seconds_offset: float = 0.0) -> list[np.ndarray]:
    """Depth at 10 Hz and joint states at 100 Hz, with mcap_ros2's Writer; returns depth in mm."""
    from mcap_ros2.writer import Writer
    ts = get_typestore(Stores.ROS2_HUMBLE)
    msgdef = {t: ts.generate_msgdef(t, ros_version=2)[0] for t in ("sensor_msgs/msg/Image", "sensor_msgs/msg/JointState")}
    t0 = T0_NS + int(seconds_offset * 1e9)
    truth, msgs = [], []
    for k in range(FRAMES):
        mm = depth_mm(k)
        truth.append(mm)
        if encoding == "16UC1":
            data, step = mm.astype("<u2").tobytes(), W * 2
        else:                                  # metres, NaN where there is no reading
            m = np.where(mm > 0, mm / 1000.0, np.nan).astype("<f4")
            data, step = m.tobytes(), W * 4
        ns = t0 + k * 10**9 // HZ
        msgs.append((ns + 15_000_000, "/camera/depth/image_rect_raw", "sensor_msgs/msg/Image", {
            "header": {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": "camera_depth_optical_frame"},
            "height": H, "width": W, "encoding": encoding, "is_bigendian": 0, "step": step, "data": data}))
    for j in range(-5, FRAMES * 10 + 5):
        ns = t0 + j * 10**7
        msgs.append((ns + 500_000, "/joint_states", "sensor_msgs/msg/JointState", {
            "header": {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": ""},
            "name": ["j1", "j2"], "position": [0.01 * j, -0.02 * j], "velocity": [], "effort": []}))
    with open(path, "wb") as f:
        w = Writer(f)
        schemas = {t: w.register_msgdef(t, d) for t, d in msgdef.items()}
        for log_ns, topic, typ, msg in sorted(msgs, key=lambda x: x[0]):
            w.write_message(topic, schemas[typ], msg, log_time=log_ns, publish_time=log_ns)
        w.finish()
    return truth


PROFILE = f"""
fps: {HZ}
task: {{text: look at the box}}
depth:
  min: {DEPTH_MIN}
  max: {DEPTH_MAX}
  cameras:
    - {{name: depth, topic: /camera/depth/image_rect_raw, clock: header}}
state:
  - {{topic: /joint_states, field: position, clock: header}}
align: {{policy: nearest, tolerance_ms: 20}}
"""


def load_depth(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    ds = LeRobotDataset("local/dataset", root=root, video_backend="pyav")
    return ds, np.stack([ds[i]["observation.images.depth"].numpy() for i in range(len(ds))])


def roundtrip_mm(truth: np.ndarray, got: np.ndarray) -> np.ndarray:
    """|read - recorded| in mm over pixels with a reading."""
    got = got.reshape(truth.shape)
    valid = truth > 0
    return np.abs(got[valid].astype(np.float64) - truth[valid])


def test_16uc1_depth_topic_ingests_to_a_lerobot_depth_feature_within_one_quantisation_step(tmp_path):
    prof = tmp_path / "depth.yaml"
    prof.write_text(PROFILE)
    truths = [write_depth_recording(tmp_path / f"rec{i}.mcap", "16UC1", seconds_offset=100.0 * i) for i in range(2)]
    out = tmp_path / "ds"
    report = ingest([str(tmp_path / "rec0.mcap"), str(tmp_path / "rec1.mcap")], out, prof, segment_size=1,
                    progress=False)      # two segments: the merge carries the depth feature
    assert report["totals"] == {"episodes_written": 2, "episodes_quarantined": 0, "frames_written": 2 * FRAMES}
    info = json.loads((out / "meta" / "info.json").read_text())["features"]["observation.images.depth"]
    assert info["shape"] == [H, W, 1] and info["info"]["is_depth_map"] is True
    vinfo = info["info"]
    assert (vinfo["video.codec"], vinfo["video.pix_fmt"]) == ("hevc", "gray12le")
    assert vinfo["video.extra_options"] == {"x265-params": "lossless=1"}
    assert (vinfo["video.depth_min"], vinfo["video.depth_max"], vinfo["video.use_log"]) == (DEPTH_MIN, DEPTH_MAX, False)
    ds, got = load_depth(out)
    assert len(ds) == 2 * FRAMES and ds.meta.depth_keys == ["observation.images.depth"]
    truth = np.stack(truths[0] + truths[1])
    err = roundtrip_mm(truth, got)
    # measured: mean 0.58 mm, max 1.0 mm (lerobot reads back whole mm) against a 2.39 mm step (12 bits over 0.2-10 m)
    assert err.max() <= STEP_MM, f"round trip max {err.max():.2f} mm > one step {STEP_MM:.2f} mm"
    assert 0.1 < err.mean() < STEP_MM / 2          # quantised, not passed through untouched
    holes = got.reshape(truth.shape)[truth == 0]
    assert np.allclose(holes, DEPTH_MIN * 1000)     # lerobot's codes have no "no reading": holes read as min


def test_32fc1_depth_in_metres_with_nan_holes(tmp_path):
    from wp_data.lerobot.writer import write_dataset
    truth = np.stack(write_depth_recording(tmp_path / "rec.mcap", "32FC1"))
    prof = tmp_path / "depth.yaml"
    prof.write_text(PROFILE)
    ep = recording.read_episode(tmp_path / "rec.mcap", "0", load_profile(prof))
    frames = ep.features["observation.images.depth"]
    assert frames.shape == (FRAMES, H, W, 1) and frames.dtype == np.float32 and np.isfinite(frames).all()
    assert (frames[..., 0][truth == 0] == 0).all()      # NaN (no reading) -> 0, as 16UC1 has it
    np.testing.assert_allclose(frames[..., 0][truth > 0], truth[truth > 0] / 1000.0, rtol=1e-6)
    write_dataset([ep], tmp_path / "ds")
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())["features"]["observation.images.depth"]
    assert info["info"]["depth_unit"] == "m"
    _, got = load_depth(tmp_path / "ds")
    assert roundtrip_mm(truth, got).max() <= STEP_MM


def test_depth_profile_refuses_a_colour_topic_and_a_bad_range(tmp_path):
    from wp_data.core.profile import ProfileError
    path = tmp_path / "rec.mcap"
    write_depth_recording(path, "16UC1")
    prof = tmp_path / "p.yaml"
    prof.write_text(PROFILE.replace("/camera/depth/image_rect_raw", "/joint_states"))
    with pytest.raises(SourceError, match="depth depth: type sensor_msgs/msg/JointState is not sensor_msgs/Image"):
        recording.read_episode(path, "0", load_profile(prof))
    prof.write_text(PROFILE.replace(f"max: {DEPTH_MAX}", "max: 0.1"))
    with pytest.raises(ProfileError, match="must be above min"):
        load_profile(prof)


def test_validate_runs_the_timing_checks_on_a_depth_stream(tmp_path):
    from wp_data.validate import validate
    path = tmp_path / "rec.mcap"
    write_depth_recording(path, "16UC1")
    prof = tmp_path / "p.yaml"
    prof.write_text(PROFILE)
    report = validate(path, load_profile(prof), progress=False).report
    assert report.episodes == 1 and report.frames == FRAMES and report.counts["error"] == 0


def test_a_camera_role_on_a_depth_topic_points_to_the_depth_section(tmp_path):
    path = tmp_path / "rec.mcap"
    write_depth_recording(path, "16UC1")
    prof = tmp_path / "p.yaml"
    prof.write_text(f"""
fps: {HZ}
cameras: [{{name: depth, topic: /camera/depth/image_rect_raw}}]
state: [{{topic: /joint_states, field: position}}]
""")
    with pytest.raises(UserError, match="declare it under depth"):
        recording.read_episode(path, "0", load_profile(prof))
