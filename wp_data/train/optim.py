"""AdamW over the trainable parameters and its schedule (warmup, cosine to min_lr)."""
from __future__ import annotations

import math

import torch

from wp_data.train.recipe import Recipe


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
