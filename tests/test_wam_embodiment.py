"""Any rig, WAM and shards side: a 7-D arm with a 6-D action and a 14-D bimanual rig with four
cameras go through `wam train` (with proprio), precompute, shards build (all cameras) and the
tiny recipe (which names none of them) with no --views and no dims written anywhere."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from wp_data.cli import main
from wp_data.core.episode import AlignedEpisode
from wp_data.shards import load_manifest
from wp_data.wam.tiny import TinyWam

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "train" / "tiny_cpu.yaml"

ARM = {"cameras": ["agentview", "wrist"],
       "state": [f"joint_{i}" for i in range(6)] + ["gripper_pos"],
       "action": ["vx", "vy", "vz", "wx", "wy", "gripper"]}
BIMANUAL = {"cameras": ["agentview", "wrist", "left_wrist", "top"],
            "state": [f"{s}_{n}" for s in ("left", "right") for n in [*(f"joint_{i}" for i in range(6)), "gripper"]],
            "action": [f"{s}_{n}" for s in ("left", "right") for n in [*(f"joint_{i}" for i in range(6)), "gripper"]]}


def rig_episode(rig: dict, rng: np.random.Generator, length: int = 24, size: int = 32) -> AlignedEpisode:
    """Images that move with the arm: a bright square per camera follows the first two state dims."""
    S, A = len(rig["state"]), len(rig["action"])
    grip = [i for i, n in enumerate(rig["action"]) if "gripper" in n]
    pos = rng.uniform(-0.5, 0.5, S).astype(np.float32)
    states, actions = [], []
    for t in range(length):
        a = np.clip(rng.normal(0, 0.3, A), -1, 1).astype(np.float32)
        a[grip] = 1.0 if t < length // 2 else -1.0
        states.append(pos.copy())
        actions.append(a)
        pos[:min(S, A)] += 0.05 * a[:min(S, A)]
    states = np.stack(states)
    feats = {}
    for c, cam in enumerate(rig["cameras"]):
        imgs = np.full((length, size, size, 3), 30 + 40 * c, np.uint8)
        for t in range(length):
            u, v = ((np.clip(states[t, :2], -1, 1) + 1) / 2 * (size - 5)).astype(int)
            imgs[t, v:v + 5, u:u + 5] = 255
        feats[f"observation.images.{cam}"] = imgs
    feats["observation.state"], feats["action"] = states, np.stack(actions)
    return AlignedEpisode(fps=20.0, task="move the arm", source="synthetic", features=feats,
                          names={"observation.state": rig["state"], "action": rig["action"]})


@pytest.fixture(scope="module", params=["arm", "bimanual"])
def rig(request, tmp_path_factory):
    from wp_data.lerobot.writer import write_dataset
    spec = {"arm": ARM, "bimanual": BIMANUAL}[request.param]
    base = tmp_path_factory.mktemp(request.param)
    rng = np.random.default_rng(0)
    ds = write_dataset([rig_episode(spec, rng) for _ in range(4)], base / "dataset", use_videos=False)
    return spec, Path(ds), base


def test_wam_precompute_shards_and_tiny_recipe_take_the_rigs_dims(rig, capsys):
    spec, ds, base = rig
    S, A = len(spec["state"]), len(spec["action"])
    grip = [i for i, n in enumerate(spec["action"]) if "gripper" in n]
    wam, cache, shards = base / "wam", base / "cache", base / "shards"

    assert main(["wam", "train", str(ds), "--out", str(wam), "--steps", "5", "--batch-size", "8",
                 "--width", "8"]) == 0
    s = TinyWam.load(wam).spec
    assert (s.proprio_dim, s.action_dim) == (S, A)
    assert s.trajectory_normalisation["unscaled"] == grip
    assert "gripper" in s.trajectory_normalisation["unscaled_from"]

    assert main(["precompute", str(ds), "--wam", str(wam), "--out", str(cache)]) == 0
    manifest = json.loads((cache / "manifest.json").read_text())
    assert manifest["shapes"]["trajectory"] == [s.horizon, A]

    capsys.readouterr()
    assert main(["shards", "build", str(ds), "--cache", str(cache), "--out", str(shards),
                 "--image-size", "64", "--horizon", "8"]) == 0
    assert f"unscaled action dims {grip}" in capsys.readouterr().out
    m = load_manifest(shards)
    assert m.views == spec["cameras"] and (m.state_dim, m.action_dim) == (S, A)
    assert m.normalization.action_skip == grip and "gripper" in m.normalization.skip_from

    small = [f"data.dataset={ds}", f"data.cache={cache}", f"data.shards={shards}", "data.val_episodes=1",
             "data.normalization.action_skip=null", "model.d_model=32", "model.conv_channels=[8,16]",
             "model.prior_hidden=64", "train.batch_size=8", "train.warmup_steps=1"]
    assert main(["train", "--smoke", "--smoke-steps", "20", "--recipe", str(TINY), *small]) == 0
    run = base / "run"
    assert main(["train", "--recipe", str(TINY), "--out", str(run), *small, "train.steps=5",
                 "train.log_every=1", "train.ckpt_every=5"]) == 0
    trained = json.loads((run / "shards_manifest.json").read_text())
    assert trained["views"] == spec["cameras"]            # the shards' cameras: the recipe names none


def test_a_recipe_view_the_shards_lack_names_both_lists(rig, capsys):
    spec, ds, base = rig
    shards = base / "shards-noprior"
    assert main(["shards", "build", str(ds), "--out", str(shards), "--image-size", "64", "--horizon", "8"]) == 0
    rc = main(["train", "--recipe", str(TINY), "--out", str(base / "bad"), f"data.dataset={ds}",
               f"data.shards={shards}", "data.views=[agentview,side]", "model.priors=none"])
    err = capsys.readouterr().err
    assert rc == 2 and f"recipe views ['agentview', 'side'] are not in the shards' views {spec['cameras']}" in err


def test_no_panda_dims_are_written_in_the_wam_shards_and_cache_code():
    pattern = re.compile(r"(proprio_dim|action_dim|state_dim)\s*[:=][^=\n]*\b[78]\b|reshape\(-1, *[78]\)"
                         r"|action_skip[^\n]*\[6\]|\(\s*horizon\s*,\s*7\s*\)")
    hits = []
    for folder in ("wam", "shards", "cache"):
        for path in sorted((REPO / "wp_data" / folder).glob("*.py")):
            for no, line in enumerate(path.read_text().splitlines(), 1):
                if pattern.search(line.split("#")[0]):
                    hits.append(f"{path.relative_to(REPO)}:{no}: {line.strip()}")
    hits += [f"wp_data/cli/wam.py: {line.strip()}" for line in (REPO / "wp_data/cli/wam.py").read_text().splitlines()
             if re.search(r"else 8\b|proprio_dim=8", line)]
    assert not hits, "\n".join(hits)


def test_ingest_repo_id_reaches_the_cache_identity_and_the_hub_card(rig, tmp_path):
    import shutil
    from wp_data.cache.prior_cache import dataset_identity
    from wp_data.hub.transfer import dataset_card
    _, ds, _ = rig
    copy = tmp_path / "ds"
    shutil.copytree(ds, copy)
    assert dataset_identity(copy).repo_id == "ds"                       # no report: the folder name
    (copy / "ingest_report.json").write_text(json.dumps({"repo_id": "lab/arm-demos"}))
    assert dataset_identity(copy).repo_id == "lab/arm-demos"
    assert "- dataset: `lab/arm-demos`" in dataset_card(copy, "lab/pushed")
