"""Validation on rigs unlike the Panda never is silently wrong (issue "Any rig by construction").

Two users' rigs: an SO-100 arm recorded by LeRobot (joints in degrees, the gripper in 0..100)
and an MCAP rig whose gripper state is a width in metres beside a 0..1 gripper command. Each
test is one failure they met: a check that judged wrongly, or passed what it could not judge.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import yaml

from support.rigs import RIGS, write_rig
from support.validate_episodes import camera
from wp_data.cli import main
from wp_data.core.episode import AlignedEpisode
from wp_data.core.profile import Profile
from wp_data.validate import Config, check_episode
from wp_data.validate.camera_sync import check_streams
from wp_data.validate.evidence import Evidence

# ---- an SO-100 episode as LeRobot stores it: absolute targets in degrees, gripper 0..100 ----

SO100 = ["shoulder_pan.pos", "shoulder_lift.pos", "elbow_flex.pos", "wrist_flex.pos", "wrist_roll.pos",
         "gripper.pos"]
FPS = 30.0
GRIPPER_CHECKS = ("GRIPPER_RANGE", "GRIPPER_POLARITY", "GRIPPER_INERT", "GRIPPER_CHATTER", "GRIPPER_LAG",
                  "GRIPPER_NOT_NORMALIZED")


def so100_episode(inverted: bool = False, roll_deg: float = 150.0, T: int = 150) -> AlignedEpisode:
    """The arm moves, the wrist rolls +-`roll_deg` at 2 rad/s (10 degrees a frame), the gripper
    (100 open, 0 closed) closes at 1.5 s and opens at 3.5 s; the state follows one frame later.
    `inverted`: the gripper's sensor reads the other way round."""
    t = np.arange(T) / FPS
    act = np.zeros((T, 6), np.float32)
    act[:, :4] = 40 * np.sin(0.8 * t[:, None] + np.arange(4))
    act[:, 4] = roll_deg * np.sin(2.0 * t)
    act[:, 5] = np.where((t >= 1.5) & (t < 3.5), 5.0, 80.0)
    state = np.vstack([act[:1], act[:-1]])
    if inverted:
        state[:, 5] = 100 - state[:, 5]
    return AlignedEpisode(fps=FPS, features={"observation.state": state, "action": act}, task="pick the cube",
                          source="lerobot", source_episode="0",
                          names={"action": list(SO100), "observation.state": list(SO100)})


def so100_config(**gripper) -> Config:
    """The SO-100 profile: absolute actions, a unit gripper command, the gripper dims told."""
    dims = dict(action_dim=5, state_dim=5, open=100.0, closed=0.0, **gripper)
    return Config.from_profile(Profile.model_validate({
        "conventions": {"action": "absolute", "gripper_action": "unit"},
        "validate": {check: dict(dims) for check in GRIPPER_CHECKS}}))


def checked(ep: AlignedEpisode, cfg: Config) -> tuple[list, Evidence]:
    evidence = Evidence()
    return check_episode(ep, "0", cfg, evidence), evidence


def gripper_findings(found) -> list[tuple[str, str]]:
    return [(f.check, f.stream) for f in found if f.check.startswith("GRIPPER")]


def test_inverted_0_100_gripper_is_caught_or_not_judged_never_passed():
    # the profile tells the dims and the state's range, not the command's: the 0..100 command
    # cannot be read as a unit command, so the command-vs-state checks say so (they passed)
    found, evidence = checked(so100_episode(inverted=True), so100_config())
    assert "GRIPPER_POLARITY" not in {f.check for f in found}
    for check in ("GRIPPER_POLARITY", "GRIPPER_LAG", "GRIPPER_CHATTER"):
        why = evidence.not_judged[check]["0"]
        assert "5..80, far outside its open-closed range 0..1" in why and "command_open" in why, why
    # with the command's own range (100 open, 0 closed) the inverted gripper is an error ...
    cmd = dict(command_open=100.0, command_closed=0.0)
    found, evidence = checked(so100_episode(inverted=True), so100_config(**cmd))
    assert gripper_findings(found) == [("GRIPPER_POLARITY", "observation.state")]
    assert "inverted gripper convention" in found[[f.check for f in found].index("GRIPPER_POLARITY")].message
    # ... and a right one has no gripper finding, every gripper check judged
    found, evidence = checked(so100_episode(), so100_config(**cmd))
    assert gripper_findings(found) == [] and not evidence.not_judged.get("GRIPPER_POLARITY")
    assert not {c for c in evidence.not_judged if c.startswith("GRIPPER")}


