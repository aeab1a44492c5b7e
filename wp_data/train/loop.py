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
import math
import os
import shutil
import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from wp_data.core import outputs
from wp_data.core.errors import UserError
from wp_data.train.policy import PolicyConfig, WorldPilotPolicy
from wp_data.train.checkpoints import latest_checkpoint, load_checkpoint, save_checkpoint
from wp_data.train.recipe import CHANGEABLE, Recipe, dump_recipe, load_recipe, recipe_changes
from wp_data.shards import ShardDataset, build_shards, verify_shards

RUN_COMMAND = "train"


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")

    @classmethod
    def from_env(cls) -> Dist:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
        device = torch.device(f"cuda:{local}") if torch.cuda.is_available() else torch.device("cpu")
        if world > 1 and not torch.distributed.is_initialized():
            if device.type == "cuda":
                torch.cuda.set_device(device)
            torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
        return cls(rank, world, device)

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            torch.distributed.barrier()


class StepSampler:
    """Batches as a pure function of the step: a seeded permutation per epoch of the
    training rows, cut into global batches; each rank takes its slice. Resume = start step."""

    def __init__(self, rows: np.ndarray, batch: int, dist: Dist, seed: int, start: int, stop: int):
        self.rows, self.batch, self.dist, self.seed = np.asarray(rows), batch, dist, seed
        self.start, self.stop = start, stop
        self.global_batch = batch * dist.world
        self.per_epoch = len(self.rows) // self.global_batch
        if self.per_epoch == 0:
            raise UserError(f"{len(self.rows)} training rows cannot fill one global batch of {self.global_batch}")
        self._epoch, self._perm = -1, None

    def batch_at(self, step: int) -> list[int]:
        epoch, b = divmod(step, self.per_epoch)
        if epoch != self._epoch:
            g = torch.Generator().manual_seed(self.seed * 7919 + epoch)
            self._epoch, self._perm = epoch, self.rows[torch.randperm(len(self.rows), generator=g).numpy()]
        rows = self._perm[b * self.global_batch:(b + 1) * self.global_batch]
        return rows[self.dist.rank * self.batch:(self.dist.rank + 1) * self.batch].tolist()

    def __iter__(self):
        return (self.batch_at(s) for s in range(self.start, self.stop))

    def __len__(self) -> int:
        return self.stop - self.start


def step_draws(recipe: Recipe, step: int, dist: Dist, shape: tuple[int, int]) -> dict:
    """Noise, tau uniforms and dropout draws for one step's global batch, this rank's slice."""
    t, m = recipe.train, recipe.model
    g = torch.Generator().manual_seed(t.seed * 1_000_003 + step)
    G, R, B = t.batch_size * dist.world, t.noise_draws, t.batch_size
    noise = torch.randn(G * R, *shape, generator=g)
    u = torch.rand(G * R, generator=g)
    sample_drop = torch.rand(G, generator=g) < m.condition_dropout
    batch_drop = bool(torch.rand((), generator=g) < m.condition_dropout)     # one coin, all ranks
    lo = dist.rank * B
    return {"noise": noise[lo * R:(lo + B) * R], "u": u[lo * R:(lo + B) * R],
            "sample_drop": sample_drop[lo:lo + B], "batch_drop": batch_drop}


