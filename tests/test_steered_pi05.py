"""World Pilot's steering on LeRobot's pi0.5, as a user runs it: start from a pretrained pi0.5
policy folder, train the pi0.5 recipe from shards, get a LeRobot pretrained-policy folder,
load it with LeRobot and with wp-data eval's adapter, act with the run.

What is shrunk, plainly: no pi0.5 smaller than 4.14B parameters can be built from LeRobot's
config classes, so this module runs inside `tiny_pi05_sizes()` (tests/support/vla_tiny.py), which
replaces LeRobot's variant table (`modeling_pi05.get_gemma_config`) and the SigLIP config that
`PaliGemmaWithExpertModel` builds with tiny ones. The production code path (wp_data/train/
steered_pi05.py, LeRobot's PI05Policy / PI05Pytorch / from_pretrained / processors) is the same;
LeRobot's own loader reads the saved folder inside the same shrink."""
from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from support.servers import serve_policy_in_thread
from support.train_synthetic import cached_demo
from support.vla_tiny import pi05_tokenizer, tiny_pi05, tiny_pi05_sizes
from support.vlm_tiny import eval_lift_once, fit
from wp_data.cli import main
from wp_data.core.errors import UserError
from wp_data.train.data import build_recipe_shards, open_shards
from wp_data.train.loop import build_policy, policy_config, train
from wp_data.train.recipe import load_recipe
from wp_data.wire.protocol import Client

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "train" / "libero_worldpilot_pi05.yaml"
SMALL = ["data.image_size=32", "data.horizon=4", "model.vlm_dtype=float32", "model.vlm_train=frozen",
         "model.vlm_gradient_checkpointing=false", "model.n_heads=2", "model.prior_hidden=32",
         "model.inference_steps=3", "train.batch_size=4", "train.warmup_steps=0", "train.lr=3e-3",
         "train.num_workers=0", "train.threads=1", "train.log_every=1"]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    with tiny_pi05_sizes():
        ds, cache = cached_demo(tmp_path_factory, name="frames-6", episodes=6, use_videos=False)
        base = tmp_path_factory.mktemp("pi05")
        tokenizer = pi05_tokenizer(base / "tokenizer")
        init = tiny_pi05(base / "pi05_base")
        args = [f"data.dataset={ds}", f"data.cache={cache}", f"data.shards={base / 'shards'}",
                f"model.backbone={tokenizer}", f"model.vla_init={init}", *SMALL]
        build_recipe_shards(load_recipe(RECIPE, args))
        yield args, init


def started(demo, *extra: str):
    args, _ = demo
    r = load_recipe(RECIPE, [*args, *extra])
    ds = open_shards(r)
    torch.manual_seed(0)
    return r, ds, build_policy(policy_config(r, ds), ds)


def test_the_run_starts_from_the_pretrained_pi05_and_its_loss_falls(demo):
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    _, init = demo
    r, ds, model = started(demo, "model.priors=latent")
    saved, ours = load_file(init / "model.safetensors"), model.policy.state_dict()
    assert saved.keys() < ours.keys() and all(torch.equal(ours[k], v) for k, v in saved.items())
    assert all(k.startswith("model.latent_steering.") for k in ours.keys() - saved.keys())
    batch = ds.__getitems__([0, 5, 40, 75])
    noise = torch.randn(4, 4, model.noise_width, generator=torch.Generator().manual_seed(1))
    base = PI05Policy.from_pretrained(init, config=copy.deepcopy(model.policy.config)).eval()   # LeRobot's, same settings
    model.eval()
    with torch.no_grad():
        theirs = base.model.sample_actions(*model._inputs(batch), noise=noise)[..., :7]
    assert torch.equal(model.sample(batch, noise=noise), theirs)       # the residual starts at zero
    model.train()
    losses = fit(model, r, batch, 12)
    assert losses[-1] < 0.5 * losses[0], losses
    assert not torch.equal(model.model.latent_steering.attn.out_proj.weight, torch.zeros_like(
        model.model.latent_steering.attn.out_proj.weight))


