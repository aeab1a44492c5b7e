"""Training recipes: what a user writes to train a policy (YAML, validated by pydantic).

A recipe is data, not code: `train/tiny_cpu.yaml` (the demo) and
`train/libero_worldpilot.yaml` (the reference's settings) differ only in values.
Command-line overrides use dotted keys, e.g. `train.steps=200 model.priors=none`.
`schemas/recipe.schema.json` is generated from `Recipe` (see `wp_data.schemas`).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from wp_data import shipped
from wp_data.errors import UserError
from wp_data.shards.normalization import NormSpec
from wp_data.yaml_files import read_mapping


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DataSpec(_Model):
    dataset: Path | None = None        # LeRobot v3.0 folder; a recipe leaves it to data.dataset=
    cache: Path | None = None          # WAM prior cache (wp-data precompute); None: no priors
    shards: Path | None = None         # default: <dataset>.shards-<size>px-k<horizon>
    image_size: int = Field(64, ge=8, le=1024)   # px a side (larger is a typo: 4096 px is ~8 GB of shards)
    horizon: int = Field(10, gt=0)     # K, the policy's action chunk
    views: list[str] | None = None     # camera names (observation.images.<name>); None: all
    rows_per_shard: int = Field(1024, gt=0)
    val_episodes: int = Field(0, ge=0) # the last N episodes are held out for action MSE
    verify_checksums: bool = True      # sha256 of every shard file before training starts
    normalization: NormSpec = Field(default_factory=NormSpec)

    def shards_path(self) -> Path:
        if self.shards is not None:
            return self.shards
        if self.dataset is None:
            raise UserError("the recipe names no dataset: pass data.dataset=DATASET (a LeRobot v3.0 folder) "
                            "or data.shards=SHARDS (wp-data shards build)")
        return self.dataset.with_name(f"{self.dataset.name}.shards-{self.image_size}px-k{self.horizon}")


class ModelSpec(_Model):
    """The policy's sizes and switches; shapes of data come from the shard manifest."""
    d_model: int = 128
    n_heads: int = 4
    backbone_layers: int = 2
    head_layers: int = 2
    conv_channels: list[int] = Field(default_factory=lambda: [32, 64, 128])
    future_queries: int = 4            # learned future tokens in the action head's sequence
    prior_hidden: int = 512            # action steering MLP: K*A -> 512 -> ReLU -> d_model
    trajectory_align: Literal["truncate", "resample"] = "truncate"
    priors: Literal["both", "latent", "action", "none"] = "both"
    condition_dropout: float = Field(0.3, ge=0.0, le=1.0)
    dropout_mode: Literal["sample", "batch"] = "sample"
    inference_steps: int = 4


class TrainSpec(_Model):
    steps: int = Field(1000, gt=0)
    batch_size: int = Field(32, gt=0)  # per device
    lr: float = 1e-4
    min_lr: float = 1e-6
    warmup_steps: int = 100
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    ema_decay: float | None = None
    amp: bool = True                   # bf16 autocast, used only on GPU
    seed: int = 0
    noise_draws: int = 4               # noise samples per example in the flow loss
    log_every: int = 10
    ckpt_every: int = 500
    eval_every: int = 0                # held-out action MSE every N steps (0: at the end only)
    num_workers: int = 0
    threads: int | None = None         # torch.set_num_threads on CPU


class Recipe(_Model):
    version: Literal[1] = 1
    data: DataSpec = Field(default_factory=DataSpec)
    model: ModelSpec = Field(default_factory=ModelSpec)
    train: TrainSpec = Field(default_factory=TrainSpec)

    def check_inputs(self) -> None:
        """Fail before any work when the data the recipe needs is not named."""
        d = self.data
        if d.shards is not None and (d.shards / "manifest.json").exists():
            return                            # built shards carry everything
        if d.dataset is None:
            raise UserError("the recipe names no dataset: pass data.dataset=DATASET (a LeRobot v3.0 folder) "
                            "or data.shards=SHARDS (wp-data shards build)")
        if self.model.priors != "none" and d.cache is None:
            raise UserError(f"model.priors={self.model.priors} needs the WAM priors: pass data.cache=CACHE "
                            "(wp-data precompute) or data.shards=SHARDS built with --cache, or model.priors=none")


def apply_overrides(raw: dict, overrides: list[str]) -> dict:
    """Set dotted keys (`train.steps=200`); values are parsed as YAML scalars/lists."""
    for item in overrides:
        if "=" not in item:
            raise UserError(f"override {item!r}: expected key=value, e.g. train.steps=200")
        key, value = item.split("=", 1)
        node = raw
        *parents, leaf = key.strip().split(".")
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise UserError(f"override {item!r}: {p} is not a section")
        node[leaf] = yaml.safe_load(value)
    return raw


def load_recipe(path: Path | str, overrides: list[str] = ()) -> Recipe:
    """Read a recipe YAML, apply overrides; relative data paths resolve against the CWD. A
    path that does not exist may name a shipped recipe (`train/tiny_cpu.yaml`, `tiny_cpu`)."""
    path = shipped.find(path, "train")
    raw = apply_overrides(read_mapping(path, "recipe"), list(overrides))
    try:
        return Recipe.model_validate(raw)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise UserError(f"recipe {path}: {where}: {first['msg']}") from None


# Keys a resumed run may change (`--resume --allow-change KEY`): how long and how fast it
# learns from here, and what it logs. Everything else decides the weights' shapes, the data
# or the random draws, so a change there is a different run.
CHANGEABLE = ("train.steps", "train.lr", "train.min_lr", "train.warmup_steps", "train.grad_clip",
              "train.weight_decay", "train.log_every", "train.ckpt_every", "train.eval_every",
              "train.num_workers", "train.threads", "train.amp", "data.verify_checksums")


def flat(recipe: Recipe) -> dict[str, object]:
    """The recipe as dotted keys (`train.lr`) to plain values."""
    out: dict[str, object] = {}
    for section, values in json.loads(recipe.model_dump_json()).items():
        if isinstance(values, dict):
            out.update({f"{section}.{k}": v for k, v in values.items()})
        else:
            out[section] = values
    return out


def recipe_changes(old: Recipe, new: Recipe) -> dict[str, tuple[object, object]]:
    """Dotted keys whose value differs between two recipes: key -> (old, new)."""
    a, b = flat(old), flat(new)
    return {k: (a.get(k), b.get(k)) for k in sorted(a.keys() | b.keys()) if a.get(k) != b.get(k)}


def dump_recipe(recipe: Recipe, path: Path) -> None:
    path.write_text(yaml.safe_dump(json.loads(recipe.model_dump_json()), sort_keys=False))
