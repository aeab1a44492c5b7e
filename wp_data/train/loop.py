"""The training loop, readable top to bottom: shards -> policy -> AdamW -> steps -> checkpoints.

Everything random in a step (which rows, the flow noise, tau, the condition-dropout draws)
is a pure function of (seed, step), drawn for the GLOBAL batch and sliced per rank. So a
resumed run repeats an uninterrupted one exactly, and DDP on N ranks sees the same global
batch as one process. Run folder:

    RUN/recipe.yaml  policy_config.json  shards_manifest.json  normalization.json
    RUN/checkpoints/step_0000100/{model,ema}.safetensors optimizer.pt trainer.pt
    RUN/checkpoints/latest.json   RUN/metrics.jsonl   RUN/tb/   RUN/eval.json
    RUN/recipe_changes.jsonl      (keys a `--resume --allow-change KEY` changed, at which step)

The shards are the shards stage's output (`wp-data shards build`); `wp-data train` runs it
first when they are missing. Launch: `wp-data train --recipe R --out RUN` (one process) or
`torchrun --nproc_per_node N -m wp_data.train.loop --recipe R --out RUN` (DDP: gloo on
CPU, nccl on GPU).
"""
from __future__ import annotations

import json
import os
import sys
import time
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from wp_data.core import outputs
from wp_data.core.errors import UserError
from wp_data.shards import ShardDataset
from wp_data.train.checkpoints import latest_checkpoint, load_checkpoint, save_checkpoint
from wp_data.train.data import build_recipe_shards, check_batch, open_shards, split_rows
from wp_data.train.distributed import Dist, StepSampler, reduce_mean, step_draws
from wp_data.train.optim import lr_factor, optimizer
from wp_data.train.policy import PolicyConfig, WorldPilotPolicy
from wp_data.train.recipe import Recipe, load_recipe
from wp_data.train.run_folder import MetricsLog, RUN_COMMAND, apply_changes, check_resume, prepare_run, record_changes


def policy_config(recipe: Recipe, ds: ShardDataset) -> PolicyConfig:
    m = ds.manifest
    if recipe.model.priors != "none" and m.latent_shape is None:
        raise UserError(f"shards {ds.path}: built without a prior cache, but model.priors={recipe.model.priors}; "
                        "pass data.cache (wp-data precompute) or model.priors=none")
    weights = None
    if recipe.model.backbone != "conv":     # the commit / sha256 the run trains on, recorded with it
        from wp_data.train.vlm import TOKENIZER_FILES, resolve_weights
        tokenizer = recipe.model.vla == "pi05"      # pi0.5's VLM comes with vla_init; only its tokenizer here
        weights = resolve_weights(recipe.model.backbone, *(("model.backbone (pi0.5's tokenizer)", TOKENIZER_FILES)
                                                           if tokenizer else ()))
    init = None
    if recipe.model.vla_init is not None:   # the pretrained policy it starts from, recorded the same way
        from wp_data.train.vlm import resolve_weights
        init = resolve_weights(recipe.model.vla_init, what="model.vla_init")
    return PolicyConfig(spec=recipe.model, image_size=m.image_size, n_views=len(m.views), state_dim=m.state_dim,
                        action_dim=m.action_dim, horizon=m.horizon, instruction_dim=m.instruction_dim,
                        latent_shape=m.latent_shape, trajectory_shape=m.trajectory_shape, backbone_weights=weights,
                        vla_init_weights=init)


def build_policy(cfg: PolicyConfig, ds: ShardDataset) -> torch.nn.Module:
    """The recipe's policy: ours, or a LeRobot VLA under the steering (`model.vla`, train/steered_vla.py)."""
    if cfg.spec.vla != "none":
        from wp_data.train.steered_vla import steered
        return steered(cfg, ds.manifest.views)
    return WorldPilotPolicy(cfg)


def noise_width(model: torch.nn.Module) -> int:
    """The width of the flow noise a policy takes: the data's action width, or a pretrained VLA's
    padded one (its max_action_dim; the padded dims carry noise, as in LeRobot's own training)."""
    return getattr(model, "noise_width", model.cfg.action_dim)


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


@torch.no_grad()
def heldout_mse(model: WorldPilotPolicy, ds: ShardDataset, rows: np.ndarray, mean_chunk: torch.Tensor,
                device: torch.device, batch: int = 64, seed: int = 0) -> dict:
    """Action MSE (normalised space, unpadded steps) of the policy vs predicting the mean chunk."""
    model.eval()
    g = torch.Generator().manual_seed(seed)
    se = base = n = 0.0
    for i in range(0, len(rows), batch):
        b = to_device(ds.__getitems__(rows[i:i + batch].tolist()), device)
        noise = torch.randn(len(b["actions"]), b["actions"].shape[1], noise_width(model), generator=g).to(device)
        pred = model.sample(b, noise=noise)
        mask = (~b["action_pad"])[..., None].expand_as(pred).float()
        se += float((((pred - b["actions"]) ** 2) * mask).sum())
        base += float((((mean_chunk.to(device) - b["actions"]) ** 2) * mask).sum())
        n += float(mask.sum())
    model.train()
    return {"heldout_mse": se / max(n, 1), "mean_action_mse": base / max(n, 1), "heldout_rows": int(len(rows))}