def test_null_tokens_reload_bit_for_bit_and_lerobot_loads_the_base(demo, tmp_path):
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    from wp_data.policies.lerobot import LeRobotPolicy
    from wp_data.train.steered_vla import steered_from_lerobot
    r, ds, model = started(demo)
    batch = ds.__getitems__([0, 5, 40, 75])
    fit(model, r, batch, 3)
    model.eval()
    noise = torch.randn(4, 4, model.noise_width, generator=torch.Generator().manual_seed(2))
    everyone = torch.ones(4, dtype=torch.bool)
    other = {**batch, "latents": batch["latents"].flip(0) + 1.0, "trajectory": batch["trajectory"].flip(0) + 1.0}
    no_wam = {k: v for k, v in batch.items() if k not in ("latents", "trajectory")}
    dropped, kept = model.sample(batch, drop=everyone, noise=noise), model.sample(batch, noise=noise)
    assert torch.equal(dropped, model.sample(other, drop=everyone, noise=noise))
    assert torch.equal(dropped, model.sample(no_wam, noise=noise))          # no WAM: the null tokens
    for key in ("latents", "trajectory"):                                   # each prior reaches the actions
        assert not torch.allclose(kept, model.sample({**batch, key: other[key]}, noise=noise)), key
    folder = model.save_lerobot(tmp_path / "pretrained_model", ds.manifest.normalization)
    reloaded = steered_from_lerobot(folder)
    for drop in (None, "skip"):
        assert torch.equal(model.sample(batch, drop=drop, noise=noise), reloaded.sample(batch, drop=drop, noise=noise))
    base = PI05Policy.from_pretrained(folder).eval()       # LeRobot's class and loader (strict): the base
    with torch.no_grad():
        theirs = base.model.sample_actions(*model._inputs(batch), noise=noise)[..., :7]
    assert torch.equal(theirs, model.sample(batch, drop="skip", noise=noise))
    # wp-data eval's adapter: LeRobot's saved processors (prompt, tokenizer, normalisation), null tokens
    norm = ds.manifest.normalization
    obs = {v: np.asarray(batch["images"][0, i]) for i, v in enumerate(ds.manifest.views)}
    state = np.float32(norm.state_offset) + batch["state"][0].numpy() * np.float32(norm.state_scale)
    adapter = LeRobotPolicy(folder)
    torch.manual_seed(3)                   # pi0.5 draws its noise from torch's RNG
    act = adapter.act({**obs, "state": state, "instruction": batch["instruction_text"][0]})
    torch.manual_seed(3)
    nulls = norm.unactions(model.sample({k: v[:1] for k, v in no_wam.items()})[0].numpy())
    assert act.shape == (4, 7) and np.allclose(act, nulls, atol=1e-4), np.abs(act - nulls).max()


def test_wp_data_train_runs_the_pi05_recipe_resumes_bit_exact_and_acts(demo, tmp_path):
    from wp_data.policies.checkpoint import load_policy
    args, init = demo
    args = [*args, "train.steps=4", "train.ckpt_every=2"]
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
    run = json.loads((tmp_path / "straight" / "policy_config.json").read_text())
    assert run["vla_init_weights"]["path"] == str(init) and run["backbone_weights"]["sha256"]
    folder = Path(str(step).format("straight")) / "pretrained_model"
    assert json.loads((folder / "config.json").read_text())["type"] == "pi05"
    obs = {"agentview": np.zeros((32, 32, 3), np.uint8), "wrist": np.zeros((32, 32, 3), np.uint8),
           "state": np.zeros(8, np.float32), "instruction": "reach the red target"}
    policy = load_policy(tmp_path / "straight")     # what wp-data eval --policy RUN loads
    act = policy.act(obs)
    policy.reset()
    assert act.shape == (4, 7) and np.isfinite(act).all() and np.array_equal(act, policy.act(obs))
    url = serve_policy_in_thread(str(tmp_path / "straight"), timeout=60)    # wp-data serve policy RUN
    with Client(url) as c:
        assert c.metadata["priors"] == "both" and not c.metadata["wam"]
        r = c.call({"type": "infer", "request_id": 1, "examples": [
            {"image": {"agentview": obs["agentview"], "wrist": obs["wrist"]}, "lang": obs["instruction"],
             "state": obs["state"]}]})
    assert r["ok"], r
    assert np.allclose(r["data"]["normalized_actions"][0], act, atol=1e-5)


