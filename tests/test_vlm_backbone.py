"""A pretrained VLM under the World Pilot steering, as a user runs it: pick `model.backbone`,
train, and serve the run. The VLMs are tiny random models of each family (tests/support/vlm_tiny.py),
saved as Hugging Face folders and loaded back through the path Hub weights take."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open

from support.train_synthetic import TASKS, cached_demo
from support.vlm_tiny import tiny_vlm
from wp_data.cli import main
from wp_data.core.errors import UserError
from wp_data.policies.checkpoint import Policy, load_policy
from wp_data.train.checkpoints import save_checkpoint
from wp_data.train.data import build_recipe_shards, open_shards
from wp_data.train.optim import optimizer
from wp_data.train.loop import policy_config
from wp_data.train.policy import WorldPilotPolicy
from wp_data.train.recipe import load_recipe
from wp_data.train.vlm import image_placeholders, parameter_counts

ROOT = Path(__file__).resolve().parents[1]
VLM_RECIPE = ROOT / "train" / "libero_worldpilot_vlm.yaml"
FAMILIES = ["smolvlm", "qwen2_5_vl", "paligemma"]
SMALL = ["data.image_size=32", "data.horizon=4", "model.d_model=32", "model.n_heads=2", "model.head_layers=1",
         "model.future_queries=2", "model.prior_hidden=32", "train.batch_size=4", "train.warmup_steps=0",
         "train.lr=3e-3", "train.num_workers=0", "train.threads=1", "train.noise_draws=1"]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    ds, cache = cached_demo(tmp_path_factory)
    shards = tmp_path_factory.mktemp("vlm") / "shards"
    build_recipe_shards(load_recipe(VLM_RECIPE, [f"data.dataset={ds}", f"data.cache={cache}",
                                                 f"data.shards={shards}", *SMALL]))
    return ds, cache, shards


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    base = tmp_path_factory.mktemp("tiny-vlms")
    return {f: tiny_vlm(f, base / f) for f in FAMILIES}


def recipe(demo, folder: Path, *extra: str):
    ds, cache, shards = demo
    return load_recipe(VLM_RECIPE, [f"data.dataset={ds}", f"data.cache={cache}", f"data.shards={shards}",
                                    f"model.backbone={folder}", "model.vlm_dtype=float32", *SMALL, *extra])


def vlm_weights(model: WorldPilotPolicy) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.backbone.vlm.named_parameters()}


def test_each_family_gives_H_over_its_prompt_and_the_words_reach_it(demo, folders):
    for family, folder in folders.items():
        r = recipe(demo, folder, "model.vlm_train=frozen")
        ds = open_shards(r)
        model = WorldPilotPolicy(policy_config(r, ds)).eval()
        batch = ds.__getitems__([0, 1])
        H, _ = model.encode(batch, "skip")
        # one token per prompt position (the processor's, for these views and words) + the state
        prompt = model.backbone.processor(
            images=[[np.asarray(v) for v in s] for s in batch["images"]] if family != "qwen2_5_vl"
            else [np.asarray(v) for s in batch["images"] for v in s],
            text=[image_placeholders(family, model.backbone.processor, len(ds.manifest.views)) + t for t in batch["instruction_text"]],
            padding=True, **({"do_image_splitting": False} if family == "smolvlm" else {}))
        assert H.shape == (2, len(prompt["input_ids"][0]) + 1, r.model.d_model), family
        other = [TASKS[1] if t == TASKS[0] else TASKS[0] for t in batch["instruction_text"]]
        H2, _ = model.encode({**batch, "instruction_text": other}, "skip")
        assert not torch.allclose(H, H2), f"{family}: the instruction's words do not reach H"


@pytest.mark.slow
@pytest.mark.parametrize("family", FAMILIES)
def test_training_changes_what_the_mode_trains_and_the_run_reloads_bit_for_bit(demo, folders, family, tmp_path):
    for mode in ("frozen", "lora", "full"):
        r = recipe(demo, folders[family], f"model.vlm_train={mode}", "model.priors=none")
        ds = open_shards(r)
        cfg = policy_config(r, ds)
        torch.manual_seed(0)
        model = WorldPilotPolicy(cfg)
        before = vlm_weights(model)
        opt = optimizer(model, r)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
        batch = ds.__getitems__([0, 5, 40, 75])                 # one memorised batch
        g = torch.Generator().manual_seed(0)
        noise, u = torch.randn(4, cfg.horizon, cfg.action_dim, generator=g), torch.rand(4, generator=g)
        losses = []
        for _ in range(12):
            loss = model.loss(batch, noise, u)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        assert losses[-1] < 0.5 * losses[0], (family, mode, losses)
        changed = {k for k, v in vlm_weights(model).items() if k not in before or not torch.equal(v, before[k])}
        if mode == "frozen":
            assert changed == set(), (family, changed)
        elif mode == "lora":
            assert changed and all("lora_" in k for k in changed), (family, sorted(changed)[:5])
        else:
            assert any("lora_" not in k for k in changed), family

        run = tmp_path / f"run-{mode}"
        run.mkdir()
        (run / "policy_config.json").write_text(json.dumps(cfg.to_dict(), default=str))
        (run / "shards_manifest.json").write_text(ds.manifest.model_dump_json())
        ckpt = save_checkpoint(run, 12, model, None, opt, sched, {})
        with safe_open(ckpt / "model.safetensors", "pt") as f:
            saved = list(f.keys())
        vlm_keys = [k for k in saved if k.startswith("backbone.vlm.")]
        # the checkpoint holds what training changed; the rest is the recorded reference folder
        assert {"frozen": vlm_keys == [], "lora": vlm_keys and all("lora_" in k for k in vlm_keys),
                "full": len(vlm_keys) == len(before)}[mode], (mode, vlm_keys[:3])
        obs = {"agentview": np.asarray(batch["images"][0, 0]), "wrist": np.asarray(batch["images"][0, 1]),
               "state": np.zeros(cfg.state_dim, np.float32), "instruction": TASKS[0]}
        trained = Policy(model, ds.manifest).act(obs)
        reloaded = load_policy(run).act(obs)
        assert np.array_equal(trained, reloaded), (family, mode)
    # the run names the weights it used: the folder and its sha256; changed files are refused
    ref = json.loads((run / "policy_config.json").read_text())["backbone_weights"]
    assert ref["path"] == str(folders[family].resolve()) and len(ref["sha256"]) == 64
    moved = tmp_path / "moved"
    shutil.copytree(folders[family], moved)
    cfg_json = json.loads((run / "policy_config.json").read_text())
    cfg_json["backbone_weights"]["path"] = str(moved)
    (run / "policy_config.json").write_text(json.dumps(cfg_json))
    assert np.array_equal(load_policy(run).act(obs), reloaded)     # same bytes elsewhere: the same policy
    (moved / "config.json").write_text((moved / "config.json").read_text() + "\n")
    with pytest.raises(UserError, match="changed since the run was made"):
        load_policy(run)


def test_frozen_vlm_is_not_in_the_optimizer_and_lora_adds_only_adapters(demo, folders):
    r = recipe(demo, folders["smolvlm"], "model.vlm_train=frozen")
    frozen = WorldPilotPolicy(policy_config(r, open_shards(r)))
    counts = parameter_counts(frozen)
    assert counts["trainable"] == counts["total"] - counts["vlm"]
    in_opt = sum(p.numel() for g in optimizer(frozen, r).param_groups for p in g["params"])
    assert in_opt == counts["trainable"]
    r = recipe(demo, folders["smolvlm"], "model.vlm_train=lora", "model.vlm_lora_rank=2")
    lora = parameter_counts(WorldPilotPolicy(policy_config(r, open_shards(r))))
    assert 0 < lora["vlm"] - counts["vlm"] == lora["trainable"] - counts["trainable"]


def test_backbone_names_that_cannot_be_loaded_are_refused_clearly(demo, folders, tmp_path, monkeypatch):
    from huggingface_hub import constants
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    with pytest.raises(UserError, match=r"hf:nobody/no-such-vlm@v2: not in the Hugging Face cache.*"
                                        r"hf download nobody/no-such-vlm --revision v2"):
        policy_config(recipe(demo, "hf:nobody/no-such-vlm@v2"), open_shards(recipe(demo, folders["smolvlm"])))
    with pytest.raises(UserError, match="model.backbone: .*expected hf:OWNER/NAME"):
        recipe(demo, "hf:not-a-repo")
    with pytest.raises(UserError, match="not a model folder"):
        policy_config(recipe(demo, tmp_path / "nothing"), open_shards(recipe(demo, folders["smolvlm"])))
    with pytest.raises(UserError, match=r"model.vlm_layer 5: .* has 2 layers, expected -3..2"):
        r = recipe(demo, folders["smolvlm"], "model.vlm_layer=5")
        WorldPilotPolicy(policy_config(r, open_shards(r)))


@pytest.mark.slow
def test_wp_data_train_runs_the_vlm_recipe_and_serves_it(demo, folders, tmp_path):
    ds, cache, shards = demo
    run = tmp_path / "run"
    # the shipped recipe as it is (LoRA, bf16, gradient checkpointing), only smaller and local
    rc = main(["train", "--recipe", str(VLM_RECIPE), "--out", str(run), f"data.dataset={ds}", f"data.cache={cache}",
               f"data.shards={shards}", f"model.backbone={folders['smolvlm']}", *SMALL, "train.steps=4",
               "train.log_every=1", "train.ckpt_every=4"])
    assert rc == 0
    cfg = json.loads((run / "policy_config.json").read_text())
    assert cfg["spec"]["vlm_train"] == "lora" and cfg["spec"]["vlm_dtype"] == "bfloat16"
    assert cfg["backbone_weights"]["path"] == str(folders["smolvlm"].resolve())
    losses = [json.loads(l)["loss"] for l in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(losses) == 4 and np.isfinite(losses).all()
    policy = load_policy(run)          # no WAM: the priors dropped, as condition dropout trained
    rng = np.random.default_rng(0)
    obs = {"agentview": rng.integers(0, 255, (48, 48, 3), dtype=np.uint8),
           "wrist": rng.integers(0, 255, (48, 48, 3), dtype=np.uint8),
           "state": np.zeros(8, np.float32), "instruction": "reach the red target"}
    act = policy.act(obs)
    assert act.shape == (4, 7) and np.isfinite(act).all()
