"""Alignment: the aligned values equal what the chosen policy implies.

Each test writes a recording with the real writers (tests/support/recording_factory.py), aligns
it, and recomputes the expected frame of every stream from the factory's truth by brute
force (all |t_sample - t_frame| at once), independently of wp_data.sources.align.
"""
from __future__ import annotations

import numpy as np
import pytest
from support.recording_factory import GRIP_CLOSED, GRIP_OPEN, TOPICS, frame_id_of, write_teleop_recording

from wp_data.core.episode import SourceError
from wp_data.core.profile import Profile
from wp_data.sources import recording

FPS = 20


def profile(**over) -> Profile:
    clock = over.pop("clock", "header")
    spec = {
        "fps": FPS,
        "cameras": [{"name": "front", "topic": TOPICS["front"], "clock": clock},
                    {"name": "wrist", "topic": TOPICS["wrist"], "clock": clock}],
        "state": [{"topic": TOPICS["joints"], "field": "position", "clock": clock}],
        "gripper": {"topic": TOPICS["gripper"], "field": "position", "open": GRIP_OPEN, "closed": GRIP_CLOSED,
                    "normalize": "unit", "clock": clock},
        "action": {"from": "command", "topic": TOPICS["twist"], "type": "twist",
                   "gripper_topic": TOPICS["gripper_cmd"], "clock": clock},
        "align": {"policy": "nearest", "tolerance_ms": 50,
                  "overrides": {"action.gripper": {"policy": "hold", "tolerance_ms": 150}}},
        "task": {"topic": TOPICS["task"]},
    }
    spec.update(over)
    return Profile.model_validate(spec)


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    path = tmp_path_factory.mktemp("align") / "teleop.mcap"
    return write_teleop_recording(path, "mcap", seconds=3.0, seed=1, defects={"drop_frames": 0.05})


def times(truth, key, clock):
    return truth["topics"][TOPICS[key]]["header_ns" if clock == "header" else "log_ns"]


