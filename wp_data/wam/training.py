"""`wp-data wam train`: fit the tiny WAM on one or several LeRobot datasets.

Every frame t of an episode is a sample: the images now, the instruction and proprio,
and as targets the latent of the frame at t + horizon (clamped at the episode's end),
the action chunk a[t : t + horizon] (padded with the last action) in the WAM's [-1, 1]
space, and the episode progress t / (T - 1) as value. Held-out episodes measure the model
against the trivial baselines: copying the current latent, and the mean training chunk.
The WAM's views are the dataset's cameras unless --view names them (`wam_views`); the dataset
key of each is recorded in the WAM's config, and precompute reuses it.
"""
from __future__ import annotations

import logging
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from wp_data.core import outputs
from wp_data.core.errors import UserError, check_range
from wp_data.lerobot.features import gripper_dims, vector_dim
from wp_data.lerobot.open import open_dataset
from wp_data.lerobot.reader import DatasetReader
from wp_data.wam.interface import WAM_VIEWS, WamBatch, normalise_actions
from wp_data.wam.live import IMAGE_PREFIX
from wp_data.wam.tiny import TinyWam, TinyWamConfig, TinyWamNet, preprocess

COMMAND = "wam train"

log = logging.getLogger(__name__)


@dataclass
class TrainOptions:
    steps: int = 1500
    batch_size: int = 64
    lr: float = 2e-3
    holdout: float = 0.2
    seed: int = 0
    threads: int = 1
    state_key: str = "observation.state"
    action_key: str = "action"
    proprio: bool = True           # condition on the state (of whatever size the dataset has)

    def __post_init__(self) -> None:
        check_range("wam train steps", self.steps, 1)
        check_range("wam train batch size", self.batch_size, 1)
        # more torch threads than CPUs only thrash (10000 threads on 2 cores: load 29, no progress)
        check_range("wam train threads", self.threads, 1, os.cpu_count() or 1)


@dataclass
class Episodes:
    """All frames of the training datasets, preprocessed once."""
    images: torch.Tensor          # [N, V, 3, S, S]
    instructions: list[str]
    proprio: np.ndarray           # [N, D]
    actions: np.ndarray           # [N, A] raw
    episode: np.ndarray           # [N] running episode number over all datasets
    future: np.ndarray            # [N] row of the frame `horizon` ahead (clamped)
    chunk_rows: np.ndarray        # [N, H] rows of a[t : t + H] (padded with the last)
    value: np.ndarray             # [N]


def load_episodes(datasets: list[str], cfg: TinyWamConfig, views: dict[str, str] | None,
                  opts: TrainOptions) -> Episodes:
    images, texts, proprio, actions, episode, future, chunk, value = [], [], [], [], [], [], [], []
    row, ep_no = 0, 0
    readers = [open_dataset(d) for d in datasets]     # verified: swapped cameras, NaN rows refused
    fit_embodiment(cfg, readers, opts)
    cfg.view_keys = wam_views(readers[0], views)
    cfg.views = list(cfg.view_keys)
    total = sum(len(r.episodes) for r in readers)
    with tqdm(total=total, desc="decode episodes", unit="ep", file=sys.stderr) as bar:
        for reader in readers:
            keys = reader.view_keys(cfg.view_keys, cfg.views)   # every dataset has the first one's cameras
            for ep in reader.episodes:
                n = reader.length(ep)
                images.append(torch.stack([preprocess(reader.frames(ep, keys[v]), cfg.image_size)
                                           for v in cfg.views], dim=1))
                texts += [reader.task(ep)] * n
                if cfg.proprio_dim:
                    proprio.append(finite_vectors(reader, ep, opts.state_key))
                actions.append(finite_vectors(reader, ep, opts.action_key))
                t = np.arange(n)
                episode.append(np.full(n, ep_no))
                future.append(row + np.minimum(t + cfg.horizon, n - 1))
                chunk.append(row + np.minimum(t[:, None] + np.arange(cfg.horizon), n - 1))
                value.append(t / max(n - 1, 1))
                row, ep_no = row + n, ep_no + 1
                bar.update()
    if ep_no < 2:
        raise UserError(f"{datasets}: need at least 2 episodes (one is held out), found {ep_no}")
    acts = np.concatenate(actions)
    if acts.shape[1] != cfg.action_dim:
        raise UserError(f"{datasets[0]}: {opts.action_key} has {acts.shape[1]} dims, the WAM is set to {cfg.action_dim}")
    prop = np.concatenate(proprio) if proprio else np.zeros((row, 0), np.float32)
    if cfg.proprio_dim and prop.shape[1] != cfg.proprio_dim:
        raise UserError(f"{datasets[0]}: {opts.state_key} has {prop.shape[1]} dims, expected {cfg.proprio_dim}")
    return Episodes(torch.cat(images), texts, prop, acts, np.concatenate(episode), np.concatenate(future),
                    np.concatenate(chunk), np.concatenate(value).astype(np.float32))


