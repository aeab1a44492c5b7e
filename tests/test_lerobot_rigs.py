"""LeRobot datasets first-class: Rig A, an SO-100 arm recorded by lerobot itself (v3.0,
6-D state and action named shoulder_pan.pos .. gripper.pos, gripper 0..100, cameras laptop
and phone at 30 fps, robot_type so100_follower).

The user inspects it and gets a starter profile that names the gripper; validate with no
profile judges gripper.pos (not wrist_roll.pos, where LIBERO keeps its finger); a robot
nobody knows, with no gripper-named feature, gets its gripper checks "not judged"; ingest
keeps robot_type and writes the conventions into meta/info.json, which validate reads back
without the profile; the merged stats are the merged dataset's; lerobot loads the result.
"""
from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml
from support.lerobot_rig import SO100_NAMES, so100_episode, write_lerobot_dataset, write_so100

from wp_data.cli import main
from wp_data.ingest.run import ingest
from wp_data.core.profile import load_profile
from wp_data.validate import validate

GRIPPER_CHECKS = ("GRIPPER_RANGE", "GRIPPER_POLARITY", "GRIPPER_INERT", "GRIPPER_CHATTER", "GRIPPER_LAG",
                  "GRIPPER_NOT_NORMALIZED")


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    root = tmp_path_factory.mktemp("rigs")
    truth = write_so100(root / "so100")
    return {"root": root, "ds": root / "so100", "truth": truth}


def _report(target, profile=None):
    return validate(target, load_profile(profile) if profile else None, progress=False).report


def _findings(report) -> list[tuple]:
    return sorted((f.check, f.episode, f.stream, f.message) for f in report.findings)


def _status(report) -> dict[str, str]:
    return {c.id: c.status for c in report.checks}


def _starter(rig, capsys) -> str:
    path = rig["root"] / "so100.yaml"
    if not path.exists():
        assert main(["inspect", str(rig["ds"]), "--write-profile", str(path)]) == 0
    return str(path)


