"""Motion-quality and cross-episode checks, --baseline, --sample and the report written as
the run goes, on datasets written by the real writers (our LeRobot v3.0 writer over
lerobot; the v2.1 layout with pyarrow + PyAV) and recordings written with mcap.

Each check fires on the defect built for it, at the episode built for it, and on nothing
in clean data.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from support.recording_factory import write_teleop_recording
from support.validate_episodes import clean_episode, reintegrate
from wp_data.cli import main
from wp_data.lerobot.writer import write_dataset
from wp_data.core.profile import load_profile
from wp_data.validate import validate

NEW = {"SMOOTHNESS_LOW", "JOINT_LIMIT_SATURATION", "TRAJECTORY_INCONSISTENT", "ENDPOINT_DISAGREEMENT",
       "NEAR_DUPLICATE_EPISODES", "LOW_DIVERSITY", "DRIFT"}
PANDA = "pipelines/teleop_ros2_panda.yaml"
# the state here is eef xyz + axis-angle (6) + two fingers: smoothness is the arm's
ARM = {"validate": {"SMOOTHNESS_LOW": {"state_dims": "0,1,2,3,4,5", "min_ldlj": -10.0}}}


def motion_only(ep):
    """The episode without its cameras: these checks read state and action, and the
    datasets write in a fraction of the time without video encoding."""
    for key in [k for k in ep.features if k.startswith("observation.images.")]:
        del ep.features[key]
    return ep


def new_findings(report) -> set[tuple]:
    return {(f.check, f.episode) for f in report.findings if f.check in NEW}


def stuttering(seed: int):
    """The state sampled at 10 Hz and held into 20 Hz frames (a slow joint_states topic
    aligned with `hold`): the arm moves every other frame."""
    ep = clean_episode(seed)
    s = ep.features["observation.state"]
    s[:, :6] = s[(np.arange(len(s)) // 2) * 2, :6]
    return ep


def wandering(seed: int):
    """The operator drifts off, smoothly, in the second half and ends 50 cm away."""
    ep = clean_episode(seed)
    s = ep.features["observation.state"]
    u = np.clip((np.arange(len(s)) - 30) / 29, 0, 1)
    s[:, 0] += 0.5 * (10 * u ** 3 - 15 * u ** 4 + 6 * u ** 5)      # a minimum-jerk reach
    return ep


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("quality")
    prof = root / "arm.yaml"
    prof.write_text(yaml.safe_dump(ARM))
    eps = [clean_episode(s) for s in range(12)]
    clean = write_dataset([motion_only(e) for e in eps], root / "clean")
    bad = [clean_episode(s) for s in range(12)]
    bad[1] = stuttering(1)
    bad[2] = clean_episode(0)                      # episode 0 saved twice
    bad[3] = wandering(3)
    defective = write_dataset([motion_only(e) for e in bad], root / "defective")
    # a scripted demo replayed with sensor noise only: five copies of one trajectory
    rng = np.random.default_rng(0)
    same = [clean_episode(0, T=60 + k) for k in range(5)]
    for ep in same:
        ep.features["observation.state"][:, :6] += rng.normal(0, 1e-4, (ep.length, 6)).astype(np.float32)
    replayed = write_dataset([motion_only(e) for e in same], root / "replayed")
    # the controller gain tripled between two collection runs
    gained = [clean_episode(s) for s in range(8)]
    for ep in gained:
        ep.features["action"][:, :6] *= 3.0
        reintegrate(ep)
    return {"root": root, "profile": load_profile(prof), "profile_path": prof, "clean": clean,
            "defective": defective, "replayed": replayed, "gained": write_dataset([motion_only(e) for e in gained], root / "gained")}


def test_clean_dataset_raises_none_of_the_new_checks(data):
    r = validate(data["clean"], data["profile"], progress=False).report
    assert new_findings(r) == set()
    passed = {c.id for c in r.checks if c.status == "pass"}
    assert {"SMOOTHNESS_LOW", "TRAJECTORY_INCONSISTENT", "ENDPOINT_DISAGREEMENT",
            "NEAR_DUPLICATE_EPISODES", "LOW_DIVERSITY"} <= passed
    skipped = {c.id for c in r.checks if c.status == "skipped"}
    assert {"JOINT_LIMIT_SATURATION", "DRIFT"} <= skipped
    assert any("declares no joint limits" in n for n in r.notes) and any("--baseline" in n for n in r.notes)
    assert r.complete and r.sample is None
    assert set(r.stats) == {"observation.state", "action", "episode_length"}
    assert r.stats["episode_length"].mean == [60.0] and r.stats["action"].n == 12 * 60


def test_each_defect_is_found_at_its_episode(data):
    r = validate(data["defective"], data["profile"], progress=False).report
    assert new_findings(r) == {("SMOOTHNESS_LOW", "1"), ("NEAR_DUPLICATE_EPISODES", "2"),
                               ("TRAJECTORY_INCONSISTENT", "3"), ("ENDPOINT_DISAGREEMENT", "3")}
    by = {f.check: f for f in r.findings if f.check in NEW}
    assert "as episode 0" in by["NEAR_DUPLICATE_EPISODES"].message
    assert by["NEAR_DUPLICATE_EPISODES"].value < 1e-3
    assert by["SMOOTHNESS_LOW"].value < -10 and by["SMOOTHNESS_LOW"].frame_end == 59
    assert by["ENDPOINT_DISAGREEMENT"].value > 0.1 and "lift the cube" in by["ENDPOINT_DISAGREEMENT"].message


def test_replayed_demos_are_low_diversity(data):
    r = validate(data["replayed"], progress=False).report
    assert ("LOW_DIVERSITY", None) in new_findings(r)
    low = next(f for f in r.findings if f.check == "LOW_DIVERSITY")
    assert low.value < low.threshold == 0.05


def panda_episode(seed: int, parked: bool = False):
    """Panda joint positions (7) + gripper width around the ready pose; `parked` holds
    joint 4 against its upper stop (-0.0698 rad) for the second half."""
    ep = clean_episode(seed, T=60)
    t = np.arange(60) / 20.0
    q = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]) + 0.3 * np.sin(t[:, None] + np.arange(7))
    if parked:
        q[30:, 3] = -0.08
    state = np.concatenate([q, ep.features["observation.state"][:, 6:7]], axis=1).astype(np.float32)
    ep.features["observation.state"] = state
    return ep


def test_joint_limits_come_from_the_shipped_panda_profile(tmp_path):
    panda = load_profile(PANDA)
    ds = write_dataset([motion_only(panda_episode(0)), motion_only(panda_episode(1, parked=True)),
                        motion_only(panda_episode(2))], tmp_path / "panda")
    spec = {"validate": dict(panda.validate_)}       # the shipped limits, on a dataset
    prof = tmp_path / "limits.yaml"
    prof.write_text(yaml.safe_dump(spec))
    r = validate(ds, load_profile(prof), progress=False).report
    assert {k for k in new_findings(r) if k[0] == "JOINT_LIMIT_SATURATION"} == {("JOINT_LIMIT_SATURATION", "1")}
    f = next(f for f in r.findings if f.check == "JOINT_LIMIT_SATURATION")
    assert f.stream == "observation.state[3]" and f.frame_start == 30 and f.value == 0.5
    assert "[-3.0718, -0.0698]" in f.message and "beyond" not in f.message


def test_a_real_panda_recording_is_inside_the_limits(tmp_path):
    path = tmp_path / "teleop.mcap"
    write_teleop_recording(path, "mcap", seconds=2.0, episodes=2, size=(24, 32))
    r = validate(path, load_profile(PANDA), progress=False).report
    ran = {c.id: c.status for c in r.checks}
    assert ran["JOINT_LIMIT_SATURATION"] == "pass" and r.episodes == 2
    assert not [f for f in r.findings if f.check == "JOINT_LIMIT_SATURATION"]


def test_limits_need_one_value_per_joint(data, tmp_path, capsys):
    prof = tmp_path / "p.yaml"
    prof.write_text(yaml.safe_dump({"validate": {"JOINT_LIMIT_SATURATION": {"lower": "0,0", "upper": "1"}}}))
    assert main(["validate", str(data["clean"]), "--profile", str(prof), "--no-progress"]) == 2
    assert "lower and upper need one value per joint" in capsys.readouterr().err


def test_drift_against_a_baseline_report(data, tmp_path, capsys):
    base = tmp_path / "base.json"
    assert main(["validate", str(data["clean"]), "--json", str(base), "--no-progress"]) == 0
    assert json.loads(base.read_text())["stats"]["action"]["n"] == 720
    same = tmp_path / "same.json"
    assert main(["validate", str(data["clean"]), "--baseline", str(base), "--json", str(same), "--no-progress"]) == 0
    again = json.loads(same.read_text())
    assert again["baseline"] == str(base) and not [f for f in again["findings"] if f["check"] == "DRIFT"]
    assert next(c for c in again["checks"] if c["id"] == "DRIFT")["status"] == "pass"
    moved = tmp_path / "moved.json"
    main(["validate", str(data["gained"]), "--baseline", str(base), "--json", str(moved), "--no-progress"])
    drift = {f["stream"] for f in json.loads(moved.read_text())["findings"] if f["check"] == "DRIFT"}
    assert {"action[0]", "action[1]", "action[2]"} <= drift and "action[6]" not in drift
    assert "DRIFT" in capsys.readouterr().out
    (tmp_path / "old.json").write_text(json.dumps({"format": "wp_data.validate.report/1", "findings": []}))
    assert main(["validate", str(data["clean"]), "--baseline", str(tmp_path / "old.json"), "--no-progress"]) == 2
    assert "no per-feature 'stats'" in capsys.readouterr().err


def test_sample_validates_a_seeded_subset(data, tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["validate", str(data["clean"]), "--sample", "3", "--json", str(out), "--no-progress"]) == 0
    r = json.loads(out.read_text())
    assert r["episodes"] == 3 and r["sample"]["of"] == 12 and r["sample"]["seed"] == 0
    assert len(set(r["sample"]["chosen"])) == 3
    assert "sample of 3/12" in capsys.readouterr().out
    assert next(c for c in r["checks"] if c["id"] == "STATS_MISMATCH")["status"] == "skipped"
    again = validate(data["clean"], progress=False, options=_opts(sample=3)).report
    other = validate(data["clean"], progress=False, options=_opts(sample=3, seed=1)).report
    assert again.sample.chosen == r["sample"]["chosen"] != other.sample.chosen


def _opts(**kw):
    from wp_data.validate.run import RunOptions
    return RunOptions(**kw)


def test_report_is_valid_json_when_the_run_is_killed_halfway(tmp_path):
    """A folder of six teleop recordings (about a second each to validate): once report.json
    shows the first file's two episodes, SIGKILL; what is left is valid JSON that says the
    run did not complete, with the findings so far."""
    recs = tmp_path / "recs"
    recs.mkdir()
    for i in range(6):
        write_teleop_recording(recs / f"r{i}.mcap", "mcap", seconds=1.0, episodes=2, size=(16, 16), seed=i)
    out = tmp_path / "report.json"
    proc = subprocess.Popen([sys.executable, "-m", "wp_data.cli", "validate", str(recs), "--profile", PANDA,
                             "--json", str(out), "--no-progress"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    seen = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if out.exists():
                seen.append(json.loads(out.read_text()))      # valid at every moment: atomic rewrites
                if seen[-1]["episodes"] >= 2:
                    break
            time.sleep(0.02)
        assert proc.poll() is None, "the run ended before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert seen[0]["episodes"] == 0 and seen[0]["complete"] is False   # written before the first file
    report = json.loads(out.read_text())
    assert report["complete"] is False and 2 <= report["episodes"] < 12
    assert {f["episode"] for f in report["findings"] if f["episode"]} <= {
        f"r{i}.mcap#{e}" for i in range(6) for e in range(2)} | {f"r{i}.mcap" for i in range(6)}
    status = {c["id"]: c["status"] for c in report["checks"]}
    assert status["DURATION_OUTLIER"] == "skipped" and status["NEAR_DUPLICATE_EPISODES"] == "skipped"
    assert not list(tmp_path.glob(".report.json.*"))      # no temp file left beside it


def test_a_target_refused_before_any_episode_leaves_no_report(tmp_path, capsys):
    path = tmp_path / "teleop.mcap"
    write_teleop_recording(path, "mcap", seconds=1.0, size=(16, 16))     # one episode, no markers
    out = tmp_path / "report.json"
    assert main(["validate", str(path), "--profile", PANDA, "--json", str(out), "--no-progress"]) == 2
    assert "/episode_event" in capsys.readouterr().err and not out.exists()
