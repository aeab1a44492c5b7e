"""A steered SmolVLA started from a pretrained SmolVLA policy, as a user starts from
`lerobot/smolvla_base`: `model.vla_init` names the policy (here a folder; hf:REPO@REV takes the
same path), LeRobot's `SmolVLAPolicy.from_pretrained` loads its weights, the steering is added on
top. The pretrained policy is a tiny random SmolVLA built from SmolVLA's config classes and saved
with `save_pretrained` (tests/support/vla_tiny.py)."""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from support.train_synthetic import cached_demo
from support.vla_tiny import tiny_smolvla
from test_steered_vla import RECIPE, SMALL, smolvla_vlm
from wp_data.cli import main
from wp_data.core.errors import UserError
from wp_data.train.data import build_recipe_shards, open_shards
from wp_data.train.loop import build_policy, policy_config
from wp_data.train.recipe import load_recipe

# the tiny pretrained policy's sizes: its VLM's 2 layers, a 1-layer expert
SIZES = ["model.vlm_layer=2", "model.head_layers=1"]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    ds, cache = cached_demo(tmp_path_factory, name="frames-6", episodes=6, use_videos=False)
    base = tmp_path_factory.mktemp("smolvla-init")
    vlm = smolvla_vlm(base / "vlm")
    init = tiny_smolvla(base / "smolvla_base", vlm)
    args = [f"data.dataset={ds}", f"data.cache={cache}", f"data.shards={base / 'shards'}", f"model.backbone={vlm}",
            *SMALL, *SIZES, f"model.vla_init={init}"]
    build_recipe_shards(load_recipe(RECIPE, args))
    return args, init


def started(demo, *extra: str):
    args, _ = demo
    r = load_recipe(RECIPE, [*args, *extra])
    ds = open_shards(r)
    torch.manual_seed(0)
    return ds, build_policy(policy_config(r, ds), ds).eval()


def test_the_run_starts_with_the_pretrained_weights_and_acts_as_the_base_policy(demo):
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    _, init = demo
    ds, model = started(demo, "model.priors=latent")
    assert model.cfg.vla_init_weights["path"] == str(init) and len(model.cfg.vla_init_weights["sha256"]) == 64
    saved, ours = load_file(init / "model.safetensors"), model.policy.state_dict()
    assert saved.keys() < ours.keys() and all(torch.equal(ours[k], v) for k, v in saved.items())
    assert all(k.startswith("model.latent_steering.") for k in ours.keys() - saved.keys())
    assert model.noise_width == 10 and model.policy.config.max_state_dim == 12    # the pretrained's padded widths
    # LeRobot's own class, the same settings (our cameras, chunk, Euler steps), the same file
    base = SmolVLAPolicy.from_pretrained(init, config=copy.deepcopy(model.policy.config)).eval()
    batch = ds.__getitems__([0, 5, 40, 75])
    noise = torch.randn(4, model.cfg.horizon, model.noise_width, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        theirs = base.model.sample_actions(*model._inputs(batch), noise=noise)[..., :model.cfg.action_dim]
    # latent steering's residual starts at zero: with the WAM's latents in, the first actions are the base's
    assert torch.equal(model.sample(batch, noise=noise), theirs)
    # the prior token is a new token the pretrained expert attends to: skipped, the base; in, not the base
    _, both = started(demo)
    assert torch.equal(both.sample(batch, drop="skip", noise=noise), theirs)
    assert not torch.allclose(both.sample(batch, noise=noise), theirs)


def test_wp_data_train_from_a_pretrained_policy_records_it_and_saves_lerobots_layout(demo, tmp_path):
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from wp_data.policies.checkpoint import load_policy
    args, init = demo
    run = tmp_path / "run"
    assert main(["train", "--recipe", str(RECIPE), "--out", str(run), *args, "train.steps=3"]) == 0
    recorded = json.loads((run / "policy_config.json").read_text())["vla_init_weights"]
    assert recorded["path"] == str(init) and recorded["sha256"]
    losses = [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(losses) == 3 and np.isfinite(losses).all()
    folder = run / "checkpoints" / "step_0000003" / "pretrained_model"
    assert json.loads((folder / "config.json").read_text())["max_action_dim"] == 10
    assert isinstance(SmolVLAPolicy.from_pretrained(folder), SmolVLAPolicy)
    act = load_policy(run).act({"agentview": np.zeros((32, 32, 3), np.uint8), "wrist": np.zeros((32, 32, 3), np.uint8),
                                "state": np.zeros(8, np.float32), "instruction": "reach the red target"})
    assert act.shape == (4, 7) and np.isfinite(act).all()


def test_an_uncached_hub_policy_fails_offline_with_the_download_line(demo):
    with pytest.raises(UserError, match="model.vla_init hf:nobody/smolvla-not-cached@v1: not in the Hugging Face "
                                        "cache .* hf download nobody/smolvla-not-cached --revision v1"):
        started(demo, "model.vla_init=hf:nobody/smolvla-not-cached@v1")


def test_a_recipe_that_is_not_the_pretrained_architecture_is_refused_by_name(demo):
    with pytest.raises(UserError, match=r"model.head_layers 2 \(the pretrained policy's: 1\)"):
        started(demo, "model.head_layers=2")
    with pytest.raises(UserError, match="model.vla is none"):
        load_recipe(RECIPE, ["model.vla=none", "model.vla_init=/somewhere"])
