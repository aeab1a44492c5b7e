"""Units and views come from the data: an SO-100 arm recorded by LeRobot (joints in degrees, a
0..100 gripper, cameras `laptop` and `phone`) goes through shards, `wam train`, precompute and the
shipped tiny recipe with no view, dim or gripper written anywhere."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from support.scheduling import kept_scheduling
from wp_data.cli import main
from wp_data.shards import build_shards, load_manifest
from wp_data.wam.tiny import TinyWam

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "train" / "tiny_cpu.yaml"
SO100 = ["shoulder_pan.pos", "shoulder_lift.pos", "elbow_flex.pos", "wrist_flex.pos", "wrist_roll.pos", "gripper.pos"]
WAM_SMALL = ["--steps", "5", "--batch-size", "8", "--width", "8"]


def write_rig(root: Path, cameras: list[str], gripper: tuple[float, float], episodes: int = 3, T: int = 24,
              size: int = 32) -> Path:
    """A LeRobot v3.0 dataset written by lerobot itself: joints in degrees, the gripper between
    `gripper` (closed, open), each camera a bright square that follows the first joint."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    vec = {"dtype": "float32", "shape": (len(SO100),), "names": SO100}
    features = {**{f"observation.images.{c}": {"dtype": "video", "shape": (size, size, 3),
                                               "names": ["height", "width", "channels"]} for c in cameras},
                "observation.state": vec, "action": vec}
    ds = LeRobotDataset.create("test/so100", fps=20, features=features, root=root, robot_type="so100_follower",
                               use_videos=True)
    rng = np.random.default_rng(0)
    with kept_scheduling():   # lerobot encodes AV1 on this thread (see scheduling.py)
        for e in range(episodes):
            phase = rng.uniform(0, np.pi)
            t = np.arange(T + e)
            joints = 60 * np.sin(phase + t[:, None] * 0.15 + np.arange(5)) + rng.normal(0, 1, (len(t), 5))
            grip = np.where(t < len(t) // 2, gripper[1], gripper[0])[:, None]
            state = np.concatenate([joints, grip], 1).astype(np.float32)
            action = np.concatenate([state[1:], state[-1:]]).astype(np.float32)
            for k in range(len(t)):
                u = int((state[k, 0] + 90) / 180 * (size - 6))
                frame = {}
                for c, cam in enumerate(cameras):
                    img = np.full((size, size, 3), 40 + 60 * c, np.uint8)
                    img[8 + 4 * c:14 + 4 * c, u:u + 6] = 255
                    frame[f"observation.images.{cam}"] = img
                ds.add_frame({**frame, "observation.state": state[k], "action": action[k], "task": "pick the cube"})
            ds.save_episode(parallel_encoding=False)   # no process pool: forked beside a test's threads (Ray) it can hang
        ds.finalize()
    return root


@pytest.fixture(scope="module")
def so100(tmp_path_factory) -> Path:
    return write_rig(tmp_path_factory.mktemp("so100") / "dataset", ["laptop", "phone"], (0.0, 100.0))


@pytest.fixture(scope="module")
def trained(so100) -> tuple[Path, Path]:
    """`wam train` and precompute with no --view: (wam, cache)."""
    wam, cache = so100.parent / "wam", so100.parent / "cache"
    assert main(["wam", "train", str(so100), "--out", str(wam), *WAM_SMALL]) == 0
    assert main(["precompute", str(so100), "--wam", str(wam), "--out", str(cache)]) == 0
    return wam, cache


def _actions(shards: Path) -> np.ndarray:
    return np.concatenate([np.load(p) for p in sorted(shards.glob("shard-*/actions.npy"))])


def _states(shards: Path) -> np.ndarray:
    return np.concatenate([np.load(p) for p in sorted(shards.glob("shard-*/state.npy"))])


def test_shards_scale_a_0_to_100_gripper_into_minus_one_one(so100, tmp_path):
    m = build_shards(so100, tmp_path / "shards", image_size=16, horizon=4)
    actions, state = _actions(tmp_path / "shards"), _states(tmp_path / "shards")
    assert np.abs(actions).max() <= 1 + 1e-5 and np.abs(state).max() <= 1 + 1e-5
    assert actions[..., 5].min() == pytest.approx(-1) and actions[..., 5].max() == pytest.approx(1)
    assert m.normalization.action_skip == [] and m.normalization.unscaled == {}
    assert "gripper.pos spans 0..100, outside [-1, 1]: scaled" in m.normalization.skip_from


def test_a_libero_like_plus_minus_one_gripper_stays_unscaled(tmp_path):
    ds = write_rig(tmp_path / "libero_like", ["laptop"], (-1.0, 1.0), episodes=2, T=12)
    m = build_shards(ds, tmp_path / "shards", image_size=16, horizon=4)
    assert m.normalization.action_skip == [5]
    assert m.normalization.action_offset[5] == 0 and m.normalization.action_scale[5] == 1
    why = m.normalization.unscaled["action[5] gripper.pos"]
    assert "name says gripper" in why and "already lies in [-1, 1]" in why
    assert set(np.unique(_actions(tmp_path / "shards")[..., 5])) == {-1.0, 1.0}


def test_lying_stats_do_not_change_the_shards(so100, tmp_path):
    liar = tmp_path / "liar"
    shutil.copytree(so100, liar)
    stats = json.loads((liar / "meta" / "stats.json").read_text())
    stats["observation.state"]["min"] = [500.0] * 6
    stats["observation.state"]["max"] = [510.0] * 6
    (liar / "meta" / "stats.json").write_text(json.dumps(stats))
    honest = build_shards(so100, tmp_path / "honest", image_size=16, horizon=4)
    lied = build_shards(liar, tmp_path / "lied", image_size=16, horizon=4)
    assert np.array_equal(_states(tmp_path / "honest"), _states(tmp_path / "lied"))
    assert np.abs(_states(tmp_path / "lied")).max() <= 1 + 1e-5
    assert "agrees" in honest.normalization.stats_from
    assert "meta/stats.json differs from the data (observation.state min, observation.state max" in \
        lied.normalization.stats_from and "not used" in lied.normalization.stats_from


def test_wam_train_without_views_takes_the_datasets_cameras_and_precompute_reuses_them(trained):
    wam, cache = trained
    spec = TinyWam.load(wam).spec
    assert spec.views == ["laptop", "phone"]
    assert spec.view_keys == {"laptop": "observation.images.laptop", "phone": "observation.images.phone"}
    m = json.loads((cache / "manifest.json").read_text())
    assert m["wam"]["views"] == ["laptop", "phone"]
    assert m["wam"]["preprocessing"]["views"] == spec.view_keys


def test_a_wam_trained_with_views_is_reused_and_a_swap_is_refused(so100, trained, tmp_path, capsys):
    wam, _ = trained
    swap = ["--view", "laptop=observation.images.phone", "--view", "phone=observation.images.laptop"]
    assert main(["precompute", str(so100), "--wam", str(wam), "--out", str(tmp_path / "c"), *swap]) == 2
    err = capsys.readouterr().err
    assert ("--view [laptop=observation.images.phone, phone=observation.images.laptop] differs from the views "
            "WAM wp_data/tiny-wam was trained with [laptop=observation.images.laptop, "
            "phone=observation.images.phone]") in err
    assert not (tmp_path / "c" / "manifest.json").exists()

    named = tmp_path / "wam_named"    # Cosmos names mapped by hand: precompute needs no --view again
    assert main(["wam", "train", str(so100), "--out", str(named), *WAM_SMALL,
                 "--view", "primary=observation.images.phone", "--view", "wrist=observation.images.laptop"]) == 0
    assert main(["precompute", str(so100), "--wam", str(named), "--out", str(tmp_path / "c2")]) == 0
    views = json.loads((tmp_path / "c2" / "manifest.json").read_text())["wam"]["preprocessing"]["views"]
    assert views == {"wrist": "observation.images.laptop", "primary": "observation.images.phone"}


def test_tiny_recipe_smoke_runs_on_the_so100_with_no_view_flags(so100, trained, tmp_path, capsys):
    _, cache = trained
    small = [f"data.dataset={so100}", f"data.cache={cache}", f"data.shards={tmp_path / 'shards'}",
             "data.val_episodes=1", "model.d_model=32", "model.conv_channels=[8,16]", "model.prior_hidden=64",
             "train.batch_size=8", "train.warmup_steps=1"]
    assert main(["train", "--smoke", "--smoke-steps", "20", "--recipe", str(TINY), "--out", str(tmp_path / "run"),
                 *small]) == 0
    recipe = (tmp_path / "run" / "smoke" / "recipe.yaml").read_text()
    assert "agentview" not in recipe and "wrist" not in recipe
    assert yaml.safe_load(recipe)["data"]["normalization"]["action_skip"] is None
    assert load_manifest(tmp_path / "shards").views == ["laptop", "phone"]

    capsys.readouterr()   # a recipe naming views the data lacks is refused before a run is written
    assert main(["train", "--recipe", str(TINY), "--out", str(tmp_path / "bad"), *small,
                 "data.views=[agentview,wrist]"]) == 2
    assert "recipe views ['agentview', 'wrist'] are not in the shards' views ['laptop', 'phone']" in \
        capsys.readouterr().err
    assert not (tmp_path / "bad" / "recipe.yaml").exists()


def test_an_out_of_range_action_skip_is_refused(so100, tmp_path, capsys):
    assert main(["shards", "build", str(so100), "--out", str(tmp_path / "s"), "--action-skip", "6"]) == 2
    assert "action_skip [6] out of range: action has 6 dims (shoulder_pan.pos" in capsys.readouterr().err
    assert main(["shards", "build", str(so100), "--out", str(tmp_path / "s"), "--action-skip", "5"]) == 2
    assert "gripper.pos), which spans 0..100, outside [-1, 1]: it must be scaled" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()

    assert main(["shards", "build", str(so100), "--out", str(tmp_path / "s"), "--image-size", "16",
                 "--horizon", "8"]) == 0
    assert main(["train", "--recipe", str(TINY), "--out", str(tmp_path / "run"), f"data.shards={tmp_path / 's'}",
                 "data.image_size=16", "model.priors=none", "data.normalization.action_skip=[6]"]) == 2
    assert "action_skip [6] out of range: the shards' action has 6 dims" in capsys.readouterr().err