def test_gripper_check_that_cannot_judge_is_listed_not_judged(tmp_path, capsys):
    """An arm6 recording whose gripper command never changes: POLARITY and LAG say why in the
    report and the terminal, status 'not judged', not 'pass'."""
    rig = replace(RIGS["arm6"], cmd_open=0.085, cmd_closed=0.085)     # the command stuck at open
    write_rig(tmp_path / "take.mcap", rig, "mcap", 3.0, size=(24, 32))
    profile = tmp_path / "p.yaml"
    profile.write_text(yaml.safe_dump(arm6_profile()))
    report = tmp_path / "report.json"
    main(["validate", str(tmp_path / "take.mcap"), "--profile", str(profile), "--json", str(report),
          "--no-progress"])
    checks = {c["id"]: c for c in json.loads(report.read_text())["checks"]}
    for check in ("GRIPPER_POLARITY", "GRIPPER_LAG"):
        assert checks[check]["status"] == "not judged", checks[check]
        (why,) = checks[check]["not_judged"].values()
        assert why.startswith("the command never toggles"), why
    assert checks["GRIPPER_RANGE"]["status"] == "pass"
    assert "not judged GRIPPER_POLARITY" in capsys.readouterr().out


# ---- an MCAP rig: gripper width in metres, a 0..1 gripper command ----

def arm6_profile(**action) -> dict:
    return {"cameras": [{"name": "front", "topic": "/cam_front/image_raw/compressed"}],
            "state": [{"topic": "/joint_states"}],
            "gripper": {"topic": "/gripper/state", "field": "data", "clock": "log", "open": 0.085, "closed": 0.0},
            "action": {"from": "command", "topic": "/servo/delta_twist", "type": "twist", "clock": "header",
                       "gripper_topic": "/gripper/command", **action}}


def test_gripper_command_is_scaled_by_its_own_range(tmp_path):
    from wp_data.validate.run import validate
    rig = replace(RIGS["arm6"], cmd_open=0.0, cmd_closed=1.0)
    write_rig(tmp_path / "take.mcap", rig, "mcap", 3.0, size=(24, 32))
    # read with the state's range (0.085 m open), the 0..1 command looks inverted: the profile
    # needs the command's own range, and with it the gripper is right
    wrong = validate(tmp_path / "take.mcap", Profile.model_validate(arm6_profile()), progress=False)
    assert "GRIPPER_POLARITY" in {f.check for f in wrong.report.findings}
    right = validate(tmp_path / "take.mcap", Profile.model_validate(arm6_profile(gripper_open=0, gripper_closed=1)),
                     progress=False)
    checks = {c.id: c.status for c in right.report.checks}
    assert {checks[c] for c in GRIPPER_CHECKS} == {"pass"}, checks
    from wp_data.sources import recording
    ep = recording.read_episode(tmp_path / "take.mcap", "0",
                                Profile.model_validate(arm6_profile(gripper_open=0, gripper_closed=1)))
    grip, state = ep.features["action"][:, -1], ep.features["observation.state"][:, -1]
    assert set(np.unique(grip)) == {-1.0, 1.0}                         # signed: -1 open, +1 closed
    assert state[grip > 0].mean() > 0.5 > state[grip < 0].mean()      # closed where the fingers are


def test_gripper_command_range_is_refused_half_given():
    import pytest
    with pytest.raises(ValueError, match="gripper_open and gripper_closed together"):
        Profile.model_validate(arm6_profile(gripper_open=0))


# ---- ROTATION_WRAP on joints in degrees ----

def wraps(ep: AlignedEpisode, cfg: Config | None = None):
    found, evidence = checked(ep, cfg or so100_config())
    return [f for f in found if f.check == "ROTATION_WRAP"], evidence.not_judged.get("ROTATION_WRAP", {})


def test_rotation_wrap_reads_a_joint_in_degrees_as_degrees():
    found, unjudged = wraps(so100_episode())             # 10 degrees a frame: a motion, not a wrap
    assert found == [] and unjudged == {}
    ep = so100_episode(roll_deg=200.0)                   # the roll crosses +-180 and wraps
    ep.features["action"][:, 4] = np.mod(ep.features["action"][:, 4] + 180, 360) - 180
    found, _ = wraps(ep)
    assert found and all("wrist_roll.pos" in f.message and " deg " in f.message for f in found), found
    assert all(f.threshold == 180.0 and f.value > 300 for f in found)


