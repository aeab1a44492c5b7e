"""Validate real recordings (MCAP / ROS bags written by the real writers) end to end.

The expected findings come from the recording factory's truth (the stamps it wrote),
computed here independently of the checks: its cameras drop frames, carry a constant
driver lag (33 ms front, 21 ms wrist) and are not hardware-synced.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from support.recording_factory import TOPICS, write_teleop_recording
from support.validate_episodes import keyed
from wp_data.cli import main
from wp_data.core.profile import load_profile
from wp_data.validate import validate

PROFILE = "pipelines/teleop_ros2_panda.yaml"


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "teleop.mcap"
    truth = write_teleop_recording(path, "mcap", seconds=3.0, episodes=2, size=(24, 32),
                                   texture=True, defects={"drop_frames": 0.05}, seed=3)
    return path, truth


def expected_raw(truth) -> set[tuple]:
    topics = truth["topics"]
    t0 = min(int(t["header_ns"][0]) for t in topics.values())
    out = set()
    for key in ("front", "wrist"):
        h = topics[TOPICS[key]]["header_ns"]
        dt = np.diff(h)
        for i in np.flatnonzero(dt > 1.5 * np.median(dt)):
            out.add(("FRAME_DROP", TOPICS[key], round((int(h[i]) - t0) / 1e9, 6)))
        out.add(("CLOCK_OFFSET", TOPICS[key], None))         # 33 / 21 ms driver lag > 20 ms
    a, b = (topics[TOPICS[k]]["header_ns"] for k in ("front", "wrist"))
    skew = [np.abs(b - t).min() / 1e6 for t in a if b[0] <= t <= b[-1]]
    if np.percentile(skew, 95) > 20:
        out.add(("CAMERA_SKEW", TOPICS["front"], None))
    return out


def test_raw_recording_without_profile(recording):
    path, truth = recording
    r = validate(path, progress=False).report
    got = {(f.check, f.stream, f.t_start_s if f.check == "FRAME_DROP" else None)
           for f in r.findings if f.severity != "info"}
    want = expected_raw(truth)
    assert sum(1 for w in want if w[0] == "FRAME_DROP") >= 2     # the defect really is there
    assert got == want
    lag = {f.stream: f.value for f in r.findings if f.check == "CLOCK_OFFSET"}
    for key, ms in (("front", 33.0), ("wrist", 21.0)):
        t = truth["topics"][TOPICS[key]]
        assert lag[TOPICS[key]] == pytest.approx(np.median(t["header_ns"] - t["log_ns"]) / 1e6, abs=0.01)
        assert -ms - 2 < lag[TOPICS[key]] < -ms
    assert r.kind == "recording" and r.episodes == 0
    assert any("need a profile" in n for n in r.notes)


def test_recording_with_profile_runs_aligned_checks(recording, tmp_path):
    path, truth = recording
    spec = yaml.safe_load(open(PROFILE))
    # this rig's state is joint space and its action a Cartesian twist: the action/state
    # comparisons do not apply, which the profile says
    spec["validate"] = {"ACTION_STATE_DIVERGENCE": {"enabled": False},
                        "ACTION_DELTA_ABSOLUTE": {"enabled": False}}
    prof = tmp_path / "p.yaml"
    prof.write_text(yaml.safe_dump(spec))
    r = validate(path, load_profile(prof), progress=False).report
    assert r.episodes == 2 and r.frames > 100
    aligned = {k for k in keyed(r) if k[0] not in {"FRAME_DROP", "CLOCK_OFFSET", "CAMERA_SKEW"}}
    # the rig's twist has a dead axis (wy is always 0): a real normalisation hazard
    assert aligned == {("CONSTANT_DIM", None)}
    assert next(f for f in r.findings if f.check == "CONSTANT_DIM").stream == "action[4]"
    ran = {c.id for c in r.checks if c.status != "skipped"}
    assert {"GRIPPER_POLARITY", "GRIPPER_LAG", "SAMPLE_AGE", "DEGENERATE_IMAGE"} <= ran
    # a stricter sample-age tolerance flags frames aligned to stale camera samples
    spec["validate"]["SAMPLE_AGE"] = {"tolerance_ms": 5.0}
    prof.write_text(yaml.safe_dump(spec))
    strict = validate(path, load_profile(prof), progress=False).report
    ages = [f for f in strict.findings if f.check == "SAMPLE_AGE"]
    assert ages and all(f.value > 5.0 and f.episode in {"0", "1"} for f in ages)


def test_backwards_stamps_are_a_finding_and_junk_exits_2(tmp_path, capsys):
    bad = tmp_path / "broken.mcap"
    truth = write_teleop_recording(bad, "mcap", seconds=1.0, defects={"non_monotonic": "front"})
    assert main(["validate", str(bad), "--no-progress", "--json", str(tmp_path / "r.json")]) == 1
    found = [f for f in json.loads((tmp_path / "r.json").read_text())["findings"]
             if f["check"] == "TIMESTAMP_NON_MONOTONIC"]
    h = truth["topics"][TOPICS["front"]]["header_ns"]
    k = len(h) // 2 + 1                                   # the factory swapped messages k-1 and k
    assert [(f["stream"], f["frame_start"]) for f in found] == [(TOPICS["front"], k)], found
    assert f"{h[k] / 1e9:.6f}s after {h[k - 1] / 1e9:.6f}s" in found[0]["message"], found
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    assert main(["validate", str(junk), "--no-progress"]) == 2


def test_a_folder_of_recordings_is_one_report_labelled_by_file(recording, tmp_path):
    """A lab validates a whole batch: findings name the file they came from."""
    path, truth = recording
    batch = tmp_path / "batch"
    batch.mkdir()
    (batch / "a.mcap").write_bytes(path.read_bytes())
    write_teleop_recording(batch / "b.mcap", "mcap", seconds=2.0, episodes=2, size=(24, 32), seed=4)
    (batch / "c.mcap").write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])   # cut short
    r = validate(batch, load_profile(PROFILE), progress=False).report
    single = validate(path, load_profile(PROFILE), progress=False).report
    drops = {(f.episode, f.stream, f.t_start_s) for f in r.findings if f.check == "FRAME_DROP"}
    assert {(e, s, t) for e, s, t in drops if e == "a.mcap"} == {
        ("a.mcap", f.stream, f.t_start_s) for f in single.findings if f.check == "FRAME_DROP"}
    assert r.episodes == 2 * single.episodes and r.target == str(batch)
    # the cut file is read up to the cut (issue 16 item 5): the cut is a finding, and its
    # episode, not whole, cannot be read
    bad = [f for f in r.findings if f.episode == "c.mcap"]
    assert [f.check for f in bad if f.check == "RECORDING_TRUNCATED"] == ["RECORDING_TRUNCATED"]
    assert any(f.check == "DECODE_ERROR" and "c.mcap" in f.message and "not a complete MCAP" in f.message
               for f in bad), [(f.check, f.message) for f in bad]