def wam_views(reader: DatasetReader, mapping: dict[str, str] | None) -> dict[str, str]:
    """WAM view -> dataset image key, in the WAM's view order. Given (--view): those views,
    each named key checked (only Cosmos views named: both Cosmos views, the other by its usual
    name). Else every camera of the dataset, in its order, named by camera; a dataset whose
    cameras are exactly the Cosmos pair (agentview/image + wrist) keeps the Cosmos names and
    order, which `serve wam` speaks."""
    if mapping:
        views = WAM_VIEWS if set(mapping) <= set(WAM_VIEWS) else list(mapping)
        return reader.view_keys(mapping, views)
    cams = [k for k in reader.video_keys + reader.image_keys if k.startswith(IMAGE_PREFIX)]
    if not cams:
        raise UserError(f"{reader.root}: no camera feature ({IMAGE_PREFIX}<name>) for the WAM to see")
    try:
        cosmos = reader.view_keys(None, WAM_VIEWS)
    except UserError:
        cosmos = {}
    if sorted(cosmos.values()) == sorted(cams):
        return cosmos
    return {k[len(IMAGE_PREFIX):]: k for k in cams}


def fit_embodiment(cfg: TinyWamConfig, readers: list[DatasetReader], opts: TrainOptions) -> None:
    """The WAM's action and proprio sizes, from the datasets' features (set ones must match):
    a 7-D arm, a 14-D bimanual rig or a mobile base train the same way."""
    if not opts.proprio:
        cfg.proprio_dim = None
    for reader in readers:
        for field, key in (("action_dim", opts.action_key), ("proprio_dim", opts.state_key)):
            if field == "proprio_dim" and not opts.proprio:
                continue
            dim = vector_dim(reader.features, key)
            if getattr(cfg, field) is None:
                setattr(cfg, field, dim)
            elif getattr(cfg, field) != dim:
                raise UserError(f"{reader.root}: {key} has {dim} dims, the WAM is set to {getattr(cfg, field)} "
                                f"(from {readers[0].root} or its config); train on datasets of one embodiment")


def finite_vectors(reader: DatasetReader, ep: int, key: str) -> np.ndarray:
    """`key` of episode `ep`; NaN or Inf refused, naming episode and frame (it would poison
    the WAM's normalisation and every latent it later writes)."""
    v = reader.vectors(ep, key)
    bad = ~np.isfinite(v)
    if bad.any():
        frames = np.flatnonzero(bad.any(axis=tuple(range(1, v.ndim))))
        raise UserError(f"{reader.root}: episode {ep} {key}: {int(bad.sum())} non-finite values (NaN/Inf) in "
                        f"{len(frames)} frames, first at frame {int(frames[0])} ({v[frames[0]].tolist()})")
    return v


