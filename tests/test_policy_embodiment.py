"""Embodiment comes from the data on the policy side: a rig the project has never seen (7-D
state, 6-D action, three cameras) is trained, served by `serve policy` with the dataset's
request schema, and refused by an evaluation in the Panda simulator by name."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from wp_data.core.errors import UserError
from wp_data.core.episode import AlignedEpisode
from support.servers import serve_policy_in_thread
from wp_data.wire.protocol import Client

ROOT = Path(__file__).resolve().parents[1]
CAMERAS = ["front", "side", "wrist"]


def _rig_episode(rng: np.random.Generator, length: int = 20, size: int = 16) -> AlignedEpisode:
    state = np.cumsum(rng.normal(0, 0.05, (length, 7)), 0).astype(np.float32)
    action = np.clip(rng.normal(0, 0.5, (length, 6)), -1, 1).astype(np.float32)
    images = {f"observation.images.{c}": rng.integers(0, 255, (length, size, size, 3), dtype=np.uint8)
              for c in CAMERAS}
    return AlignedEpisode(fps=20.0, task="move the part to the fixture", source="synthetic",
                          features={**images, "observation.state": state, "action": action})


@pytest.fixture(scope="module")
def rig_run(tmp_path_factory) -> Path:
    from wp_data.lerobot.writer import write_dataset
    from wp_data.train.data import build_recipe_shards
    from wp_data.train.loop import train
    from wp_data.train.recipe import load_recipe
    work = tmp_path_factory.mktemp("rig")
    rng = np.random.default_rng(0)
    ds = write_dataset([_rig_episode(rng) for _ in range(4)], work / "dataset", use_videos=False)
    recipe = load_recipe(ROOT / "train" / "tiny_cpu.yaml", [
        f"data.dataset={ds}", f"data.shards={work / 'shards'}", f"data.views=[{','.join(CAMERAS)}]",
        "data.image_size=16", "data.val_episodes=1", "model.priors=none", "model.d_model=16", "model.n_heads=2",
        "model.backbone_layers=1", "model.head_layers=1", "model.conv_channels=[4,8]", "model.prior_hidden=16",
        "train.steps=2", "train.batch_size=4", "train.warmup_steps=1", "train.log_every=1"])
    build_recipe_shards(recipe)
    train(recipe, work / "run", progress=False)
    return work / "run"


@pytest.fixture(scope="module")
def url(rig_run):
    return serve_policy_in_thread(str(rig_run), timeout=60)


def _example(state_dim: int = 7, by_name: bool = False) -> dict:
    img = np.zeros((16, 16, 3), np.uint8)
    image = {c: img for c in CAMERAS} if by_name else [img] * len(CAMERAS)
    return {"image": image, "lang": "move the part to the fixture", "state": np.zeros(state_dim, np.float32)}


def test_policy_io_is_the_datasets(rig_run):
    from wp_data.policies.checkpoint import load_policy
    io = load_policy(rig_run).io
    assert (io.cameras, io.state_dim, io.action_dim) == (tuple(CAMERAS), 7, 6)


def test_serve_policy_speaks_the_rigs_schema(url):
    with Client(url) as c:
        meta = c.metadata
        assert meta["views"] == CAMERAS and (meta["state_dim"], meta["action_dim"]) == (7, 6)
        assert len(meta["state_names"]) == 7 and len(meta["action_names"]) == 6
        r = c.call({"type": "infer", "examples": [_example()], "request_id": 1})
        assert r["ok"], r
        actions = r["data"]["normalized_actions"]
        assert actions.shape == (1, meta["chunk_size"], 6) and np.isfinite(actions).all()
        assert c.call({"type": "infer", "examples": [_example(by_name=True)]})["ok"]
        panda = c.call({"type": "infer", "examples": [_example(state_dim=8)]})   # the Panda's 8-D state
        assert panda["ok"] is False and "must be 7 finite floats" in panda["error"]
        two = c.call({"type": "infer", "examples": [{**_example(), "image": [np.zeros((16, 16, 3), np.uint8)] * 2}]})
        assert two["ok"] is False and "list of 3 views ['front', 'side', 'wrist']" in two["error"]
        from wp_data.wire.openpi import image_key   # front -> observation/images/front, wrist -> LIBERO's
        openpi = {image_key(cam): np.zeros((16, 16, 3), np.uint8) for cam in CAMERAS}
        c.send({**openpi, "observation/state": np.zeros(7), "prompt": "move the part"})
        from wp_data.wire.protocol import unpackb
        assert unpackb(c._recv())["actions"].shape[1] == 6


def test_an_eval_in_the_panda_sim_names_both_embodiments(rig_run):
    from wp_data.sim.envs.tasks import PANDA
    from wp_data.policies.adapters import CheckpointPolicy
    policy = CheckpointPolicy(str(rig_run))
    with pytest.raises(UserError, match=r"takes a 7-D state and gives 6-D actions; env lift gives a 8-D state "
                                        r"and takes 7-D actions"):
        policy.io.check_env(PANDA, str(rig_run), "lift")


def test_zero_and_random_take_their_action_dim_from_the_env():
    from wp_data.sim.envs import Embodiment
    from wp_data.policies.adapters import RandomPolicy, ZeroPolicy

    class Env:
        embodiment = Embodiment(tuple("abcdef"), tuple("0123456"), ("front",))

    for policy in (ZeroPolicy(chunk=3), RandomPolicy(chunk=3)):
        assert policy.act({}).shape == (3, 7)      # unbound: the robosuite Panda's
        policy.bind(Env(), 0)
        assert policy.act({}).shape == (3, 6)


def test_no_robot_sizes_are_written_in_serving_sim_evaluation_the_policies_or_the_smoke_checks():
    files = [*(ROOT / "wp_data" / "serving").glob("*.py"), *(ROOT / "wp_data" / "sim" / "evaluation").glob("*.py"),
             *(ROOT / "wp_data" / "policies").glob("*.py"), ROOT / "wp_data" / "train" / "smoke.py"]
    literal = re.compile(r"reshape\(-1, [78]\)|np\.zeros\([78]\b|np\.zeros\(\(\w+, [78]\)\)|[\"']?(action|state)_dim[\"']?"
                         r"\s*[:=]\s*[78]\b|:[78]\]|>=\s*[78]\b")
    hits = [f"{p.relative_to(ROOT)}:{i}: {line.strip()}" for p in files
            for i, line in enumerate(p.read_text().splitlines(), 1) if literal.search(line)]
    assert not hits, "robot sizes written in code:\n" + "\n".join(hits)
