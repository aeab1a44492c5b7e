"""A run folder acts on live observations, querying the WAM it was trained with."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from support.blob_episodes import untrained_wam_dir
from wp_data.cli import main
from wp_data.core.errors import UserError
from wp_data.policies.checkpoint import load_policy


@pytest.fixture(scope="module")
def run(tmp_path_factory, demo_dataset):
    from wp_data.cache.precompute import precompute
    ds, _ = demo_dataset
    work = tmp_path_factory.mktemp("runtime")
    wam = untrained_wam_dir(work / "wam")
    precompute(ds, str(wam), work / "cache")                      # the WAM engineer's precompute
    recipe = Path(__file__).resolve().parents[1] / "train" / "tiny_cpu.yaml"
    rc = main(["train", "--recipe", str(recipe), "--out", str(work / "run"), f"data.dataset={ds}",
               f"data.cache={work / 'cache'}", f"data.shards={work / 'shards'}", "data.image_size=32",
               "model.d_model=32", "model.conv_channels=[8,16]", "train.steps=4", "train.batch_size=4",
               "train.warmup_steps=1"])
    assert rc == 0
    return work


def obs(seed=0):
    rng = np.random.default_rng(seed)
    return {"agentview": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
            "state": rng.normal(size=8).astype(np.float32), "instruction": "reach the blue target"}


def test_policy_queries_the_wam_online_and_returns_unnormalised_actions(run):
    policy = load_policy(run / "run", wam=run / "wam")
    policy.reset()
    a = policy.act(obs())
    policy.reset()
    assert np.array_equal(a, policy.act(obs()))                   # reset replays the same noise
    assert a.shape == (8, 7) and np.isfinite(a).all()
    blind = load_policy(run / "run")                              # no WAM: null tokens instead
    assert not np.allclose(blind.act(obs()), a)
    with pytest.raises(UserError, match="lacks"):
        policy.act({"agentview": obs()["agentview"], "state": np.zeros(8), "instruction": "x"})


def test_refuses_a_wam_other_than_the_trained_one(run):
    other = untrained_wam_dir(run / "other_wam", seed=1)
    with pytest.raises(UserError, match="weights"):
        load_policy(run / "run", wam=other)