def action_normalisation(actions: np.ndarray, gripper: list[int] | None = None) -> dict:
    """Min-max per dim; gripper dims stay unscaled: those the dataset's feature names call
    gripper (when already within [-1, 1]), else (no name says so) dims that only take
    values in {-1, 0, 1}."""
    if gripper:
        unscaled = [i for i in sorted(gripper) if np.abs(actions[:, i]).max() <= 1.0]
        why = "feature names say gripper" + ("" if len(unscaled) == len(gripper) else
                                             " (those outside [-1, 1] are scaled)")
    else:
        unscaled = [i for i in range(actions.shape[1])
                    if np.isin(np.unique(actions[:, i]), [-1.0, 0.0, 1.0]).all() and np.ptp(actions[:, i]) > 0]
        why = ("no action name says gripper; dims taking only -1/0/1" if unscaled
               else "no action name says gripper and no dim takes only -1/0/1: every dim scaled")
    return {"kind": "minmax", "min": actions.min(0).tolist(), "max": actions.max(0).tolist(), "unscaled": unscaled,
            "unscaled_from": why}


def _batch_inputs(wam: TinyWam, data: Episodes, rows: np.ndarray):
    b = WamBatch(images={}, instructions=[data.instructions[i] for i in rows],
                 proprio=data.proprio[rows] if wam.net.cfg.proprio_dim else None)
    return data.images[rows], wam.condition(b)


def losses(wam: TinyWam, data: Episodes, chunks: np.ndarray, rows: np.ndarray) -> dict[str, torch.Tensor]:
    net = wam.net
    images, cond = _batch_inputs(wam, data, rows)
    z = net.encode(images)
    with torch.no_grad():
        z_future = net.encode(data.images[data.future[rows]])
    pred, chunk, value = net(z, cond)
    return {"recon": F.mse_loss(net.decode(z), images),
            # keep latents near unit scale: float16 in the cache, and no shrinking to game `dynamics`
            "scale": (z.pow(2).mean() - 1).pow(2),
            "dynamics": F.mse_loss(pred, z_future) / (z_future.var() + 1e-6),
            "trajectory": F.mse_loss(chunk, torch.from_numpy(chunks[rows])),
            "value": F.binary_cross_entropy(value, torch.from_numpy(data.value[rows]))}


@torch.no_grad()
def evaluate(wam: TinyWam, data: Episodes, chunks: np.ndarray, rows: np.ndarray, mean_chunk: np.ndarray) -> dict:
    """Held-out errors of the model and of the trivial baselines."""
    net = wam.net
    images, cond = _batch_inputs(wam, data, rows)
    z, z_future = net.encode(images), net.encode(data.images[data.future[rows]])
    pred, chunk, value = net(z, cond)
    target = torch.from_numpy(chunks[rows])
    return {
        "frames": int(len(rows)),
        "future_latent_mse": float(F.mse_loss(pred, z_future)),
        "future_latent_mse_copy_current": float(F.mse_loss(z, z_future)),
        "trajectory_mse": float(F.mse_loss(chunk, target)),
        "trajectory_mse_mean_chunk": float(((torch.from_numpy(mean_chunk) - target) ** 2).mean()),
        "value_mae": float((value - torch.from_numpy(data.value[rows])).abs().mean()),
        "value_mae_constant_half": float((0.5 - torch.from_numpy(data.value[rows])).abs().mean()),
    }


def train(datasets: list[str], out: str | Path, cfg: TinyWamConfig | None = None, opts: TrainOptions | None = None,
          views: dict[str, str] | None = None, overwrite: bool = False) -> dict:
    """Train a tiny WAM, save it to `out` with its held-out figures; returns the figures.

    `out` follows the output rule (`wp_data.core.outputs`) and appears whole, by rename, at the end."""
    with outputs.claim_output(out, COMMAND, inputs=datasets, overwrite=overwrite) as out:
        wam, figures = _fit(datasets, cfg or TinyWamConfig(), opts or TrainOptions(), views)
        with outputs.staged_dir(out, COMMAND) as tmp:
            wam.save(tmp, {"training": {"datasets": figures["datasets"], "steps": figures["steps"],
                                        "seed": figures["seed"], "views": wam.spec.view_keys}})
            outputs.write_json(tmp / "heldout.json", figures)
            plot_heldout(figures["heldout"], tmp / "heldout.png")
    return figures


