"""World Pilot's steering on LeRobot's SmolVLA, as a user runs it: train the SmolVLA recipe from
shards, get a LeRobot pretrained-policy folder, load it with LeRobot and with wp-data eval's
adapter. The VLM is a tiny random SmolVLM (tests/support/vlm_tiny.py) saved as a Hugging Face folder;
SmolVLA loads it through the path Hub weights take (AutoModelForImageTextToText, AutoProcessor)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from support.train_synthetic import cached_demo
from support.vlm_tiny import draws, fit, tiny_vlm
from wp_data.cli import main
from wp_data.core.errors import UserError
from wp_data.train.data import build_recipe_shards, open_shards
from wp_data.train.loop import policy_config, train
from wp_data.train.recipe import load_recipe

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "train" / "libero_worldpilot_smolvla.yaml"
SMALL = ["data.image_size=32", "data.horizon=4", "data.normalization.mode=minmax", "model.vlm_dtype=float32",
         "model.vlm_layer=-1", "model.head_layers=1", "model.n_heads=2", "model.prior_hidden=32",
         "model.inference_steps=3", "train.batch_size=4", "train.warmup_steps=0", "train.lr=3e-3",
         "train.num_workers=0", "train.threads=1", "train.log_every=1"]
LEROBOT_FILES = ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json",
                 "steering.json")


def smolvla_vlm(folder: Path) -> Path:
    """A tiny SmolVLM whose tokenizer names its image tokens as the Hub's SmolVLM2 does (SmolVLA reads
    tokenizer.fake_image_token_id and global_image_token_id)."""
    tiny_vlm("smolvlm", folder)
    config = folder / "tokenizer_config.json"
    tok = json.loads(config.read_text())
    tok["extra_special_tokens"] = {"fake_image_token": "<fake_token_around_image>", "image_token": "<image>",
                                   "global_image_token": "<global-img>", "end_of_utterance_token": "<end_of_utterance>",
                                   "video_token": "<video>"}
    config.write_text(json.dumps(tok))
    return folder


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    ds, cache = cached_demo(tmp_path_factory)
    base = tmp_path_factory.mktemp("smolvla")
    vlm = smolvla_vlm(base / "vlm")
    build_recipe_shards(load_recipe(RECIPE, [f"data.dataset={ds}", f"data.cache={cache}",
                                             f"data.shards={base / 'shards'}", f"model.backbone={vlm}", *SMALL]))
    return ds, cache, base / "shards", vlm


def recipe(demo, *extra: str):
    ds, cache, shards, vlm = demo
    return load_recipe(RECIPE, [f"data.dataset={ds}", f"data.cache={cache}", f"data.shards={shards}",
                                f"model.backbone={vlm}", *SMALL, *extra])


def steered(demo, *extra: str):
    from wp_data.train.loop import build_policy
    r = recipe(demo, *extra)
    ds = open_shards(r)
    torch.manual_seed(0)
    return r, ds, build_policy(policy_config(r, ds), ds)


def test_the_loss_falls_on_a_memorised_batch_and_the_steering_learns(demo):
    r, ds, model = steered(demo)
    batch = ds.__getitems__([0, 5, 40, 75])
    base = {k: v.clone() for k, v in model.policy.model.vlm_with_expert.vlm.state_dict().items()}
    steer = {k: v.clone() for k, v in model.model.latent_steering.state_dict().items()}
    losses = fit(model, r, batch, 15)
    assert losses[-1] < 0.5 * losses[0], losses
    # vlm_train=frozen: the VLM keeps its weights, the steering (which sits before it) learns through it
    assert all(torch.equal(v, base[k]) for k, v in model.policy.model.vlm_with_expert.vlm.state_dict().items())
    assert not torch.equal(model.model.latent_steering.attn.out_proj.weight, steer["attn.out_proj.weight"])


def test_condition_dropout_puts_the_null_tokens_in_place_of_the_priors(demo):
    r, ds, model = steered(demo)
    batch = ds.__getitems__([0, 5, 40, 75])
    fit(model, r, batch, 3)        # out_proj starts at zero: a few steps open the latent pathway
    noise, _ = draws(model, 4, seed=1)
    other = {**batch, "latents": batch["latents"].flip(0) + 1.0, "trajectory": batch["trajectory"].flip(0) + 1.0}
    no_wam = {k: v for k, v in batch.items() if k not in ("latents", "trajectory")}
    everyone = torch.ones(4, dtype=torch.bool)
    dropped = model.sample(batch, drop=everyone, noise=noise)
    assert torch.equal(dropped, model.sample(other, drop=everyone, noise=noise))      # the priors do not matter
    assert torch.equal(dropped, model.sample(no_wam, noise=noise))                    # = no WAM: the null tokens
    kept = model.sample(batch, noise=noise)
    assert not torch.allclose(kept, model.sample(other, noise=noise))                 # dropout 0: they do
    assert not torch.allclose(kept, dropped)
    for key in ("latents", "trajectory"):       # each pathway on its own reaches the actions
        assert not torch.allclose(kept, model.sample({**batch, key: other[key]}, noise=noise)), key
    some = torch.tensor([True, False, True, False])    # sample mode: per sample
    mixed = model.sample(batch, drop=some, noise=noise)
    assert torch.equal(mixed[~some], kept[~some]) and torch.equal(mixed[some], dropped[some])


def test_a_saved_folder_reloads_bit_for_bit_and_lerobot_loads_its_base(demo, tmp_path):
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from wp_data.train.steered_vla import steered_from_lerobot
    r, ds, model = steered(demo, "model.dropout_mode=batch")
    batch = ds.__getitems__([0, 5, 40, 75])
    fit(model, r, batch, 3)
    model.eval()
    folder = model.save_lerobot(tmp_path / "pretrained_model", ds.manifest.normalization)
    assert all((folder / f).is_file() for f in LEROBOT_FILES) and (folder / "steering.safetensors").is_file()
    assert not any(k.startswith(("model.latent_steering", "model.action_steering"))
                   for k in load_file(folder / "model.safetensors"))
    noise, _ = draws(model, 4, seed=2)
    reloaded = steered_from_lerobot(folder)
    for drop in (None, "skip"):
        assert torch.equal(model.sample(batch, drop=drop, noise=noise), reloaded.sample(batch, drop=drop, noise=noise))
    # LeRobot's own class and loader: the base SmolVLA, i.e. the steered policy with its priors skipped
    base = SmolVLAPolicy.from_pretrained(folder).eval()
    imgs, img_masks, tokens, lang_masks, state = model._inputs(batch)
    theirs = base.model.sample_actions(imgs, img_masks, tokens, lang_masks, state, noise=noise)
    assert torch.equal(theirs.float(), model.sample(batch, drop="skip", noise=noise))
    assert not torch.allclose(theirs.float(), model.sample(batch, noise=noise))
    # wp-data eval's adapter: batch mode without a WAM skips the priors, as LeRobot's own class does
    act = adapter_act(folder, ds, batch, seed=3)
    assert act.shape == (r.data.horizon, ds.manifest.action_dim) and np.isfinite(act).all()
    torch.manual_seed(3)
    assert np.allclose(act, unnormalised(ds, model.sample(first(batch), drop="skip")), atol=1e-4)


def first(batch: dict) -> dict:
    return {k: v[:1] for k, v in batch.items() if k not in ("latents", "trajectory")}


def unnormalised(ds, actions: torch.Tensor) -> np.ndarray:
    return ds.manifest.normalization.unactions(actions[0].numpy())


def adapter_act(folder: Path, ds, batch: dict, seed: int) -> np.ndarray:
    """wp-data eval's LeRobotPolicy on the batch's first sample, in the robot's units (LeRobot's
    pre/post-processors normalise the raw state and unnormalise the actions)."""
    from wp_data.policies.lerobot import LeRobotPolicy
    policy = LeRobotPolicy(folder)
    norm = ds.manifest.normalization
    obs = {v: np.asarray(batch["images"][0, i]) for i, v in enumerate(ds.manifest.views)}
    state = (np.float32(norm.state_offset) + batch["state"][0].numpy() * np.float32(norm.state_scale))
    torch.manual_seed(seed)          # SmolVLA draws its noise from torch's RNG
    return policy.act({**obs, "state": state, "instruction": batch["instruction_text"][0]})


def test_wp_data_eval_runs_a_sample_mode_folder_with_the_null_tokens(demo, tmp_path):
    r, ds, model = steered(demo)
    batch = ds.__getitems__([0, 5, 40, 75])
    fit(model, r, batch, 3)
    model.eval()
    folder = model.save_lerobot(tmp_path / "pretrained_model", ds.manifest.normalization)
    act = adapter_act(folder, ds, batch, seed=4)
    torch.manual_seed(4)
    nulls = unnormalised(ds, model.sample(first(batch)))         # no WAM: the null tokens
    torch.manual_seed(4)
    skipped = unnormalised(ds, model.sample(first(batch), drop="skip"))
    assert np.allclose(act, nulls, atol=1e-4) and not np.allclose(act, skipped, atol=1e-3)


def test_wp_data_train_runs_the_smolvla_recipe_and_resumes_bit_exact(demo, tmp_path):
    ds, cache, shards, vlm = demo
    args = [f"data.dataset={ds}", f"data.cache={cache}", f"data.shards={shards}", f"model.backbone={vlm}", *SMALL,
            "train.steps=4", "train.ckpt_every=2"]
    assert main(["train", "--recipe", str(RECIPE), "--out", str(tmp_path / "straight"), *args]) == 0
    r = load_recipe(RECIPE, args)
    train(r, tmp_path / "resumed", progress=False, stop_after=2)
    train(r, tmp_path / "resumed", resume=True, progress=False)
    step = tmp_path / "{}" / "checkpoints" / "step_0000004"
    a = load_file(str(step).format("straight") + "/model.safetensors")
    b = load_file(str(step).format("resumed") + "/model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    losses = [json.loads(l)["loss"] for l in (tmp_path / "straight" / "metrics.jsonl").read_text().splitlines()]
    resumed = [json.loads(l)["loss"] for l in (tmp_path / "resumed" / "metrics.jsonl").read_text().splitlines()]
    assert len(losses) == 4 and np.isfinite(losses).all() and losses == resumed
    folder = Path(str(step).format("straight")) / "pretrained_model"     # lerobot-train's layout
    assert all((folder / f).is_file() for f in LEROBOT_FILES)
    assert json.loads((folder / "config.json").read_text())["type"] == "smolvla"


def test_recipes_smolvla_cannot_train_are_refused_by_name(demo):
    with pytest.raises(UserError, match="vla smolvla needs its VLM as model.backbone"):
        recipe(demo, "model.backbone=conv")
    for bad, match in ((["model.vlm_train=lora"], "frozen .* or full"), (["model.head_layers=3"], "divides N"),
                       (["model.d_model=96", "model.n_heads=3"], "divide the VLM's hidden size 32")):
        with pytest.raises(UserError, match=match):
            steered(demo, *bad)