def mean_chunk(ds: ShardDataset, rows: np.ndarray) -> torch.Tensor:
    """Per-step, per-dim mean of the training action chunks (the mean-action baseline)."""
    total, count = None, 0
    for shard_i, shard in enumerate(ds.manifest.shards):
        start = shard_i * ds.manifest.rows_per_shard
        local = rows[(rows >= start) & (rows < start + shard.rows)] - start
        if len(local):
            a = np.asarray(ds._shard(shard_i)["actions"][np.sort(local)], np.float64)
            total = a.sum(0) if total is None else total + a.sum(0)
            count += len(local)
    return torch.tensor(total / max(count, 1), dtype=torch.float32)


def train(recipe: Recipe, out: Path, resume: bool = False, progress: bool = True,
          stop_after: int | None = None, overwrite: bool = False, allow_change: list[str] = ()) -> dict:
    """Train the policy on the recipe's shards (built already: `build_recipe_shards`); returns the
    last logged metrics plus the held-out evaluation. `stop_after` ends the process early at that
    step (checkpointed), as an interruption would. `resume` continues the run's latest checkpoint
    when the recipe matches the run's, but for the `allow_change` keys, which are applied and
    recorded. The run folder follows the output rule (`wp_data.core.outputs`); rank 0 holds its lock."""
    recipe.check_inputs()
    ds = open_shards(recipe)                    # check the data before anything is written
    check_batch(ds, split_rows(ds, recipe.data.val_episodes)[0], recipe, int(os.environ.get("WORLD_SIZE", "1")))
    out = Path(out)
    changes = {}
    if resume and latest_checkpoint(out) is not None:
        changes = check_resume(out, recipe, list(allow_change))
    if int(os.environ.get("RANK", "0")) != 0:
        return _train(recipe, out, ds, resume, progress, stop_after, changes)
    inputs = [p for p in (recipe.data.dataset, recipe.data.cache, recipe.data.shards) if p]
    with outputs.claim_output(out, RUN_COMMAND, inputs=inputs, overwrite=overwrite) as out:
        return _train(recipe, out, ds, resume, progress, stop_after, changes)


def _train(recipe: Recipe, out: Path, ds: ShardDataset, resume: bool, progress: bool, stop_after: int | None,
           changes: dict) -> dict:
    t = recipe.train
    dist = Dist.from_env()
    if dist.device.type == "cpu" and t.threads:
        torch.set_num_threads(t.threads)
    torch.manual_seed(t.seed)
    train_rows, val_rows = split_rows(ds, recipe.data.val_episodes)
    cfg = policy_config(recipe, ds)
    model = build_policy(cfg, ds).to(dist.device)
    ema = build_policy(cfg, ds).to(dist.device).requires_grad_(False) if t.ema_decay else None
    if ema is not None:
        ema.load_state_dict(model.state_dict())
    opt = optimizer(model, recipe)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, recipe))
    start, counters = 0, {"dropped": 0.0, "seen": 0.0}
    ckpt = latest_checkpoint(out) if resume else None
    if ckpt is not None:                        # loaded before the run folder is rewritten
        start, counters = load_checkpoint(ckpt, model, ema, opt, sched)
        apply_changes(opt, sched, recipe, start)
    if dist.main:   # the changes first: a kill between the two writes repeats the record, never loses it
        record_changes(out, start, changes)
        prepare_run(out, recipe, cfg, ds, resume)
    dist.barrier()
    net = model
    if dist.world > 1:
        unused = recipe.model.dropout_mode == "batch" and recipe.model.condition_dropout > 0
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[dist.device.index] if dist.device.type == "cuda" else None,
            find_unused_parameters=unused)
    sampler = StepSampler(train_rows, t.batch_size, dist, t.seed, start, t.steps)
    loader = torch.utils.data.DataLoader(ds, batch_sampler=sampler, collate_fn=ShardDataset.collate,
                                         num_workers=t.num_workers,
                                         pin_memory=dist.device.type == "cuda",
                                         persistent_workers=t.num_workers > 0)
    amp = torch.autocast("cuda", dtype=torch.bfloat16) if (t.amp and dist.device.type == "cuda") else nullcontext()
    logs = MetricsLog(out, start, dist.main)
    shape = (cfg.horizon, noise_width(model))
    bar = tqdm(total=t.steps, initial=start, desc="train", unit="step", disable=not (progress and dist.main),
               file=sys.stderr)
    last, wait_s, busy_s, tick = {}, 0.0, 0.0, time.perf_counter()
    it = iter(loader)
    stop = min(t.steps, stop_after or t.steps)
    for step in range(start, stop):
        batch = to_device(next(it), dist.device)
        now = time.perf_counter()
        wait_s += now - tick
        draws = step_draws(recipe, step, dist, shape)
        drop, rate = dropout_for(recipe, draws, dist.device)
        counters["dropped"] += rate
        counters["seen"] += 1
        with amp:
            loss = net(batch, draws["noise"].to(dist.device), draws["u"].to(dist.device), drop)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), t.grad_clip)
        check_finite(loss, grad_norm, batch, step, dist)   # before the step: no NaN reaches the weights
        opt.step()
        sched.step()
        if ema is not None:
            with torch.no_grad():
                for pe, pm in zip(ema.parameters(), model.parameters()):
                    pe.lerp_(pm, 1 - t.ema_decay)
        tick = time.perf_counter()
        busy_s += tick - now
        bar.update(1)
        done = step + 1
        if done % t.log_every == 0 or done == t.steps:
            last = {"step": done, "loss": reduce_mean(loss.detach(), dist), "lr": sched.get_last_lr()[0],
                    "grad_norm": float(grad_norm), "drop_rate": rate,
                    "drop_rate_realised": counters["dropped"] / counters["seen"],
                    "data_wait_frac": wait_s / max(wait_s + busy_s, 1e-9)}
            wait_s = busy_s = 0.0
            logs.write(last)
            bar.set_postfix(loss=f"{last['loss']:.4f}")
        if t.eval_every and done % t.eval_every == 0 and dist.main and len(val_rows):
            logs.write({"step": done, **heldout_mse(ema if ema is not None else model, ds, val_rows,
                                                     mean_chunk(ds, train_rows), dist.device, seed=t.seed)})
        if dist.main and (done % t.ckpt_every == 0 or done == stop):
            ckpt_dir = save_checkpoint(out, done, model, ema, opt, sched, counters)
            if hasattr(model, "save_lerobot"):    # a LeRobot VLA: also its pretrained-policy folder, as lerobot-train's
                (ema if ema is not None else model).save_lerobot(ckpt_dir / "pretrained_model", ds.manifest.normalization)
    bar.close()
    dist.barrier()
    result = dict(last)
    if dist.main and len(val_rows) and stop == t.steps:
        result.update(heldout_mse(ema if ema is not None else model, ds, val_rows, mean_chunk(ds, train_rows),
                                  dist.device, seed=t.seed))
        (out / "eval.json").write_text(json.dumps(result, indent=1))
    logs.close()
    return result