def _fit(datasets: list[str], cfg: TinyWamConfig, opts: TrainOptions, views: dict[str, str] | None):
    check_range("wam train horizon", cfg.horizon, 1)
    torch.manual_seed(opts.seed)
    torch.set_num_threads(opts.threads)
    data = load_episodes(datasets, cfg, views, opts)
    with open_dataset(datasets[0], verify=False) as reader:    # verified by load_episodes
        gripper = gripper_dims(reader.features, opts.action_key)
    cfg.trajectory_normalisation = action_normalisation(data.actions, gripper)
    chunks = normalise_actions(data.actions[data.chunk_rows], cfg.trajectory_normalisation)
    rng = np.random.default_rng(opts.seed)
    n_eps = int(data.episode.max()) + 1
    held = rng.permutation(n_eps)[:max(1, round(n_eps * opts.holdout))]
    is_held = np.isin(data.episode, held)
    train_rows, held_rows = np.flatnonzero(~is_held), np.flatnonzero(is_held)
    mean_chunk = chunks[train_rows].mean(0)

    wam = TinyWam(TinyWamNet(cfg))
    wam.net.train()
    optim = torch.optim.AdamW(wam.net.parameters(), lr=opts.lr, weight_decay=1e-4)
    # one-cycle needs a warm-up of at least two steps (fewer divides by zero inside torch): a
    # short run warms up over a larger share, a run of under four steps keeps the lr constant
    sched = (torch.optim.lr_scheduler.OneCycleLR(optim, max_lr=opts.lr, total_steps=opts.steps,
                                                 pct_start=max(0.1, 2.5 / opts.steps))
             if opts.steps >= 4 else torch.optim.lr_scheduler.LambdaLR(optim, lambda _: 1.0))
    start = time.time()
    with tqdm(range(opts.steps), desc="train tiny WAM", unit="step", file=sys.stderr) as bar:
        for step in bar:
            parts = losses(wam, data, chunks, rng.choice(train_rows, opts.batch_size))
            loss = sum(parts.values())
            optim.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(wam.net.parameters(), 1.0)
            optim.step()
            sched.step()
            if step % 5 == 0 or step == opts.steps - 1:     # tqdm itself limits redraws
                bar.set_postfix({k: f"{v.item():.3f}" for k, v in parts.items()}, refresh=False)
    wam.net.eval()
    figures = {"train_seconds": round(time.time() - start, 1), "steps": opts.steps, "seed": opts.seed,
               "train_frames": int(len(train_rows)), "heldout_episodes": int(len(held)),
               "datasets": [str(Path(d).resolve()) for d in datasets],
               "heldout": evaluate(wam, data, chunks, held_rows, mean_chunk)}
    return wam, figures


def plot_heldout(h: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pairs = [("future latent MSE", h["future_latent_mse"], h["future_latent_mse_copy_current"], "copy current"),
             ("trajectory MSE", h["trajectory_mse"], h["trajectory_mse_mean_chunk"], "mean chunk"),
             ("value MAE", h["value_mae"], h["value_mae_constant_half"], "constant 0.5")]
    fig, axes = plt.subplots(1, 3, figsize=(9, 3))
    for ax, (title, model, base, base_name) in zip(axes, pairs):
        ax.bar(["tiny WAM", base_name], [model, base], color=["tab:blue", "tab:gray"])
        ax.set_title(title, fontsize=9)
    fig.suptitle(f"held-out episodes ({h['frames']} frames)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def format_figures(f: dict) -> str:
    h = f["heldout"]
    rows = [("future latent MSE", h["future_latent_mse"], h["future_latent_mse_copy_current"], "copy current latent"),
            ("trajectory MSE", h["trajectory_mse"], h["trajectory_mse_mean_chunk"], "mean chunk"),
            ("value MAE", h["value_mae"], h["value_mae_constant_half"], "constant 0.5")]
    lines = [f"held-out: {f['heldout_episodes']} episodes, {h['frames']} frames; trained {f['steps']} steps "
             f"in {f['train_seconds']} s", f"{'metric':<20}{'tiny WAM':>10}{'baseline':>10}  baseline"]
    lines += [f"{name:<20}{m:>10.4g}{b:>10.4g}  {bn} (x{b / max(m, 1e-12):.1f})" for name, m, b, bn in rows]
    return "\n".join(lines)