def test_rotation_wrap_says_not_judged_when_it_cannot_tell_the_unit():
    found, unjudged = wraps(so100_episode(roll_deg=10.0))     # 10: neither radians nor clearly degrees
    assert found == [] and "wrist_roll.pos reaches 10.00" in unjudged["0"]
    ep = so100_episode()
    ep.names = {}
    found, unjudged = wraps(ep)
    assert found == [] and "no names" in unjudged["0"]


# ---- report.html with two cameras at a constant skew (latency_ms applied) ----

def test_html_draws_a_constant_skew(tmp_path):
    from wp_data.validate.html import render
    from wp_data.validate.report import build_report
    from wp_data.validate.run import Validation
    a, b = camera("front", hz=30), camera("side", hz=30, seed=2)
    b.timestamps = a.timestamps + 40_000_000 + np.arange(len(a)) % 3      # 40 ms, to a few ns
    cfg, evidence = Config(), Evidence()
    check_streams([a, b], cfg, evidence)
    report = build_report(target="take.mcap", kind="recording", version=".mcap", fps=30.0, episodes=0,
                          frames=0, findings=[], cfg=cfg, ran=set(), notes=[])
    assert np.ptp(evidence.skew_ms["front - side"]) < 1e-5                 # constant, in float32
    page = render(Validation(report, evidence))                          # was: ValueError: Too many bins
    assert "<h2>Camera sync and timing</h2>" in page and 'src="data:image/png;base64,' in page


# ---- CAMERA_LATENCY against a reference that lags the images ----

def test_camera_latency_refuses_a_reference_that_is_stamped_late(tmp_path):
    """arm6's joint and gripper sensors stamped 110 ms after the motion: the on-time front camera
    seems to lead them. Not judged, nothing suggested (it suggested latency_ms: -112)."""
    from wp_data.sources import recording
    from wp_data.validate.camera_latency import LatencyCheck
    write_rig(tmp_path / "take.mcap", "arm6", "mcap", 16.0)
    prof = Profile.model_validate({**arm6_profile(), "action": None, "cameras": [
        {"name": "wrist", "topic": "/cam_front/image_raw/compressed"}]})
    streams = recording.read_streams(tmp_path / "take.mcap", prof)
    late = [replace(s, timestamps=s.timestamps + 110_000_000) if s.kind == "vector" else s for s in streams]
    for given, lags in ((streams, False), (late, True)):
        evidence = Evidence()
        check = LatencyCheck(Config(), evidence)
        check.add(given)
        assert check.finish() == []
        m = evidence.latency["wrist"]
        assert "suggest" not in m
        # the on-time camera reads about 0 ms, or (a 15 Hz camera on one 8 s take) is not pinned
        # well enough to judge; either way nothing is suggested (checked above)
        unpinned = "does not pin" in m.get("reason", "")
        if lags:   # -112 +- 7 ms: the lag is not pinned to 6 ms, but the reference is plainly late
            assert m["latency_ms"] < -90 and "reference is stamped late" in m["reason"], m
        else:
            assert unpinned or (abs(m["latency_ms"]) < 20 and "reason" not in m), m


# ---- exit codes: 2 when no recording can be read ----

def test_folder_of_unreadable_recordings_exits_2(tmp_path, capsys):
    rec = tmp_path / "rec"
    rec.mkdir()
    for name in ("a.mcap", "b.mcap"):
        (rec / name).write_bytes(b"\x89MCAP0\r\n" + b"not a recording" * 10)
    assert main(["validate", str(rec), "--json", str(tmp_path / "r.json"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "no recording could be read" in err and "a.mcap" in err and "b.mcap" in err
    assert not (tmp_path / "r.json").exists()
    # one readable file beside them: the others are findings (exit 1), not bad input
    write_rig(rec / "take.mcap", "arm6", "mcap", 1.0, size=(24, 32))
    assert main(["validate", str(rec), "--json", str(tmp_path / "r.json"), "--no-progress"]) == 1
    found = json.loads((tmp_path / "r.json").read_text())["findings"]
    assert {f["episode"] for f in found if f["check"] == "DECODE_ERROR"} == {"a.mcap", "b.mcap"}