@pytest.mark.slow
@pytest.mark.libero
@pytest.mark.mujoco
def test_wp_data_eval_drives_the_pi05_run_on_lift(demo, tmp_path):
    """Closed loop: `wp-data eval --policy RUN` on robosuite's Lift, in this process (the shrink holds)."""
    args, _ = demo
    run, out = tmp_path / "run", tmp_path / "eval"
    assert main(["train", "--recipe", str(RECIPE), "--out", str(run), *args, "train.steps=2"]) == 0
    eval_lift_once(run, out)


@pytest.mark.slow
def test_a_fresh_process_reads_the_pretrained_pi05_config(demo):
    """What `wp-data train` does first in its own process, before any pi0.5 is built: read
    model.vla_init's config.json (LeRobot registers its policy types only when its policies import)."""
    import subprocess
    import sys
    _, init = demo
    code = ("import sys; from wp_data.train.recipe import load_recipe; from wp_data.train.policy import PolicyConfig; "
            "from wp_data.train.steered_pi05 import pi05_config; "
            f"r = load_recipe({str(RECIPE)!r}, sys.argv[1:]); "
            "c = PolicyConfig(spec=r.model, image_size=32, n_views=2, state_dim=8, action_dim=7, horizon=4, "
            "instruction_dim=64); print(pi05_config(c, ['agentview', 'wrist']).max_action_dim)")
    out = subprocess.run([sys.executable, "-c", code, f"model.vla_init={init}", "model.vlm_dtype=float32"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip().splitlines()[-1] == "10", out.stderr[-2000:]


def test_the_recipes_own_settings_train_the_vlm_in_bfloat16_with_checkpointing(demo):
    """The recipe as written (vlm_train full, bfloat16, gradient checkpointing), tiny sizes aside."""
    r, ds, model = started(demo, "model.vlm_train=full", "model.vlm_dtype=bfloat16",
                           "model.vlm_gradient_checkpointing=true")
    vlm = model.policy.model.paligemma_with_expert.paligemma.model.language_model
    assert vlm.layers[0].self_attn.q_proj.weight.dtype == torch.bfloat16
    assert model.policy.model.gradient_checkpointing_enabled
    before = vlm.layers[0].self_attn.q_proj.weight.detach().clone()
    losses = fit(model, r, ds.__getitems__([0, 5, 40, 75]), 2)
    assert np.isfinite(losses).all() and not torch.equal(vlm.layers[0].self_attn.q_proj.weight, before)


def test_pi05_recipes_it_cannot_train_are_refused_by_name(demo, tmp_path):
    import shutil
    from safetensors.torch import save_file
    _, init = demo
    # LeRobot's PI05Policy.from_pretrained prints a failed load and returns random weights: ours refuses
    broken = shutil.copytree(init, tmp_path / "broken")
    weights = load_file(broken / "model.safetensors")
    weights["model.action_in_proj.weight"] = weights["model.action_in_proj.weight"][:, :5].contiguous()
    save_file(weights, broken / "model.safetensors")
    with pytest.raises(UserError, match="PI05Policy.from_pretrained loaded no weights .*size mismatch"):
        started(demo, f"model.vla_init={broken}")
    with pytest.raises(UserError, match="vla pi05 needs model.backbone, its tokenizer"):
        load_recipe(RECIPE, ["model.vla_init=null"])
    with pytest.raises(UserError, match="model.vla_init hf:nobody/pi05-not-cached: not in the Hugging Face cache"):
        started(demo, "model.vla_init=hf:nobody/pi05-not-cached")
    with pytest.raises(UserError, match="frozen .* or full"):
        started(demo, "model.vlm_train=lora")