def optimizer(model: torch.nn.Module, recipe: Recipe) -> torch.optim.AdamW:
    """AdamW; norms, biases and learned tokens (1-D) get no weight decay."""
    t = recipe.train
    params = [p for p in model.parameters() if p.requires_grad]    # a frozen VLM's weights take no step
    decay = [p for p in params if p.ndim >= 2]
    no_decay = [p for p in params if p.ndim < 2]
    return torch.optim.AdamW([{"params": decay, "weight_decay": t.weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=t.lr, betas=t.betas, fused=True)


def lr_factor(step: int, recipe: Recipe) -> float:
    """Linear warmup, then cosine from lr to min_lr at the last step."""
    t = recipe.train
    if step < t.warmup_steps:
        return (step + 1) / t.warmup_steps
    progress = (step - t.warmup_steps) / max(1, t.steps - t.warmup_steps)
    floor = t.min_lr / t.lr
    return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def policy_config(recipe: Recipe, ds: ShardDataset) -> PolicyConfig:
    m = ds.manifest
    if recipe.model.priors != "none" and m.latent_shape is None:
        raise UserError(f"shards {ds.path}: built without a prior cache, but model.priors={recipe.model.priors}; "
                        "pass data.cache (wp-data precompute) or model.priors=none")
    weights = None
    if recipe.model.backbone != "conv":     # the commit / sha256 the run trains on, recorded with it
        from wp_data.train.vlm import resolve_weights
        weights = resolve_weights(recipe.model.backbone)
    return PolicyConfig(spec=recipe.model, image_size=m.image_size, n_views=len(m.views), state_dim=m.state_dim,
                        action_dim=m.action_dim, horizon=m.horizon, instruction_dim=m.instruction_dim,
                        latent_shape=m.latent_shape, trajectory_shape=m.trajectory_shape, backbone_weights=weights)


def build_policy(cfg: PolicyConfig, ds: ShardDataset) -> torch.nn.Module:
    """The recipe's policy: ours, or a LeRobot VLA under the steering (`model.vla`, train/steered_vla.py)."""
    if cfg.spec.vla == "smolvla":
        from wp_data.train.steered_vla import SteeredSmolVLA
        return SteeredSmolVLA(cfg, ds.manifest.views)
    return WorldPilotPolicy(cfg)


def shards_build_line(recipe: Recipe) -> str:
    """The `wp-data shards build` command that makes the recipe's shards."""
    d = recipe.data
    line = f"wp-data shards build {d.dataset or 'DATASET'}"
    if d.cache is not None:
        line += f" --cache {d.cache}"
    line += f" --out {d.shards_path()} --image-size {d.image_size} --horizon {d.horizon}"
    if d.views:
        line += f" --views {','.join(d.views)}"
    if d.rows_per_shard != 1024:
        line += f" --rows-per-shard {d.rows_per_shard}"
    if d.normalization.mode != "minmax":
        line += f" --norm {d.normalization.mode}"
    return line


def build_recipe_shards(recipe: Recipe) -> Path:
    """The shards stage for a recipe, run by `wp-data train` and the pipelines before training
    when the recipe's shards folder has no manifest yet; training itself only reads shards."""
    d = recipe.data
    path = d.shards_path()
    if not (path / "manifest.json").exists():
        build_shards(d.dataset, path, cache=d.cache, image_size=d.image_size, horizon=d.horizon,
                     views=d.views, norm=d.normalization, rows_per_shard=d.rows_per_shard)
    return path


def open_shards(recipe: Recipe) -> ShardDataset:
    """The recipe's shards, checked against what the recipe wants; missing shards are refused."""
    d = recipe.data
    path = d.shards_path()
    if not (path / "manifest.json").exists():
        raise UserError(f"shards {path}: not built (no manifest.json); build them first: {shards_build_line(recipe)}")
    # the recipe's views, any of the shards' (None: all); the task words for a VLM backbone
    ds = ShardDataset(path, views=d.views, text=recipe.model.backbone != "conv")
    if d.verify_checksums and (bad := verify_shards(path)):
        raise UserError(f"shards {path}: sha256 mismatch in {', '.join(bad[:3])}"
                        f"{' and more' if len(bad) > 3 else ''}; rebuild them (wp-data shards build)")
    if ds.manifest.horizon != d.horizon or ds.manifest.image_size != d.image_size:
        raise UserError(f"shards {path}: built for K={ds.manifest.horizon}, {ds.manifest.image_size}px; the recipe "
                        f"wants K={d.horizon}, {d.image_size}px (point data.shards elsewhere)")
    check_normalization(ds, recipe)
    return ds


def check_normalization(ds: ShardDataset, recipe: Recipe) -> None:
    """Built shards carry their normalisation; a recipe asking for another one (a mode, or an
    action_skip the shards lack or that names a dim out of range) is refused, never ignored."""
    want, m = recipe.data.normalization, ds.manifest
    have = m.normalization
    if bad := [i for i in want.action_skip or [] if not 0 <= i < m.action_dim]:
        raise UserError(f"recipe data.normalization.action_skip {bad} out of range: the shards' action has "
                        f"{m.action_dim} dims ({', '.join(m.action_names or [])}) ({ds.path})")
    skip_differs = want.action_skip is not None and have.action_skip is not None and \
        sorted(want.action_skip) != sorted(have.action_skip)
    if want.mode != have.mode or skip_differs:
        raise UserError(f"shards {ds.path}: normalised {have.mode} with action dims {have.action_skip} unscaled; "
                        f"the recipe wants {want.mode} with {want.action_skip} (rebuild the shards, or leave "
                        "data.normalization at the shards')")


def check_batch(ds: ShardDataset, train_rows: np.ndarray, recipe: Recipe, world: int) -> None:
    """Refuse, before the run folder is written, when the data cannot fill one global batch."""
    n, per_device = len(train_rows), recipe.train.batch_size
    if n >= per_device * world:
        return
    episodes, held = len(ds.manifest.episodes), recipe.data.val_episodes
    fit = 1 << max(0, (n // world).bit_length() - 1)       # the largest power of two that fits
    fixes = [f"train.batch_size={fit}"] if n >= world else []
    if held:
        fixes.append(f"data.val_episodes=0 (now {held} of {episodes} episodes are held out)")
    raise UserError(f"shards {ds.path}: {n} training rows cannot fill one global batch of {per_device * world} "
                    f"({per_device} per device x {world}); pass {' or '.join(fixes) or 'more data'}")


def split_rows(ds: ShardDataset, val_episodes: int) -> tuple[np.ndarray, np.ndarray]:
    eps = [e.episode_index for e in ds.manifest.episodes]
    held = eps[len(eps) - val_episodes:] if val_episodes else []
    return ds.episode_rows([e for e in eps if e not in held]), ds.episode_rows(held)


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


# ---------------------------------------------------------------- evaluation

@torch.no_grad()
def heldout_mse(model: WorldPilotPolicy, ds: ShardDataset, rows: np.ndarray, mean_chunk: torch.Tensor,
                device: torch.device, batch: int = 64, seed: int = 0) -> dict:
    """Action MSE (normalised space, unpadded steps) of the policy vs predicting the mean chunk."""
    model.eval()
    g = torch.Generator().manual_seed(seed)
    se = base = n = 0.0
    for i in range(0, len(rows), batch):
        b = to_device(ds.__getitems__(rows[i:i + batch].tolist()), device)
        noise = torch.randn(len(b["actions"]), *b["actions"].shape[1:], generator=g).to(device)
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


# ---------------------------------------------------------------- the loop

def check_resume(out: Path, recipe: Recipe, allow_change: list[str]) -> dict[str, tuple[object, object]]:
    """Before anything is written: the resumed run's recipe must equal the one it was trained
    with, except for the keys the user allows to change (from CHANGEABLE). Returns those changes."""
    try:
        trained = load_recipe(out / "recipe.yaml", this_machine=False)   # it may have trained elsewhere
    except UserError as e:
        raise UserError(f"run {out}: cannot resume, its recipe.yaml does not load ({e})") from None
    if bad := sorted(set(allow_change) - set(CHANGEABLE)):
        raise UserError(f"--allow-change {', '.join(bad)}: a resumed run can change only {', '.join(CHANGEABLE)}")
    changes = recipe_changes(trained, recipe)
    if refused := {k: v for k, v in changes.items() if k not in allow_change}:
        listed = "; ".join(f"{k}: {old!r} -> {new!r}" for k, (old, new) in refused.items())
        allowed = [k for k in refused if k in CHANGEABLE]
        hint = (f"; to apply them pass --allow-change {' --allow-change '.join(allowed)}" if allowed else "")
        fixed = [k for k in refused if k not in CHANGEABLE]
        raise UserError(f"run {out}: the recipe differs from the one it was trained with ({listed})"
                        + (f"; {', '.join(fixed)} cannot change in a resumed run: train a new --out" if fixed else "")
                        + hint)
    return changes


def prepare_run(out: Path, recipe: Recipe, cfg: PolicyConfig, ds: ShardDataset, resume: bool) -> None:
    if out.exists() and latest_checkpoint(out) and not resume:
        raise UserError(f"run {out}: already has checkpoints; pass --resume or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    outputs.mark_output(out, RUN_COMMAND)
    # each file whole or not at all: a kill while recipe.yaml was rewritten left half of it,
    # which loads with defaults for the rest, and --resume then refused the run's own recipe
    with outputs.staged_file(out / "recipe.yaml") as tmp:
        dump_recipe(recipe, tmp)
    outputs.write_text(out / "policy_config.json", json.dumps(cfg.to_dict(), indent=1, default=str))
    # the manifest with the views the policy takes (the recipe's, when it names some of the shards')
    outputs.write_text(out / "shards_manifest.json", ds.manifest.model_dump_json(indent=1))
    outputs.write_text(out / "normalization.json", ds.manifest.normalization.model_dump_json(indent=1))


def record_changes(out: Path, step: int, changes: dict[str, tuple[object, object]]) -> None:
    """Append the recipe keys a resume changed to RUN/recipe_changes.jsonl (recipe.yaml holds the new values)."""
    if changes:
        with open(out / "recipe_changes.jsonl", "a") as f:
            f.write(json.dumps({"step": step, "changes": {k: {"old": o, "new": n} for k, (o, n) in changes.items()}})
                    + "\n")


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
    shape = (cfg.horizon, cfg.action_dim)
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


def apply_changes(opt: torch.optim.Optimizer, sched, recipe: Recipe, step: int) -> None:
    """After loading a checkpoint: the recipe's hyperparameters win over the saved ones (they
    equal them unless `--allow-change` let one change)."""
    t = recipe.train
    sched.base_lrs = [t.lr for _ in opt.param_groups]
    for group, lr in zip(opt.param_groups, sched.base_lrs):
        group["lr"] = lr * lr_factor(step, recipe)
    opt.param_groups[0]["weight_decay"] = t.weight_decay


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


def reduce_mean(x: torch.Tensor, dist: Dist) -> float:
    if dist.world > 1:
        x = x.clone()
        torch.distributed.all_reduce(x)
        x /= dist.world
    return float(x)


class MetricsLog:
    """metrics.jsonl + TensorBoard, rank 0 only; a resumed run drops rows past its checkpoint."""

    def __init__(self, out: Path, start: int, enabled: bool):
        self.enabled, self.path = enabled, out / "metrics.jsonl"
        if not enabled:
            return
        if self.path.exists():
            keep = [l for l in self.path.read_text().splitlines() if l and json.loads(l)["step"] <= start]
            self.path.write_text("".join(l + "\n" for l in keep))
        from torch.utils.tensorboard import SummaryWriter
        self.tb = SummaryWriter(str(out / "tb"), purge_step=start + 1 if start else None)

    def write(self, row: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")
        for k, v in row.items():
            if k != "step" and isinstance(v, (int, float)):
                self.tb.add_scalar(k, v, row["step"])

    def close(self) -> None:
        if self.enabled:
            self.tb.close()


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
