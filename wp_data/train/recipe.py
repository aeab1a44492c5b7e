"""Training recipes: what a user writes to train a policy (YAML, validated by pydantic).

A recipe is data, not code: `train/tiny_cpu.yaml` (the demo) and
`train/libero_worldpilot.yaml` (the reference's settings) differ only in values.
Command-line overrides use dotted keys, e.g. `train.steps=200 model.priors=none`.
`schemas/recipe.schema.json` is generated from `Recipe` (see `wp_data.pipeline.schemas`).
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Annotated, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator

from wp_data.core import shipped
from wp_data.core.errors import UserError
from wp_data.shards.normalization import NormSpec
from wp_data.core.yaml_files import read_mapping


# Bounds of every number a recipe holds (tests/test_typed_numbers.py walks them): NaN and inf
# are refused everywhere, and no count is larger than any run here makes.
MAX_STEPS = 10_000_000
MAX_BATCH = 65_536
MAX_HORIZON = 10_000          # shards build also checks it against the longest episode
MAX_ROWS = 10_000_000
MAX_WIDTH = 8192              # d_model, hidden sizes, channels
MAX_LAYERS = 64
MAX_HEADS = 64
MAX_DIM = 255                 # an action / state dim index (normalization.action_skip, state_skip)
MAX_SEED = 2**32 - 1

Channels = Annotated[int, Field(ge=1, le=MAX_WIDTH)]
Beta = Annotated[float, Field(ge=0.0, lt=1.0)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


def _groups(name: str, value: int) -> int:
    # the conv backbone's GroupNorm(min(8, c), c) needs each channel count below 8 or a multiple of 8
    if value >= 8 and value % 8:
        raise ValueError(f"{name} {value} must be below 8 or a multiple of 8 (GroupNorm of 8 groups)")
    return value


class DataSpec(_Model):
    dataset: Path | None = None        # LeRobot v3.0 folder; a recipe leaves it to data.dataset=
    cache: Path | None = None          # WAM prior cache (wp-data precompute); None: no priors
    shards: Path | None = None         # default: <dataset>.shards-<size>px-k<horizon>
    image_size: int = Field(64, ge=8, le=1024)   # px a side (larger is a typo: 4096 px is ~8 GB of shards)
    horizon: int = Field(10, gt=0, le=MAX_HORIZON)   # K, the policy's action chunk
    views: list[str] | None = None     # camera names (observation.images.<name>); None: all
    rows_per_shard: int = Field(1024, gt=0, le=MAX_ROWS)
    val_episodes: int = Field(0, ge=0, le=MAX_ROWS)  # the last N episodes are held out for action MSE
    verify_checksums: bool = True      # sha256 of every shard file before training starts
    normalization: NormSpec = Field(default_factory=NormSpec)

    @field_validator("normalization")
    @classmethod
    def _dims_in_range(cls, spec: NormSpec) -> NormSpec:
        for name in ("action_skip", "state_skip"):   # the data's own size is checked where it is read
            if bad := [i for i in getattr(spec, name) or [] if not 0 <= i <= MAX_DIM]:
                raise ValueError(f"{name} {bad} out of range: expected dims 0..{MAX_DIM}")
        return spec

    def shards_path(self) -> Path:
        if self.shards is not None:
            return self.shards
        if self.dataset is None:
            raise UserError("the recipe names no dataset: pass data.dataset=DATASET (a LeRobot v3.0 folder) "
                            "or data.shards=SHARDS (wp-data shards build)")
        return self.dataset.with_name(f"{self.dataset.name}.shards-{self.image_size}px-k{self.horizon}")


class ModelSpec(_Model):
    """The policy's sizes and switches; shapes of data come from the shard manifest."""
    d_model: int = Field(128, ge=1, le=MAX_WIDTH)
    n_heads: int = Field(4, ge=1, le=MAX_HEADS)   # divides d_model
    backbone_layers: int = Field(2, ge=1, le=MAX_LAYERS)
    head_layers: int = Field(2, ge=1, le=MAX_LAYERS)
    conv_channels: list[Channels] = Field(default_factory=lambda: [32, 64, 128], min_length=1, max_length=8)
    future_queries: int = Field(4, ge=1, le=1024)   # learned future tokens in the action head's sequence
    prior_hidden: int = Field(512, ge=1, le=MAX_WIDTH)   # action steering MLP: K*A -> 512 -> ReLU -> d_model
    trajectory_align: Literal["truncate", "resample"] = "truncate"
    priors: Literal["both", "latent", "action", "none"] = "both"
    condition_dropout: float = Field(0.3, ge=0.0, le=1.0)
    dropout_mode: Literal["sample", "batch"] = "sample"
    inference_steps: int = Field(4, ge=1, le=1000)
    # the backbone: `conv` (the small embedded one) or a Hugging Face vision-language model,
    # `hf:REPO` / `hf:REPO@REVISION` or a local folder (wp_data/train/vlm.py, docs/train.md)
    backbone: str = "conv"
    vlm_train: Literal["frozen", "full", "lora"] = "frozen"   # what of the VLM learns
    vlm_lora_rank: int = Field(16, ge=1, le=1024)
    vlm_dtype: Literal["float32", "bfloat16"] = "float32"     # the VLM's weights; the rest stays float32
    vlm_layer: int = Field(-1, ge=-(MAX_LAYERS + 1), le=MAX_LAYERS)   # hidden states taken: -1 last, 0 embeddings
    vlm_gradient_checkpointing: bool = False                   # memory for compute, full/lora only
    # `smolvla` / `pi05`: the steering attached to LeRobot's SmolVLA / pi0.5 (wp_data/train/steered_vla.py,
    # steered_pi05.py) instead of our head; for smolvla model.backbone is its VLM, vlm_layer its layers
    # used, head_layers the expert's; for pi05 model.backbone is the tokenizer, the rest is vla_init's
    vla: Literal["none", "smolvla", "pi05"] = "none"
    vla_expert_width: float = Field(0.75, gt=0.0, le=4.0)     # SmolVLA's expert hidden size / the VLM's
    # a pretrained LeRobot policy of that type to start from (hf:lerobot/smolvla_base@REV or a folder
    # in LeRobot's pretrained-policy layout); None: the expert starts from scratch on the VLM
    vla_init: str | None = None

    @field_validator("backbone", "vla_init")
    @classmethod
    def _backbone_named(cls, value: str | None, info: ValidationInfo) -> str | None:
        if value is None:
            return value
        if value.startswith("hf:"):
            repo = value[3:].split("@", 1)[0]
            if not re.fullmatch(r"[\w.-]+/[\w.-]+", repo) or value.endswith("@"):
                raise ValueError(f"{info.field_name} {value!r}: expected hf:OWNER/NAME or hf:OWNER/NAME@REVISION")
        elif not value.strip():
            conv = "conv, " if info.field_name == "backbone" else ""
            raise ValueError(f"{info.field_name} is empty: expected {conv}hf:OWNER/NAME[@REVISION] or a local folder")
        return value

    @model_validator(mode="after")
    def _vla_has_its_vlm(self) -> ModelSpec:
        if self.vla == "smolvla" and self.backbone == "conv":
            raise ValueError(f"vla {self.vla} needs its VLM as model.backbone: hf:OWNER/NAME[@REVISION] or a local "
                             "folder (SmolVLA's: hf:HuggingFaceTB/SmolVLM2-500M-Video-Instruct)")
        if self.vla == "pi05" and (self.backbone == "conv" or self.vla_init is None):
            raise ValueError("vla pi05 needs model.backbone, its tokenizer (pi0.5's: hf:google/paligemma-3b-pt-224), "
                             "and model.vla_init, the pretrained pi0.5 policy it starts from (hf:lerobot/pi05_base)")
        if self.vla_init is not None and self.vla == "none":
            raise ValueError("vla_init starts a LeRobot VLA (model.vla) from a pretrained policy; model.vla is none")
        return self

    @field_validator("d_model")
    @classmethod
    def _d_model_groups(cls, value: int) -> int:
        return _groups("d_model", value)

    @field_validator("conv_channels")
    @classmethod
    def _channel_groups(cls, value: list[int]) -> list[int]:
        return [_groups("conv_channels", c) for c in value]

    @field_validator("n_heads")
    @classmethod
    def _heads_divide_d_model(cls, value: int, info: ValidationInfo) -> int:
        d_model = info.data.get("d_model")     # absent when d_model itself was refused
        if d_model is not None and d_model % value:
            raise ValueError(f"n_heads {value} must divide d_model {d_model} (attention splits d_model "
                             f"into n_heads heads)")
        return value


