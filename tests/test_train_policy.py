"""The World Pilot policy: a step learns, the priors steer, condition dropout drops ~30%."""
from __future__ import annotations

import pytest
import torch

from wp_data.train.distributed import Dist, step_draws
from wp_data.train.policy import PolicyConfig, WorldPilotPolicy, sample_tau
from wp_data.train.recipe import ModelSpec, Recipe

torch.set_num_threads(1)   # faster than 2 on a shared 2-core machine
B, K, A = 8, 6, 7


def make(priors="both", **spec) -> WorldPilotPolicy:
    torch.manual_seed(0)
    cfg = PolicyConfig(spec=ModelSpec(d_model=32, n_heads=2, backbone_layers=1, head_layers=1, conv_channels=[8, 16],
                                      priors=priors, **spec),
                       image_size=16, n_views=2, state_dim=8, action_dim=A, horizon=K, instruction_dim=64,
                       latent_shape=[2, 4, 2, 2], trajectory_shape=[16, 7])
    return WorldPilotPolicy(cfg)


def batch(seed=0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"images": torch.randint(0, 255, (B, 2, 16, 16, 3), generator=g, dtype=torch.uint8),
            "state": torch.randn(B, 8, generator=g), "instruction": torch.randn(B, 64, generator=g),
            "actions": torch.rand(B, K, A, generator=g) * 2 - 1, "action_pad": torch.zeros(B, K, dtype=torch.bool),
            "latents": torch.randn(B, 2, 4, 2, 2, generator=g), "trajectory": torch.randn(B, 16, 7, generator=g)}


def test_one_step_reduces_the_loss_on_a_fixed_batch():
    model, b = make(), batch()
    noise, u = torch.randn(B * 4, K, A, generator=torch.Generator().manual_seed(1)), torch.rand(B * 4)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    before = model(b, noise, u)
    before.backward()
    opt.step()
    with torch.no_grad():
        after = model(b, noise, u)
    assert float(after) < float(before.detach())


@pytest.mark.parametrize("priors", ["both", "latent", "action", "none"])
def test_prior_ablations_build_and_sample(priors):
    model = make(priors)
    assert (model.latent_steering is not None) == (priors in ("both", "latent"))
    assert (model.action_steering is not None) == (priors in ("both", "action"))
    out = model.sample(batch())
    assert out.shape == (B, K, A) and torch.isfinite(out).all()


def test_the_four_ablation_variants_start_from_the_same_weights_where_their_shapes_agree():
    models = {p: make(p) for p in ("none", "latent", "action", "both")}
    weights = {p: m.state_dict() for p, m in models.items()}
    for name, w in weights["none"].items():          # backbone and flow head
        assert all(torch.equal(w, weights[p][name]) for p in ("latent", "action", "both")), name
    for pathway, variant in (("latent_steering", "latent"), ("action_steering", "action")):
        shared = [k for k in weights[variant] if k.startswith(pathway)]
        assert shared and all(torch.equal(weights[variant][k], weights["both"][k]) for k in shared)
    # and the RNG after building is where training's dropout and noise expect it, in every variant
    draws = []
    for p in models:
        make(p)
        draws.append(torch.rand(3))
    assert all(torch.equal(draws[0], d) for d in draws)


