"""Each check on streams and episodes with one known defect: exactly the expected findings.

Raw streams are built directly (RawStream is the readers' contract); aligned episodes too.
The clean versions of both must produce nothing at all.
"""
from __future__ import annotations

import numpy as np
import pytest

from support.validate_episodes import (FPS, camera, clean_episode, keyed, reintegrate,
                                  set_gripper_state, vector)
from wp_data.core.errors import UserError
from wp_data.core.profile import Profile
from wp_data.validate import Config, check_episode
from wp_data.validate.camera_sync import check_streams, check_timestamps
from wp_data.validate.evidence import Evidence


def where(f) -> tuple:
    return (f.check, f.stream, f.frame_start, f.frame_end, f.t_start_s, f.t_end_s)


def raw(mutate=None, cfg=None):
    a, b, j = camera("a", seed=1), camera("b", offset_ms=2, seed=2), vector("joints")
    if mutate:
        a, b, j = mutate(a, b, j)
    return check_streams([a, b, j], cfg or Config(), Evidence())


def test_clean_streams_have_no_findings():
    assert raw() == []


def _shift(s, ms):
    s.timestamps = s.timestamps + int(ms * 1e6)
    s.log_times = s.timestamps + 2_000_000
    return s


def test_camera_skew_reports_median_p95_max_and_range():
    found = raw(lambda a, b, j: (a, _shift(b, 20), j))   # b now 22 ms after a
    assert [where(f) for f in found] == [("CAMERA_SKEW", "a", 1, 59, 0.05, 2.95)]
    f = found[0]
    assert f.value == pytest.approx(22.0) and f.threshold == 20.0
    assert "median 22.0 ms, p95 22.0 ms, max 22.0 ms" in f.message


def test_clock_offset_header_vs_log():
    def lag(a, b, j):
        a.log_times = a.timestamps + 35_000_000         # driver stamps 35 ms before receipt
        return a, b, j
    found = raw(lag)
    assert [(f.check, f.stream, f.value) for f in found] == [("CLOCK_OFFSET", "a", -35.0)]


def test_clock_offset_camera_vs_state():
    def rel(a, b, j):
        a.log_times = a.timestamps + 15_000_000         # each delay alone is under 20 ms
        j.log_times = j.timestamps - 10_000_000
        return a, b, j
    found = raw(rel)
    assert [(f.check, f.stream, f.value) for f in found] == [("CLOCK_OFFSET", "a", -25.0)]
    assert "relative to joints" in found[0].message


def test_frame_drop_names_the_gap():
    def drop(a, b, j):
        keep = np.r_[0:20, 23:60]
        a.timestamps, a.log_times = a.timestamps[keep], a.log_times[keep]
        a.values = [a.values[i] for i in keep]
        return a, b, j
    found = raw(drop)
    assert [where(f) for f in found] == [("FRAME_DROP", "a", 19, 20, 0.95, 1.15)]
    assert found[0].value == pytest.approx(200.0) and found[0].threshold == pytest.approx(75.0)


def test_repeated_stamp_is_a_duplicate():
    def dup(a, b, j):
        b.timestamps = np.insert(b.timestamps, 31, b.timestamps[30])
        b.log_times = np.insert(b.log_times, 31, b.log_times[30])
        b.values.insert(31, np.full_like(b.values[0], 7))
        return a, b, j
    assert [where(f) for f in raw(dup)] == [("FRAME_DUPLICATE", "b", 30, 31, 1.502, 1.502)]


def test_identical_consecutive_images_are_a_duplicate():
    def same(a, b, j):
        a.values[40] = a.values[39].copy()
        return a, b, j
    assert [where(f) for f in raw(same)] == [("FRAME_DUPLICATE", "a", 39, 40, 1.95, 2.0)]


def test_stamp_going_back_is_non_monotonic():
    def back(a, b, j):
        b.timestamps[45] = b.timestamps[44] - 10_000_000
        return a, b, j
    found = raw(back)
    # the late-corrected stamp also leaves a 110 ms gap to the next message
    assert [where(f) for f in found] == [("TIMESTAMP_NON_MONOTONIC", "b", 45, 45, 2.192, 2.192),
                                         ("FRAME_DROP", "b", 45, 46, 2.192, 2.302)]
    assert found[0].value == pytest.approx(-10.0)