def expected_grid(truth, keys, clock, window=(None, None)):
    """The window where every stream has samples, on each stream's clock (Float64 has no header)."""
    lo, hi = window
    firsts, lasts = [], []
    for k in keys:
        t = times(truth, k, "log" if k == "gripper_cmd" else clock)
        t = t[(t >= (lo if lo is not None else t[0])) & (t <= (hi if hi is not None else t[-1]))]
        firsts.append(t[0])
        lasts.append(t[-1])
    t0, t1 = max(firsts), min(lasts)
    n = int((t1 - t0) * FPS // 10**9) + 1
    return t0 + np.round(np.arange(n) * (1e9 / FPS)).astype(np.int64)


def nearest(ts, grid):
    return np.abs(ts[None, :].astype(np.float64) - grid[:, None]).argmin(axis=1)


def latest(ts, grid):
    before = ts[None, :] <= grid[:, None]
    return before.shape[1] - 1 - before[:, ::-1].argmax(axis=1)


KEYS = ["front", "wrist", "joints", "gripper", "twist", "gripper_cmd"]


def test_nearest_on_header_clock_matches_truth(rec):
    ep = recording.read_episode(rec["path"], "0", profile())
    grid = expected_grid(rec, KEYS, "header")
    t_cmd = times(rec, "gripper_cmd", "log")
    assert ep.length == len(grid) and ep.fps == FPS
    np.testing.assert_array_equal(ep.provenance["frame_times_ns"], grid)
    tr = rec["topics"]
    for cam in ("front", "wrist"):
        idx = nearest(times(rec, cam, "header"), grid)
        ids = [frame_id_of(f) for f in ep.features[f"observation.images.{cam}"]]
        assert ids == list(tr[TOPICS[cam]]["frame_ids"][idx]), cam
        np.testing.assert_allclose(ep.provenance["sample_age_ms"][cam],
                                   (grid - times(rec, cam, "header")[idx]) / 1e6)
    joints = tr[TOPICS["joints"]]["values"][nearest(times(rec, "joints", "header"), grid)]
    np.testing.assert_allclose(ep.features["observation.state"][:, :7], joints, rtol=0, atol=1e-6)
    finger = tr[TOPICS["gripper"]]["values"][nearest(times(rec, "gripper", "header"), grid), 0]
    unit = np.clip((finger - GRIP_OPEN) / (GRIP_CLOSED - GRIP_OPEN), 0, 1)
    np.testing.assert_allclose(ep.features["observation.state"][:, 7], unit, atol=1e-6)
    twist = tr[TOPICS["twist"]]["values"][nearest(times(rec, "twist", "header"), grid)]
    np.testing.assert_allclose(ep.features["action"][:, :6], twist, atol=1e-6)
    cmd = tr[TOPICS["gripper_cmd"]]["values"][latest(t_cmd, grid), 0]
    cmd_unit = (cmd - GRIP_OPEN) / (GRIP_CLOSED - GRIP_OPEN)
    np.testing.assert_array_equal(ep.features["action"][:, 6], np.where(cmd_unit > 0.5, 1.0, -1.0))
    assert set(ep.features["action"][:, 6]) == {-1.0, 1.0}     # the gripper does close and open
    assert ep.task == "pick up the red block"
    assert ep.names["observation.state"][:7] == [f"panda_joint{i}" for i in range(1, 8)]


def test_provenance_reports_header_minus_log_delay(rec):
    ep = recording.read_episode(rec["path"], "0", profile())
    for cam, lag_ms in (("front", 33), ("wrist", 21)):
        d = (times(rec, cam, "header") - times(rec, cam, "log")) / 1e6
        got = ep.provenance["header_minus_log_ms"][cam]
        assert got["median"] == pytest.approx(np.median(d))
        assert got["p95"] == pytest.approx(np.percentile(d, 95))
        assert -lag_ms - 4 < got["median"] < -lag_ms   # the constant driver lag shows
    assert ep.provenance["clock"]["front"] == "header"
    assert ep.provenance["clock"]["action.gripper"] == "log"   # no header: falls back to log


def test_hold_on_log_clock_takes_latest_sample(rec):
    p = profile(clock="log", align={"policy": "hold", "tolerance_ms": 120})
    ep = recording.read_episode(rec["path"], "0", p)
    grid = expected_grid(rec, KEYS, "log")
    np.testing.assert_array_equal(ep.provenance["frame_times_ns"], grid)
    tr = rec["topics"]
    for cam in ("front", "wrist"):
        idx = latest(times(rec, cam, "log"), grid)
        assert [frame_id_of(f) for f in ep.features[f"observation.images.{cam}"]] == \
            list(tr[TOPICS[cam]]["frame_ids"][idx])
        assert (ep.provenance["sample_age_ms"][cam] >= 0).all()
    joints = tr[TOPICS["joints"]]["values"][latest(times(rec, "joints", "log"), grid)]
    np.testing.assert_allclose(ep.features["observation.state"][:, :7], joints, atol=1e-6)


def test_drop_removes_frames_without_a_close_sample(rec):
    tol = 8.0
    p = profile(align={"policy": "nearest", "tolerance_ms": 50,
                       "overrides": {"front": {"policy": "drop", "tolerance_ms": tol},
                                     "action.gripper": {"policy": "hold", "tolerance_ms": 150}}})
    ep = recording.read_episode(rec["path"], "0", p)
    full = expected_grid(rec, KEYS, "header")
    t_front = times(rec, "front", "header")
    ok = np.abs(t_front[nearest(t_front, full)] - full) <= tol * 1e6
    assert 0 < ok.sum() < len(full)
    np.testing.assert_array_equal(ep.provenance["frame_times_ns"], full[ok])
    assert ep.provenance["dropped_frames"]["front"] == int((~ok).sum())
    ids = [frame_id_of(f) for f in ep.features["observation.images.front"]]
    assert ids == list(rec["topics"][TOPICS["front"]]["frame_ids"][nearest(t_front, full[ok])])


def test_gap_beyond_tolerance_refuses_the_episode(tmp_path):
    truth = write_teleop_recording(tmp_path / "gappy.mcap", "mcap", seconds=2.0, seed=3,
                                   defects={"drop_frames": 0.4})
    with pytest.raises(SourceError) as e:
        recording.read_episode(truth["path"], "0", profile(align={"policy": "nearest", "tolerance_ms": 20}))
    msg = str(e.value)
    assert "no sample within 20 ms" in msg and "t=" in msg and truth["path"] in msg


def test_actions_from_state_delta_and_next_state(rec):
    base = dict(action=None, align={"policy": "nearest", "tolerance_ms": 50})   # no command: no action.gripper
    for source in ("state_delta", "next_state"):
        p = profile(**base)
        p.action = Profile.model_validate({"action": {"from": source}}).action
        ep = recording.read_episode(rec["path"], "0", p)
        keys = ["front", "wrist", "joints", "gripper"]
        grid = expected_grid(rec, keys, "header")
        tr = rec["topics"]
        joints = tr[TOPICS["joints"]]["values"][nearest(times(rec, "joints", "header"), grid)]
        finger = tr[TOPICS["gripper"]]["values"][nearest(times(rec, "gripper", "header"), grid), 0]
        unit = np.clip((finger - GRIP_OPEN) / (GRIP_CLOSED - GRIP_OPEN), 0, 1)
        assert ep.length == len(grid) - 1     # the last frame has no next state
        body = joints[1:] - joints[:-1] if source == "state_delta" else joints[1:]
        np.testing.assert_allclose(ep.features["action"][:, :7], body, atol=1e-5)
        np.testing.assert_array_equal(ep.features["action"][:, 7], np.where(unit[1:] > 0.5, 1.0, -1.0))
        np.testing.assert_allclose(ep.features["observation.state"][:, :7], joints[:-1], atol=1e-6)


def test_marker_split_aligns_each_span(tmp_path):
    truth = write_teleop_recording(tmp_path / "two.mcap", "mcap", seconds=1.5, episodes=2, seed=4,
                                   task="stack the cubes")
    p = profile(episodes={"split": "marker", "topic": TOPICS["marker"]})
    assert recording.list_episodes(truth["path"], p) == ["0", "1"]
    for i, (start, stop) in enumerate(truth["episodes"]):
        ep = recording.read_episode(truth["path"], str(i), p)
        grid = expected_grid(truth, KEYS, "header", window=(start, stop))
        np.testing.assert_array_equal(ep.provenance["frame_times_ns"], grid)
        front = times(truth, "front", "header")
        inside = np.flatnonzero((front >= start) & (front <= stop))
        idx = inside[nearest(front[inside], grid)]
        assert [frame_id_of(f) for f in ep.features["observation.images.front"]] == \
            list(truth["topics"][TOPICS["front"]]["frame_ids"][idx])
        assert ep.task == "stack the cubes" and ep.source_episode == str(i)


def test_resize_and_flip_are_recorded(rec):
    plain = recording.read_episode(rec["path"], "0", profile())
    cams = [{"name": "front", "topic": TOPICS["front"], "resize": [32, 40]},
            {"name": "wrist", "topic": TOPICS["wrist"], "flip": True}]
    ep = recording.read_episode(rec["path"], "0", profile(cameras=cams))
    assert ep.features["observation.images.front"].shape[1:] == (32, 40, 3)
    np.testing.assert_array_equal(ep.features["observation.images.wrist"],
                                  plain.features["observation.images.wrist"][:, ::-1, ::-1])
    assert ep.provenance["image_orientation"] == {"front": "upright", "wrist": "rotated_180"}
    assert ep.provenance["image_flipped"] == {"front": False, "wrist": True}
    assert [frame_id_of(f) for f in ep.features["observation.images.front"]] == \
        [frame_id_of(f) for f in plain.features["observation.images.front"]]