def test_priors_steer_the_actions_and_dropped_samples_ignore_them():
    model, b = make(), batch()
    noise = torch.randn(B, K, A)
    other = {**b, "latents": torch.randn_like(b["latents"]), "trajectory": torch.randn_like(b["trajectory"])}
    assert not torch.allclose(model.sample(b, noise=noise), model.sample(other, noise=noise))
    drop = torch.tensor([True, False] * (B // 2))
    a, c = model.sample(b, drop=drop, noise=noise), model.sample(other, drop=drop, noise=noise)
    assert torch.allclose(a[drop], c[drop], atol=1e-6)            # null tokens: the WAM's answer is unused
    assert not torch.allclose(a[~drop], c[~drop])
    # batch mode skips the priors: no cross-attention, the prior token is gone from the sequence
    H, prior = model.encode(b, "skip")
    assert prior is None and torch.allclose(H, model.backbone(b["images"], b["instruction"], b["state"]))


def test_padded_steps_do_not_count_in_the_loss():
    model, b = make(), batch()
    b["action_pad"][:, 3:] = True
    noise, u = torch.randn(B * 4, K, A), torch.rand(B * 4)
    changed = {**b, "actions": b["actions"].clone()}
    changed["actions"][:, 3:] += 5.0
    assert torch.allclose(model(b, noise, u), model(changed, noise, u))


@pytest.mark.parametrize("mode", ["sample", "batch"])
def test_condition_dropout_realises_about_30_percent(mode):
    from wp_data.train.loop import dropout_for
    recipe = Recipe.model_validate({"data": {"dataset": "x"}, "model": {"dropout_mode": mode},
                                    "train": {"batch_size": 16, "noise_draws": 1}})
    rates = [dropout_for(recipe, step_draws(recipe, s, Dist(), (K, A)), torch.device("cpu"))[1] for s in range(1500)]
    assert abs(sum(rates) / len(rates) - 0.3) < 0.03
    if mode == "batch":
        assert set(rates) == {0.0, 1.0}                # one coin per step, all samples together


def test_tau_follows_the_reference_beta_schedule():
    tau = sample_tau(torch.rand(200_000, generator=torch.Generator().manual_seed(0)))
    assert tau.min() >= -0.001 / 0.999 - 1e-6 and tau.max() <= 1   # the reference's range, as written
    # 1 - 0.999*tau ~ Beta(1.5, 1): mean 0.6 -> E[tau] = (0.999 - 0.6) / 0.999
    assert abs(float(tau.mean()) - 0.399 / 0.999) < 0.005


def test_trajectory_alignment_truncates_or_resamples():
    traj = torch.arange(16.0)[None, :, None].expand(1, 16, 7)
    assert make().action_steering.aligned(traj)[0, :, 0].tolist() == list(range(K))
    resampled = make(trajectory_align="resample").action_steering.aligned(traj)[0, :, 0]
    assert resampled[0] == 0 and resampled[-1] == 15 and len(resampled) == K


@pytest.mark.parametrize("name", ["tiny_cpu", "libero_worldpilot"])
def test_recipes_load_and_build(name):
    from pathlib import Path
    from wp_data.train.recipe import load_recipe
    r = load_recipe(Path(__file__).resolve().parents[1] / "train" / f"{name}.yaml")
    cfg = PolicyConfig(spec=r.model, image_size=r.data.image_size, n_views=2, state_dim=8, action_dim=7,
                       horizon=r.data.horizon, instruction_dim=64, latent_shape=[2, 16, 28, 28], trajectory_shape=[16, 7])
    with torch.device("meta"):                       # shapes only: the reference size needs no memory
        model = WorldPilotPolicy(cfg)
    assert sum(p.numel() for p in model.parameters()) > 0
    # every value the file writes is the value the loaded recipe holds (nothing dropped or defaulted)
    import yaml
    written = yaml.safe_load((Path(__file__).resolve().parents[1] / "train" / f"{name}.yaml").read_text())
    def held(value, got, where):
        if isinstance(value, dict):
            for k, v in value.items():
                held(v, got[k], f"{where}.{k}")
        else:
            assert (list(got) if isinstance(got, tuple) else got) == value, where
    held(written, r.model_dump(mode="json"), name)
    if name == "libero_worldpilot":
        t = r.train
        assert (r.data.horizon, r.data.image_size, t.batch_size, t.steps, t.lr, t.min_lr, t.betas, t.grad_clip) == \
            (10, 224, 8, 50_000, 1e-4, 1e-6, (0.9, 0.95), 1.0)
        assert r.model.condition_dropout == 0.3


def test_a_bad_override_is_one_clear_line(tmp_path, capsys):
    from pathlib import Path
    from wp_data.cli import main
    recipe = str(Path(__file__).resolve().parents[1] / "train" / "tiny_cpu.yaml")
    rc = main(["train", "--recipe", recipe, "--out", str(tmp_path / "run"), "train.stepz=3"])
    err = capsys.readouterr().err
    assert rc == 2 and "train.stepz" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