def test_fps_mismatch_against_declared_rate():
    a, b, j = camera("a", seed=1), camera("b", n=45, hz=15.0, seed=2), vector("joints")
    found = check_streams([a, b, j], Config({"FPS_MISMATCH": {"fps": 20.0}}), Evidence())
    fps = [(f.check, f.stream, f.value, f.threshold) for f in found if f.check == "FPS_MISMATCH"]
    assert fps == [("FPS_MISMATCH", "b", 15.0, 20.0)]
    # a 15 Hz camera beside a 20 Hz one is also out of sync: check that independently
    # (each slower frame vs its nearest faster one: 15-vs-20 Hz pairing is within tolerance)
    assert keyed(found) == {("FPS_MISMATCH", None)}
    # nothing declared: each camera against its own nominal rate; a 20 Hz grid flags only b
    alone = check_streams([a, b, j], Config(fps=20.0), Evidence())
    assert [(f.stream, f.value) for f in alone if f.check == "FPS_MISMATCH"] == [("b", 15.0)]
    assert "dataset fps" in next(f for f in alone if f.check == "FPS_MISMATCH").message
    # a 30 Hz grid holds each 15 Hz frame twice: a mixed-rate rig's slower camera, no defect
    assert not [f for f in check_streams([a, b, j], Config(fps=30.0), Evidence())
                if f.check == "FPS_MISMATCH" and f.stream == "b"]
    only_grid = check_streams([b, j], Config(fps=20.0), Evidence())
    assert [(f.stream, f.threshold) for f in only_grid] == [("b", 20.0)]


def test_frozen_camera():
    def freeze(a, b, j):
        for i in range(11, 26):
            a.values[i] = a.values[10]
        return a, b, j
    found = raw(freeze)
    assert [where(f) for f in found] == [("FROZEN_CAMERA", "a", 10, 25, 0.5, 1.25)]
    assert found[0].value == pytest.approx(0.75)


def test_dataset_timestamp_column_checks():
    ts = np.arange(40) / FPS
    assert check_timestamps(ts, FPS, Config(), "3") == []
    bad = ts.copy()
    bad[10:] += 0.1                       # two frames' worth missing after frame 9
    bad[30] = bad[29] - 0.01
    found = check_timestamps(bad, FPS, Config(), "3")
    assert [where(f) for f in found] == [
        ("TIMESTAMP_NON_MONOTONIC", "timestamp", 30, 30, 1.54, 1.54),
        ("FRAME_DROP", "timestamp", 9, 10, 0.45, 0.6),
        ("FRAME_DROP", "timestamp", 30, 31, 1.54, 1.65),
        ("TIMESTAMP_FPS_MISMATCH", "timestamp", 10, 10, 0.6, 0.6)]   # 2 frames off frame_index / fps
    one_frame = ts.copy()
    one_frame[10:] += 0.9 / FPS                                        # within a frame: only the drop
    assert "TIMESTAMP_FPS_MISMATCH" not in {f.check for f in check_timestamps(one_frame, FPS, Config(), "3")}
    slow = check_timestamps(np.arange(40) / 10.0, FPS, Config(), "3")   # info.json fps lies
    assert [(f.check, f.value) for f in slow] == [("TIMESTAMP_FPS_MISMATCH", 0.1), ("FPS_MISMATCH", 10.0)]


# ---- aligned episodes -------------------------------------------------------------------

def run(ep, cfg=None, label="7"):
    return check_episode(ep, label, cfg or Config(), Evidence())


def test_clean_episode_has_no_findings():
    for seed in range(3):
        assert run(clean_episode(seed)) == []


def test_sample_age():
    ep = clean_episode(0)
    age = np.full(ep.length, 10.0)
    age[12:15] = 80.0
    ep.provenance["sample_age_ms"] = {"wrist": age}
    assert [where(f) for f in run(ep)] == [("SAMPLE_AGE", "wrist", 12, 14, 0.6, 0.7)]
    cfg = Config(sample_age_ms=100.0)          # the profile's align tolerance
    assert run(ep, cfg) == []


def _grip(ep, closedness):
    set_gripper_state(ep, closedness)
    return ep


T = np.arange(60)


