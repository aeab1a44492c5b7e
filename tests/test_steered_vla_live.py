"""A steered SmolVLA run served with live WAM priors, as a user runs it: precompute a tiny WAM's
cache, train `model.vla: smolvla` on it, then `load_policy(RUN, wam=WAM)` (what `wp-data eval
--policy RUN --wam WAM` and `wp-data serve policy RUN --wam WAM` load) queries the WAM on each
live observation and feeds its latents and trajectory into SmolVLA's prefix and suffix."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from support.blob_episodes import untrained_wam_dir
from support.servers import serve_policy_in_thread
from test_steered_vla import RECIPE, SMALL, smolvla_vlm
from support.train_synthetic import cached_demo
from wp_data.cli import main
from wp_data.policies.checkpoint import load_policy
from wp_data.wam.open import open_wam

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from wp_data.cache.precompute import precompute
    ds, _ = cached_demo(tmp_path_factory)
    work = tmp_path_factory.mktemp("smolvla-live")
    wam = untrained_wam_dir(work / "wam")
    precompute(ds, str(wam), work / "cache")                      # the WAM engineer's precompute
    vlm = smolvla_vlm(work / "vlm")
    rc = main(["train", "--recipe", str(RECIPE), "--out", str(work / "run"), f"data.dataset={ds}",
               f"data.cache={work / 'cache'}", f"data.shards={work / 'shards'}", f"model.backbone={vlm}", *SMALL,
               "train.steps=4"])
    assert rc == 0
    return work


def obs(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)      # at the shards' 32 px: no resize on either path
    return {"agentview": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),
            "state": rng.normal(size=8).astype(np.float32), "instruction": "reach the blue target"}


class Shifted:
    """The trained WAM (same spec, so load_policy accepts it) answering with other priors."""

    def __init__(self, wam, latents: float = 0.0, trajectory: float = 0.0):
        self.wam, self.spec, self.batch_size = wam, wam.spec, wam.batch_size
        self.shift = (latents, trajectory)

    def predict(self, batch):
        out = self.wam.predict(batch)
        return dataclasses.replace(out, latents=out.latents + self.shift[0],
                                   trajectory=np.clip(out.trajectory[:, ::-1] + self.shift[1], -1, 1))

    def close(self):
        self.wam.close()


def test_a_smolvla_run_acts_with_the_wams_live_priors(run):
    policy = load_policy(run / "run", wam=run / "wam")
    assert type(policy.model).__name__ == "SteeredSmolVLA" and policy.metadata["wam"]
    a = policy.act(obs())
    assert a.shape == (4, 7) and np.isfinite(a).all()
    policy.reset()
    assert np.array_equal(a, policy.act(obs()))                   # reset replays the same noise
    wam = open_wam(str(run / "wam"), batch_size=1)
    for shift in ({"latents": 1.0}, {"trajectory": 0.5}):         # each prior on its own reaches the actions
        other = load_policy(run / "run", wam=Shifted(wam, **shift)).act(obs())
        assert np.isfinite(other).all() and not np.allclose(other, a, atol=1e-5), shift
    assert not np.allclose(load_policy(run / "run").act(obs()), a, atol=1e-5)   # --no-priors: not the WAM's


def test_no_priors_gives_the_null_token_actions_of_the_lerobot_folder(run):
    """Without a WAM (--no-priors) the run folder's actions are the ones wp-data eval's LeRobot
    adapter gives for the checkpoint's pretrained_model folder (null tokens, sample mode):
    our preprocessing of images, state and words matches LeRobot's processors."""
    from wp_data.policies.lerobot import LeRobotPolicy
    from wp_data.train.checkpoints import latest_checkpoint
    blind = load_policy(run / "run").act(obs(1))
    lerobot = LeRobotPolicy(latest_checkpoint(run / "run") / "pretrained_model")
    torch.manual_seed(0)               # the Policy's noise: a generator seeded 0; SmolVLA's: torch's RNG
    theirs = lerobot.act(obs(1))
    assert theirs.shape == blind.shape and np.allclose(blind, theirs, atol=1e-4), np.abs(blind - theirs).max()


def test_serve_policy_answers_with_live_priors(run):
    from wp_data.wire.protocol import Client
    url = serve_policy_in_thread(str(run / "run"), timeout=60, wam=str(run / "wam"))
    o = obs(2)
    with Client(url) as c:
        assert c.metadata["wam"] and c.metadata["priors"] == "both"
        r = c.call({"type": "infer", "request_id": 1, "examples": [
            {"image": {"agentview": o["agentview"], "wrist": o["wrist"]}, "lang": o["instruction"],
             "state": o["state"]}]})
    assert r["ok"], r
    served = r["data"]["normalized_actions"]
    assert served.shape == (1, 4, 7) and np.allclose(served[0], load_policy(run / "run", wam=run / "wam").act(o),
                                                     atol=1e-5)
