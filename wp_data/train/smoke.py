"""`wp-data train --smoke`: the checklist a lab runs before it launches a long job.

Each check is a function returning a one-line detail or raising; the table shows PASS/FAIL
per check, and a failed check skips the ones that depend on it. The loss check runs the
real training loop for a few hundred steps into RUN/smoke and compares the first and last
tenth of its losses.
"""
from __future__ import annotations

import json
import math
import shutil
import sys
import tempfile
import traceback
from pathlib import Path

import torch

from wp_data.core.errors import UserError
from wp_data.train.recipe import Recipe, load_recipe


def run_smoke(recipe_path: Path, overrides: list[str], out: Path | None, steps: int = 200,
              file=None) -> bool:
    """Print the checklist; True when every check passed. The loss check trains into OUT/smoke,
    or into a temporary folder (removed afterwards) when `out` is None."""
    if out is None:
        with tempfile.TemporaryDirectory(prefix="wp_smoke_") as tmp:
            return run_smoke(recipe_path, overrides, Path(tmp), steps, file)
    file = file or sys.stdout
    state: dict = {}
    checks = [
        ("recipe valid", lambda: _recipe(state, recipe_path, overrides)),
        ("package and backbone load", lambda: _backbone(state)),
        ("dataset readable", lambda: _dataset(state)),
        ("cache readable and matching", lambda: _cache(state)),
        ("shards built and checksummed", lambda: _shards(state)),
        ("first batch shapes", lambda: _first_batch(state)),
        ("forward pass finite", lambda: _forward(state)),
        (f"loss falls over {steps} steps", lambda: _loss_falls(state, out, steps)),
    ]
    rows, ok = [], True
    for name, check in checks:
        if not ok:
            rows.append((name, "SKIP", "an earlier check failed"))
            continue
        try:
            rows.append((name, "PASS", check()))
        except UserError as e:
            rows.append((name, "FAIL", str(e)))
            ok = False
        except Exception as e:     # a smoke test reports, it does not crash
            rows.append((name, "FAIL", f"{type(e).__name__}: {e} ({traceback.extract_tb(e.__traceback__)[-1].name})"))
            ok = False
    width = max(len(r[0]) for r in rows)
    print(f"{'check':<{width}}  result  detail", file=file)
    for name, status, detail in rows:
        print(f"{name:<{width}}  {status:<6}  {detail}", file=file)
    return ok


def _recipe(state: dict, path: Path, overrides: list[str]) -> str:
    recipe: Recipe = load_recipe(path, overrides)
    recipe.check_inputs()
    state["recipe"] = recipe
    return f"{path}: {recipe.train.steps} steps, batch {recipe.train.batch_size}, priors {recipe.model.priors}"


def _backbone(state: dict) -> str:
    # the image encoder only: the rest of the policy takes its sizes from the shards (checked
    # by the forward pass), so nothing here assumes a robot
    from wp_data.train.policy import ConvEncoder
    r = state["recipe"]
    n = sum(p.numel() for p in ConvEncoder(r.data.image_size, r.model.conv_channels, r.model.d_model).parameters())
    return f"torch {torch.__version__}, conv image encoder {n / 1e6:.2f}M params per view"


def _dataset(state: dict) -> str:
    from wp_data.lerobot.reader import DatasetReader
    if state["recipe"].data.dataset is None:
        return "no dataset named (data.shards carries the rows)"
    r = DatasetReader(state["recipe"].data.dataset)
    return (f"{len(r.episodes)} episodes, {r.total_frames} frames, {len(r.tasks)} tasks, "
            f"stats for {len(r.stats or {})} keys")


def _cache(state: dict) -> str:
    d = state["recipe"].data
    if d.cache is None:
        if state["recipe"].model.priors != "none":
            raise UserError(f"model.priors={state['recipe'].model.priors} needs data.cache")
        return "no cache (model.priors=none)"
    from wp_data.cache.prior_cache import PriorCache
    pc = PriorCache.open(d.cache)
    if d.dataset is None:
        return f"{len(pc)} rows from {pc.manifest['wam']['name']} (no dataset named to match)"
    pc.check_dataset(d.dataset)
    return f"{len(pc)} rows from {pc.manifest['wam']['name']}, fingerprint matches"


def _shards(state: dict) -> str:
    from wp_data.train.data import build_recipe_shards, open_shards
    from wp_data.shards import verify_shards
    build_recipe_shards(state["recipe"])
    ds = open_shards(state["recipe"])
    bad = verify_shards(ds.path)
    if bad:
        raise UserError(f"{len(bad)} shard files fail their sha256, e.g. {bad[0]}")
    state["ds"] = ds
    return f"{ds.path}: {len(ds)} rows in {len(ds.manifest.shards)} shards"


def _first_batch(state: dict) -> str:
    r, ds = state["recipe"], state["ds"]
    m = ds.manifest
    batch = torch.utils.data.default_collate([ds[i] for i in range(min(len(ds), r.train.batch_size))])
    B, S, K = len(batch["state"]), m.image_size, m.horizon
    want = {"images": (B, len(m.views), S, S, 3), "instruction": (B, m.instruction_dim),
            "state": (B, m.state_dim), "actions": (B, K, m.action_dim), "action_pad": (B, K)}
    if m.latent_shape:
        want["latents"] = (B, *m.latent_shape)
        want["trajectory"] = (B, *m.trajectory_shape)
    bad = {k: tuple(batch[k].shape) for k, v in want.items() if tuple(batch[k].shape) != v}
    if bad or batch["images"].dtype != torch.uint8:
        raise UserError(f"unexpected shapes {bad} (want {want}), images {batch['images'].dtype}")
    state["batch"] = batch
    return ", ".join(f"{k} {list(v)}" for k, v in want.items())


def _forward(state: dict) -> str:
    from wp_data.train.loop import policy_config
    from wp_data.train.policy import WorldPilotPolicy
    r, batch = state["recipe"], state["batch"]
    model = WorldPilotPolicy(policy_config(r, state["ds"]))
    R, (K, A) = r.train.noise_draws, batch["actions"].shape[1:]
    B = len(batch["state"])
    with torch.no_grad():
        loss = model(batch, torch.randn(B * R, K, A), torch.rand(B * R))
    if not math.isfinite(float(loss)):
        raise UserError(f"loss is {float(loss)}")
    actions = model.sample(batch)
    if not torch.isfinite(actions).all():
        raise UserError("sampled actions are not finite")
    params = sum(p.numel() for p in model.parameters())
    return f"{params / 1e6:.2f}M params, loss {float(loss):.4f}, sampled actions {list(actions.shape)} finite"


def _loss_falls(state: dict, out: Path, steps: int) -> str:
    from wp_data.train.loop import train
    r: Recipe = state["recipe"].model_copy(deep=True)
    r.train.steps, r.train.log_every, r.train.ckpt_every, r.train.eval_every = steps, 1, steps, 0
    r.train.warmup_steps = min(r.train.warmup_steps, steps // 10)
    run = Path(out) / "smoke"
    shutil.rmtree(run, ignore_errors=True)
    train(r, run, progress=True)
    losses = [json.loads(l)["loss"] for l in (run / "metrics.jsonl").read_text().splitlines()]
    n = max(1, len(losses) // 10)
    first, last = sum(losses[:n]) / n, sum(losses[-n:]) / n
    if not last < first:
        raise UserError(f"loss did not fall: first {n} steps {first:.4f}, last {n} {last:.4f}")
    return f"loss {first:.4f} -> {last:.4f} (mean of first/last {n} steps)"
