"""DDP and what each rank draws: the process group, the step sampler (batches as a pure
function of the step) and the per-step random draws, all for the GLOBAL batch, sliced per rank."""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from wp_data.core.errors import UserError
from wp_data.train.recipe import Recipe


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


def reduce_mean(x: torch.Tensor, dist: Dist) -> float:
    if dist.world > 1:
        x = x.clone()
        torch.distributed.all_reduce(x)
        x /= dist.world
    return float(x)