def test_inspect_reads_the_dataset_and_writes_a_starter_profile(rig, capsys):
    assert main(["inspect", str(rig["ds"]), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert (report["kind"], report["version"], report["fps"], report["robot_type"]) == (
        "lerobot", "v3.0", 30.0, "so100_follower")
    assert (report["episodes"], report["frames"]) == (3, rig["truth"]["frames"])
    assert report["cameras"] == ["observation.images.laptop", "observation.images.phone"]
    state = next(f for f in report["features"] if f["key"] == "observation.state")
    assert (state["shape"], state["names"]) == ([6], SO100_NAMES)

    profile_path = _starter(rig, capsys)
    text = open(profile_path).read()
    assert "gripper.pos" in text and "# undecided:" not in text       # the embodiment table knows the SO-100
    profile = load_profile(profile_path)
    assert (profile.format, profile.robot_type, profile.conventions.action) == ("lerobot", "so100_follower", "absolute")
    for check in GRIPPER_CHECKS:
        assert profile.validate_[check]["state_dim"] == rig["truth"]["gripper_index"]
        assert (profile.validate_[check]["open"], profile.validate_[check]["closed"]) == (0.0, 100.0)


def test_inspect_calls_a_folder_a_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["inspect", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert f"folder {tmp_path / 'empty'}: not a LeRobot dataset" in err and "file" not in err.split(":")[0]


def test_validate_without_a_profile_judges_gripper_pos_not_wrist_roll(rig, tmp_path):
    r = _report(rig["ds"])
    assert not [f for f in r.findings if f.check.startswith("GRIPPER")], _findings(r)
    checks = {c.id: c for c in r.checks}
    for check in GRIPPER_CHECKS:
        assert checks[check].status == "pass", (check, checks[check])
        assert checks[check].thresholds["state_dim"] == rig["truth"]["gripper_index"]
    # the same dataset with the gripper command inverted: POLARITY says so, on gripper.pos
    inverted = tmp_path / "inverted"
    shutil.copytree(rig["ds"], inverted)
    for path in (inverted / "data").rglob("*.parquet"):
        t = pq.read_table(path)
        action = np.stack(t.column("action").to_pylist()).astype(np.float32)
        action[:, 5] = 75.0 - action[:, 5]
        i = t.schema.get_field_index("action")
        pq.write_table(t.set_column(i, t.schema.field(i), pa.array(list(action), type=t.schema.field(i).type)), path)
    polarity = [f for f in _report(inverted).findings if f.check == "GRIPPER_POLARITY"]
    assert [f.episode for f in polarity] == ["0", "1", "2"]


def test_an_unknown_robot_without_a_gripper_name_is_not_judged(tmp_path):
    names = [f"joint_{i}" for i in range(6)]
    ep = so100_episode(30, np.random.default_rng(1))
    ep["images"] = {"front": ep["images"]["laptop"]}
    ds = write_lerobot_dataset(tmp_path / "arm", 30, [ep], names, names, "my_arm", ["front"])
    r = _report(ds)
    checks = {c.id: c for c in r.checks}
    for check in GRIPPER_CHECKS:
        assert checks[check].status == "not judged", (check, checks[check].status)
        assert "named like a gripper" in checks[check].not_judged["dataset"]
    assert not [f for f in r.findings if f.check.startswith("GRIPPER")]


def test_ingest_keeps_robot_type_and_conventions_that_validate_reads_back(rig, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    profile = _starter(rig, capsys)
    passed = rig["root"] / "passed"         # one segment per episode: the merge's stats too
    ingest([str(rig["ds"])], passed, progress=False, segment_size=1)
    profiled = rig["root"] / "profiled"
    ingest([str(rig["ds"])], profiled, profile_path=profile, progress=False)
    source = _report(rig["ds"])
    for out, said in ((passed, "wp_data/embodiments/so100_follower.yaml"), (profiled, f"profile {profile}")):
        info = json.loads((out / "meta/info.json").read_text())
        assert info["robot_type"] == "so100_follower"
        block = info["wp_data"]
        assert block["conventions"]["action"] == "absolute" and block["from"] == said
        assert block["gripper"]["state"] == {"feature": "observation.state", "index": 5, "name": "gripper.pos",
                                             "open": 0.0, "closed": 100.0}
        without, with_profile = _report(out), _report(out, profile)
        assert _findings(without) == _findings(with_profile) == _findings(source)
        assert _status(without) == _status(with_profile)
        ds = LeRobotDataset("local/dataset", root=out)          # lerobot loads it, the extra key ignored
        assert (ds.num_episodes, ds.meta.robot_type) == (3, "so100_follower")
        assert ds[0]["observation.state"].shape == (6,)

    stats = json.loads((passed / "meta/stats.json").read_text())
    episode_index = np.concatenate([pq.read_table(p).column("episode_index").to_numpy()
                                    for p in sorted((passed / "data").rglob("*.parquet"))])
    for q in ("q01", "q50", "q99"):
        assert stats["episode_index"][q] == pytest.approx([np.quantile(episode_index, int(q[1:]) / 100)])
    assert stats["episode_index"]["q99"][0] > 1.9 and stats["index"]["q99"][0] > rig["truth"]["frames"] * 0.9


def test_the_starter_profile_is_plain_yaml(rig, capsys):
    data = yaml.safe_load(open(_starter(rig, capsys)).read())
    assert list(data)[:3] == ["format", "robot_type", "conventions"]


@pytest.mark.parametrize("entry", [{"feature": "observation.state", "index": 1, "bogus": 2},
                                   {"feature": "observation.state", "index": "1"},
                                   {"feature": "observation.state", "index": 1, "open": float("nan")}])
def test_a_hand_edited_conventions_block_fails_in_a_line_naming_it(entry):
    from wp_data.core.errors import UserError
    from wp_data.lerobot.conventions import read
    with pytest.raises(UserError, match=r"meta/info.json wp_data.gripper.state"):
        read({"wp_data": {"gripper": {"state": entry}}})