def check_finite(loss: torch.Tensor, grad_norm: torch.Tensor, batch: dict, step: int, dist: Dist) -> None:
    """A non-finite loss or gradient stops training (exit 1), naming the step and the batch's
    episodes, and which of them carry non-finite inputs. Every rank stops together."""
    bad = (~torch.isfinite(torch.stack([loss.detach().float(), grad_norm.detach().float()]))).any().float()
    if dist.world > 1:
        torch.distributed.all_reduce(bad, op=torch.distributed.ReduceOp.MAX)
    if not bad.item():
        return
    episodes = batch["episode_index"].cpu()
    poisoned = set()
    for k, v in batch.items():
        if torch.is_tensor(v) and v.is_floating_point():
            rows = ~torch.isfinite(v.reshape(len(v), -1)).all(dim=1).cpu()
            poisoned |= {f"{int(e)} ({k})" for e in episodes[rows]}
    raise UserError(f"train step {step}: loss {float(loss.detach()):.4g}, grad_norm {float(grad_norm):.4g} is not finite; "
                    f"batch episodes {sorted(set(episodes.tolist()))}"
                    + (f", non-finite inputs in episodes {sorted(poisoned)}" if poisoned else ""), exit_code=1)


def dropout_for(recipe: Recipe, draws: dict, device: torch.device) -> tuple[torch.Tensor | str | None, float]:
    """This step's WAM-condition dropout and its realised rate (fraction of samples dropped)."""
    m = recipe.model
    if m.priors == "none" or m.condition_dropout == 0:
        return None, 0.0
    if m.dropout_mode == "batch":
        return ("skip", 1.0) if draws["batch_drop"] else (None, 0.0)
    mask = draws["sample_drop"]
    return mask.to(device), float(mask.float().mean())


def train_recipe(recipe: str | Path, out: str | Path, overrides: list[str] = (), resume: bool = False,
                 overwrite: bool = False, allow_change: list[str] = ()) -> dict:
    """What `wp-data train` does: the shards stage when the recipe's shards are missing, then
    `train` on the recipe file with its `key=value` overrides."""
    r = load_recipe(recipe, list(overrides))
    r.check_inputs()
    build_recipe_shards(r)
    return train(r, Path(out), resume=resume, overwrite=overwrite, allow_change=list(allow_change))


def main(argv: list[str] | None = None) -> int:
    """Entry point for torchrun: `python -m wp_data.train.loop --recipe R --out RUN [k=v ...]`."""
    import argparse
    p = argparse.ArgumentParser(prog="wp_data.train.loop")
    p.add_argument("--recipe", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--allow-change", action="append", default=[], metavar="KEY")
    p.add_argument("overrides", nargs="*")
    a = p.parse_args(argv)
    try:
        train(load_recipe(a.recipe, a.overrides), Path(a.out), resume=a.resume, allow_change=a.allow_change)
    except UserError as e:
        print(f"train: error: {e}", file=sys.stderr)
        return e.exit_code
    finally:
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
