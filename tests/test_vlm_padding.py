"""A VLM policy's actions for one instruction do not depend on the longer instructions batched
with it: shorter prompts are padded on the right and the head's cross-attention leaves the
padded positions out."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from support.train_synthetic import cached_demo
from support.vlm_tiny import tiny_vlm
from wp_data.train.data import build_recipe_shards, open_shards
from wp_data.train.loop import policy_config
from wp_data.train.policy import WorldPilotPolicy
from wp_data.train.recipe import load_recipe

ROOT = Path(__file__).resolve().parents[1]
VLM_RECIPE = ROOT / "train" / "libero_worldpilot_vlm.yaml"
SMALL = ["data.image_size=32", "data.horizon=4", "model.d_model=32", "model.n_heads=2", "model.head_layers=1",
         "model.future_queries=2", "model.prior_hidden=32", "model.priors=none", "model.vlm_dtype=float32",
         "model.vlm_train=frozen"]
SHORT, LONG = "reach the red target", "reach the red target and move to the left of the blue bowl on the plate"


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    ds, _ = cached_demo(tmp_path_factory, cache=False)
    out = tmp_path_factory.mktemp("vlm-pad") / "shards"
    build_recipe_shards(load_recipe(VLM_RECIPE, [f"data.dataset={ds}", f"data.shards={out}", *SMALL]))
    return ds, out


def rows(batch: dict, n: int) -> dict:
    return {k: v[:n] for k, v in batch.items()}


@pytest.mark.parametrize("family", ["smolvlm", "qwen2_5_vl", "paligemma"])
def test_a_longer_instruction_in_the_batch_does_not_change_the_actions(shards, family, tmp_path):
    ds, path = shards
    r = load_recipe(VLM_RECIPE, [f"data.dataset={ds}", f"data.shards={path}",
                                 f"model.backbone={tiny_vlm(family, tmp_path / family)}", *SMALL])
    data = open_shards(r)
    torch.manual_seed(0)
    model = WorldPilotPolicy(policy_config(r, data)).eval()
    batch = {**data.__getitems__([0, 40]), "instruction_text": [SHORT, LONG]}
    noise = torch.randn(2, r.data.horizon, 7, generator=torch.Generator().manual_seed(1))
    H, _, pad = model.encode_padded(batch, "skip")
    alone, _, alone_pad = model.encode_padded(rows(batch, 1), "skip")
    # the short prompt's extra positions are its padding, and only they
    assert not alone_pad.any() and pad[1].sum() == 0
    assert int(pad[0].sum()) == H.shape[1] - alone.shape[1] > 0
    assert torch.allclose(H[0, ~pad[0]], alone[0], atol=1e-5), family
    with torch.no_grad():
        mixed = model.sample(batch, noise=noise)[0]
        single = model.sample(rows(batch, 1), noise=noise[:1])[0]
        # what the head made of the padding before it was masked: a different chunk
        tau = torch.zeros(2)
        unmasked = model.head(noise, tau, batch["state"], None, H)[0]
        masked = model.head(noise, tau, batch["state"], None, H, pad)[0]
        alone_head = model.head(noise[:1], tau[:1], batch["state"][:1], None, alone)[0]
    assert torch.allclose(mixed, single, atol=1e-5), (family, (mixed - single).abs().max())
    assert torch.allclose(masked, alone_head, atol=1e-5)
    assert not torch.allclose(unmasked, alone_head, atol=1e-3), family
