"""Causal alignment: a rig with a 15 Hz wrist camera beside a 30 Hz front camera and 200 Hz
joints is ingested with the default profile; no observation comes from the future, the
ingest report says how old each sample was, `nearest` is reported when it looks ahead, and
a declared camera latency moves the chosen frames by that much (checked against the frame
numbers the factory painted into the images)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from support.recording_factory import TOPICS, frame_id_of, write_teleop_recording

from wp_data.ingest.run import ingest
from wp_data.core.profile import Profile
from wp_data.sources import recording

LATENCY_MS = 40.0


def spec(align=None, latency_ms=None) -> dict:
    front = {"name": "front", "topic": TOPICS["front"]}
    if latency_ms is not None:
        front["latency_ms"] = latency_ms
    out = {"cameras": [front, {"name": "wrist", "topic": TOPICS["wrist"]}],
           "state": [{"topic": TOPICS["joints"], "field": "position"}],
           "action": {"from": "command", "topic": TOPICS["twist"], "type": "twist"},
           "task": {"text": "pick up the red block"}}
    if align:
        out["align"] = align
    return out


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    path = tmp_path_factory.mktemp("causal") / "rig.mcap"
    return write_teleop_recording(path, "mcap", seconds=2.0, seed=5, camera_hz={"wrist": 15.0},
                                  defects={"drop_frames": 0.0})


def run_ingest(tmp_path, rig, profile: dict) -> dict:
    (tmp_path / "profile.yaml").write_text(yaml.safe_dump(profile))
    ingest([rig["path"]], tmp_path / "out", tmp_path / "profile.yaml", progress=False, use_videos=False)
    return json.loads((tmp_path / "out" / "ingest_report.json").read_text())


def latest(ts, grid):
    """Index of the last stamp at or before each grid time (brute force)."""
    before = ts[None, :] <= grid[:, None]
    return before.shape[1] - 1 - before[:, ::-1].argmax(axis=1)


def test_default_ingest_never_uses_a_future_sample(tmp_path, rig, capfd):
    report = run_ingest(tmp_path, rig, spec(latency_ms=LATENCY_MS))
    alignment = report["episodes"][0]["alignment"]
    for name in ("front", "wrist", TOPICS["joints"]):
        a = alignment[name]
        assert a["policy"] == "hold" and a["future_frames"] == 0, name
        assert 0 <= a["age_ms"]["min"] <= a["age_ms"]["median"] <= a["age_ms"]["max"], name
    # the 15 Hz wrist camera on the 30 fps grid: every other frame repeats the one before,
    # and a held frame is up to one wrist interval (66.7 ms, plus jitter) old
    wrist = alignment["wrist"]
    frames = report["episodes"][0]["frames_in"]
    assert abs(wrist["repeated_frames"] - frames / 2) <= 3
    assert 33 < wrist["age_ms"]["max"] < 75
    assert alignment["front"]["latency_ms"] == LATENCY_MS and "latency_ms" not in wrist
    assert alignment["action"]["policy"] == "nearest"      # the command is the label, not an input
    assert not any("align:" in w for w in report["warnings"])
    assert "stamped after the frame time" not in capfd.readouterr().err


def test_nearest_looks_ahead_and_ingest_says_so(tmp_path, rig, capfd):
    report = run_ingest(tmp_path, rig, spec(align={"policy": "nearest"}))
    wrist = report["episodes"][0]["alignment"]["wrist"]
    assert wrist["policy"] == "nearest"
    assert wrist["age_ms"]["min"] < -20 and wrist["future_frames"] > 10   # ~every other frame ~33 ms ahead
    [line] = [w for w in report["warnings"] if w.startswith("align: wrist")]
    assert f"in {wrist['future_frames']} frame(s) of 1 episode(s)" in line
    assert f"up to {-wrist['age_ms']['min']:.1f} ms ahead" in line
    assert line in capfd.readouterr().err


def test_latency_moves_the_chosen_frames(rig):
    truth = rig["topics"][TOPICS["front"]]
    plain = recording.read_episode(rig["path"], "0", Profile.model_validate(spec()))
    late = recording.read_episode(rig["path"], "0", Profile.model_validate(spec(latency_ms=LATENCY_MS)))
    for ep, lat in ((plain, 0.0), (late, LATENCY_MS)):
        grid = ep.provenance["frame_times_ns"]
        # the image stamped t shows the scene at t - latency: frame time g takes the last
        # image stamped at or before g + latency
        want = truth["frame_ids"][latest(truth["header_ns"], grid + int(lat * 1e6))]
        assert [frame_id_of(f) for f in ep.features["observation.images.front"]] == list(want)
        assert (ep.provenance["sample_age_ms"]["front"] >= 0).all()
    # on a shared frame time the corrected episode shows a frame ~40 ms (1.2 frames) later
    common, a, b = np.intersect1d(plain.provenance["frame_times_ns"], late.provenance["frame_times_ns"],
                                  return_indices=True)
    ids = lambda ep, i: np.array([frame_id_of(f) for f in ep.features["observation.images.front"][i]])  # noqa: E731
    shift = ids(late, b) - ids(plain, a)
    assert len(common) > 10 and set(shift) <= {1, 2} and 1.0 <= shift.mean() <= 1.5
    assert late.provenance["latency_ms"] == {"front": LATENCY_MS}


def test_validate_reads_the_camera_with_its_latency_off(rig):
    """validate on raw recordings reads the streams as ingest does (CAMERA_LATENCY then
    measures what is left after the correction)."""
    truth = rig["topics"][TOPICS["front"]]
    streams = {s.name: s for s in recording.read_streams(rig["path"], Profile.model_validate(spec(latency_ms=LATENCY_MS)))}
    shift = int(LATENCY_MS * 1e6)
    np.testing.assert_array_equal(streams["front"].timestamps, truth["header_ns"] - shift)
    np.testing.assert_array_equal(streams["front"].log_times, truth["log_ns"] - shift)   # transport delay kept
    np.testing.assert_array_equal(streams["wrist"].timestamps, rig["topics"][TOPICS["wrist"]]["header_ns"])