class TrainSpec(_Model):
    steps: int = Field(1000, gt=0, le=MAX_STEPS)
    batch_size: int = Field(32, gt=0, le=MAX_BATCH)  # per device
    lr: float = Field(1e-4, gt=0.0, le=1.0)
    min_lr: float = Field(1e-6, ge=0.0, le=1.0)
    warmup_steps: int = Field(100, ge=0, le=MAX_STEPS)
    betas: tuple[Beta, Beta] = (0.9, 0.95)
    weight_decay: float = Field(0.01, ge=0.0, le=10.0)
    grad_clip: float = Field(1.0, gt=0.0, le=1e6)
    ema_decay: float | None = Field(None, ge=0.0, lt=1.0)
    amp: bool = True                   # bf16 autocast, used only on GPU
    seed: int = Field(0, ge=0, le=MAX_SEED)
    noise_draws: int = Field(4, ge=1, le=256)   # noise samples per example in the flow loss
    log_every: int = Field(10, ge=1, le=MAX_STEPS)
    ckpt_every: int = Field(500, ge=1, le=MAX_STEPS)
    eval_every: int = Field(0, ge=0, le=MAX_STEPS)   # held-out action MSE every N steps (0: at the end only)
    num_workers: int = Field(0, ge=0, le=256)        # data loader processes
    threads: int | None = Field(None, ge=1)   # torch.set_num_threads on CPU; at most os.cpu_count() (below)

    @field_validator("threads")
    @classmethod
    def _threads_fit_the_machine(cls, value: int | None, info: ValidationInfo) -> int | None:
        cpus = os.cpu_count() or 1     # checked here, not in the schema: the limit is this machine's
        if value is not None and value > cpus and (info.context or {}).get("this_machine", True):
            raise ValueError(f"threads {value} is more than this machine's {cpus} CPUs: expected 1..{cpus}")
        return value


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


def load_recipe(path: Path | str, overrides: list[str] = (), this_machine: bool = True) -> Recipe:
    """Read a recipe YAML, apply overrides; relative data paths resolve against the CWD. A
    path that does not exist may name a shipped recipe (`train/tiny_cpu.yaml`, `tiny_cpu`).
    `this_machine`: limits of this machine apply (train.threads <= os.cpu_count()); off to read
    a run's stored recipe that another machine trained."""
    path = shipped.find(path, "train")
    raw = apply_overrides(read_mapping(path, "recipe"), list(overrides))
    try:
        return Recipe.model_validate(raw, context={"this_machine": this_machine})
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
