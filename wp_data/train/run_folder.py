"""The run folder: its files, resume (the recipe compared, changes allowed by key and
recorded), and the metrics log (JSONL + TensorBoard)."""
from __future__ import annotations

import json
from pathlib import Path

import torch

from wp_data.core import outputs
from wp_data.core.errors import UserError
from wp_data.shards import ShardDataset
from wp_data.train.checkpoints import latest_checkpoint
from wp_data.train.optim import lr_factor
from wp_data.train.policy import PolicyConfig
from wp_data.train.recipe import CHANGEABLE, Recipe, dump_recipe, load_recipe, recipe_changes


RUN_COMMAND = "train"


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


def apply_changes(opt: torch.optim.Optimizer, sched, recipe: Recipe, step: int) -> None:
    """After loading a checkpoint: the recipe's hyperparameters win over the saved ones (they
    equal them unless `--allow-change` let one change)."""
    t = recipe.train
    sched.base_lrs = [t.lr for _ in opt.param_groups]
    for group, lr in zip(opt.param_groups, sched.base_lrs):
        group["lr"] = lr * lr_factor(step, recipe)
    opt.param_groups[0]["weight_decay"] = t.weight_decay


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