@pytest.mark.parametrize("name, edit, expected", [
    ("inverted command", lambda ep: ep.features["action"].__setitem__(
        (slice(None), 6), -ep.features["action"][:, 6]),
     [("GRIPPER_POLARITY", "observation.state", 0, 59)]),
    ("chatter", "chatter", [("GRIPPER_CHATTER", "action", 30, 46)]),
    ("lag", lambda ep: _grip(ep, np.clip((T - 40) / 3.0, 0, 1)),
     [("GRIPPER_LAG", "observation.state", 30, 41)]),
    ("inert", lambda ep: _grip(ep, np.zeros(60)), [("GRIPPER_INERT", "observation.state", 0, 59)]),
    ("out of range", lambda ep: ep.features["observation.state"].__setitem__((slice(5, 9), 6), 0.06),
     [("GRIPPER_RANGE", "observation.state", 5, 8)]),
    ("unit where signed", lambda ep: ep.features["action"].__setitem__(
        (slice(None), 6), (ep.features["action"][:, 6] + 1) / 2),
     [("GRIPPER_NOT_NORMALIZED", "action", 0, 59)]),
])
def test_gripper_checks(name, edit, expected):
    ep = clean_episode(0)
    if edit == "chatter":
        k = ((T >= 30) & ((T >= 46) | (((T - 30) // 2) % 2 == 0))).astype(float)
        ep.features["action"][:, 6] = 2 * k - 1
        _grip(ep, np.r_[0.0, k[:-1]])           # the fingers follow one frame later
    else:
        edit(ep)
    found = run(ep)
    assert [(f.check, f.stream, f.frame_start, f.frame_end) for f in found] == expected, name


def test_gripper_values_and_profile_range():
    ep = _grip(clean_episode(0), np.clip((T - 40) / 3.0, 0, 1))
    (lag,) = run(ep)
    assert lag.value == pytest.approx(550.0) and lag.threshold == 300.0
    chatter = clean_episode(0)
    k = ((T >= 30) & ((T >= 46) | (((T - 30) // 2) % 2 == 0))).astype(float)
    chatter.features["action"][:, 6] = 2 * k - 1
    _grip(chatter, np.r_[0.0, k[:-1]])
    assert [f.value for f in run(chatter)] == [9.0]
    # a profile with a gripper: the aligner appends it to the state (last dim), normalised to
    # 0 open .. 1 closed; a raw finger qpos (-0.04 -> 0) then moves 4% of that range, i.e.
    # looks inert, and a 1.5 "unit" state is out of range
    unit = Config.from_profile(Profile.model_validate({"gripper": {"topic": "/g", "normalize": "unit"}}))
    assert keyed(run(clean_episode(0), unit)) == {("GRIPPER_INERT", "7")}
    ep = clean_episode(0)
    ep.features["observation.state"][:, 7] = np.clip((T - 30) / 3.0, 0, 1)
    ep.features["observation.state"][50:, 7] = 1.5
    assert [(f.check, f.frame_start, f.frame_end) for f in run(ep, unit)] == [
        ("GRIPPER_RANGE", 50, 59)]


def test_chunk_and_action_checks():
    short = clean_episode(0, T=8)
    assert keyed(run(short)) == {("CHUNK_SHORT_EPISODE", "7"), ("SHORT_EPISODE", "7")}
    assert keyed(run(short, Config(horizon=4))) == {("SHORT_EPISODE", "7")}

    ep = clean_episode(0)
    ep.features["action"] = ep.features["action"][:, [0, 1, 2, 3, 4, 6]]
    assert [(f.check, f.value, f.threshold) for f in run(ep)] == [("ACTION_DIM_MISMATCH", 6.0, 7.0)]

    ep = clean_episode(0)
    ep.features["action"][5:7, 3] = np.nan
    ep.features["observation.state"][10, 0] = np.inf
    assert [where(f)[:4] for f in run(ep)] == [("ACTION_NAN", "action", 5, 6),
                                               ("ACTION_NAN", "observation.state", 10, 10)]

    ep = clean_episode(0)
    ep.features["action"][40:43, 0] = 1.5
    reintegrate(ep)
    assert [(f.check, f.frame_start, f.frame_end, f.value) for f in run(ep)] == [
        ("ACTION_RANGE", 40, 42, 1.5)]

    ep = clean_episode(0)
    ep.features["action"][25, 3] = 2 * np.pi - 0.2      # an un-wrapped angle difference
    reintegrate(ep)
    assert sorted((f.check, f.frame_start, f.frame_end) for f in run(ep)) == [
        ("ACTION_RANGE", 25, 25), ("ROTATION_WRAP", 25, 25)]


def test_action_state_divergence_and_convention():
    ep = clean_episode(0)
    rng = np.random.default_rng(5)
    s = ep.features["observation.state"]
    s[:, :3] = s[0, :3] + np.cumsum(rng.normal(0, 0.005, (60, 3)), axis=0)   # ignores the actions
    found = run(ep)
    assert [(f.check, f.frame_start, f.frame_end) for f in found] == [
        ("ACTION_STATE_DIVERGENCE", 0, 59)]
    assert found[0].value < 0.3

    ep = clean_episode(0)
    s, a = ep.features["observation.state"], ep.features["action"]
    a[:-1, :3] = s[1:, :3]                                 # absolute targets, labelled delta
    a[-1, :3] = s[-1, :3]
    found = run(ep)
    assert {f.check for f in found} == {"ACTION_DELTA_ABSOLUTE", "ACTION_STATE_DIVERGENCE"}
    assert next(f for f in found if f.check == "ACTION_DELTA_ABSOLUTE").value < 0.5
    # and the reverse: clean delta actions where the profile says absolute
    absolute = Config(action_convention="absolute")
    assert "ACTION_DELTA_ABSOLUTE" in {f.check for f in run(clean_episode(0), absolute)}


def test_episode_label_checks():
    ep = clean_episode(0)
    ep.features["action"][0:15, :6] = 0.0
    reintegrate(ep)
    found = run(ep)
    assert [(f.check, f.frame_start, f.frame_end, f.value) for f in found] == [
        ("NOOP_STEPS", 0, 14, 0.25)]

    ep = clean_episode(0)
    ep.features["action"][35:, :6] = 0.0
    reintegrate(ep)
    assert sorted((f.check, f.frame_start, f.frame_end) for f in run(ep)) == [
        ("IDLE_HEAD_TAIL", 35, 59), ("NOOP_STEPS", 35, 59)]

    assert keyed(run(clean_episode(0, task=" "))) == {("MISSING_TASK", "7")}
    assert keyed(run(clean_episode(0, T=15))) == {("SHORT_EPISODE", "7")}


def test_image_checks():
    ep = clean_episode(0)
    ag, wr = ep.features["observation.images.agentview"], ep.features["observation.images.wrist"]
    ag[10:15] = 0
    ag[20:22] = 128
    wr[50:53] = 255
    found = run(ep)
    assert [where(f)[:4] for f in found] == [
        ("DEGENERATE_IMAGE", "observation.images.agentview", 10, 14),
        ("DEGENERATE_IMAGE", "observation.images.agentview", 20, 21),
        ("DEGENERATE_IMAGE", "observation.images.wrist", 50, 52)]
    assert [m.split()[1] for m in (f.message for f in found)] == ["black", "constant", "saturated"]

    ep = clean_episode(0)
    ep.features["observation.images.wrist"][21:40] = ep.features["observation.images.wrist"][20]
    assert [where(f) for f in run(ep)] == [
        ("FROZEN_CAMERA", "observation.images.wrist", 20, 39, 1.0, 1.95)]
    ep = clean_episode(0, close_at=50)
    ep.features["observation.images.wrist"][21:40] = ep.features["observation.images.wrist"][20]
    ep.features["action"][18:42, :6] = 0.0       # the robot stands still: same images are fine
    reintegrate(ep)
    assert "FROZEN_CAMERA" not in {f.check for f in run(ep)}


def test_profile_thresholds_override_defaults():
    ep = clean_episode(0)
    ep.features["action"][40:43, 0] = 1.5
    reintegrate(ep)
    relaxed = Config({"ACTION_RANGE": {"high": 2.0}})
    assert run(ep, relaxed) == []
    strict = Config({"ACTION_RANGE": {"severity": "error"}})
    assert [f.severity for f in run(ep, strict)] == ["error"]
    off = Config({"ACTION_RANGE": {"enabled": False}})
    assert run(ep, off) == []
    with pytest.raises(UserError, match="unknown check ID"):
        Config({"NOT_A_CHECK": {}})
    with pytest.raises(UserError, match="unknown setting"):
        Config({"ACTION_RANGE": {"hihg": 2.0}})
    with pytest.raises(UserError, match="severity"):
        Config({"ACTION_RANGE": {"severity": "fatal"}})


def test_chunk_padding_share_over_the_dataset():
    from wp_data.validate.episodes import DatasetChecks

    def share(horizon):
        dc = DatasetChecks(Config(horizon=horizon))
        for s in range(3):
            dc.add(clean_episode(s, T=30), str(s))
        return [(f.check, f.episode, f.value, f.threshold) for f in dc.finish()]

    assert share(10) == [("CHUNK_PADDING", None, 0.3, 0.2)]     # 9 of every 30 chunks padded
    assert share(4) == []                                         # 3 of 30


def test_score():
    from wp_data.validate.findings import Finding
    from wp_data.validate.report import EPISODE_WEIGHT, WIDE_WEIGHT, score
    err = Finding("ACTION_NAN", "error", "x", episode="0")
    warn = Finding("NOOP_STEPS", "warning", "x", episode="1")
    wide = [Finding("FRAME_DROP", "warning", "x") for _ in range(30)]
    assert score([], 4) == 100.0
    assert score([err, warn], 4) == 100 - EPISODE_WEIGHT["error"] / 4 - EPISODE_WEIGHT["warning"] / 4
    assert score([err, Finding("GRIPPER_LAG", "warning", "x", episode="0")], 4) == 100 - EPISODE_WEIGHT["error"] / 4
    assert score(wide, 4) == 100 - WIDE_WEIGHT["warning"]       # one check's many gaps cost once
    assert score([err] * 8, 1) == 100 - EPISODE_WEIGHT["error"]   # an episode costs once, at its worst
