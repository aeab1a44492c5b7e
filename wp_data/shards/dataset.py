"""The training shards as a map-style torch Dataset: a sample is a handful of memory views."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from wp_data.core.errors import UserError
from wp_data.shards.manifest import load_manifest


class ShardDataset:
    """Map-style torch Dataset over shards: `ds[i]` is a dict of tensors, no decoding.

    Arrays are memory-mapped lazily, per process (safe with DataLoader workers). `views`: the
    cameras a sample carries, in that order, any of the shards' views (None: all of them);
    `manifest.views` then names those. `text`: samples also carry `instruction_text`, the task's
    words (the manifest's task table), for a backbone that tokenises them (a VLM).
    """

    def __init__(self, path: Path, views: list[str] | None = None, text: bool = False):
        self.path = Path(path)
        self.manifest = load_manifest(self.path)
        self.text = text          # every manifest holds the task table (tasks[task_index])
        self.instructions = np.load(self.path / "instructions.npy")
        self._maps: list[dict | None] = [None] * len(self.manifest.shards)
        self._pid = os.getpid()
        self._check_layout()
        self._views = None         # image indices of the chosen views, None: all, in their order
        if views is not None and list(views) != self.manifest.views:
            missing = [v for v in views if v not in self.manifest.views]
            if missing or not views:
                raise UserError(f"recipe views {list(views)} are not in the shards' views {self.manifest.views} "
                                f"({self.path}); name some of those, or leave data.views out to take them all")
            self._views = [self.manifest.views.index(v) for v in views]
            self.manifest = self.manifest.model_copy(update={"views": list(views)})

    def _check_layout(self) -> None:
        """Cheap, at open: every file's header matches the manifest and rows add up, so a
        truncated file or a manifest that lies fails here instead of mid-training."""
        m = self.manifest
        if sum(sh.rows for sh in m.shards) != m.rows:
            raise UserError(f"shards {self.path}: manifest says {m.rows} rows, its shards hold "
                            f"{sum(sh.rows for sh in m.shards)}")
        for i, shard in enumerate(m.shards):
            for k, f in shard.files.items():
                p = self.path / shard.name / f"{k}.npy"
                try:
                    arr = np.load(p, mmap_mode="r")
                except (OSError, ValueError) as e:
                    raise UserError(f"shards {self.path}: cannot map {p}: {e}") from None
                if list(arr.shape) != f.shape or arr.dtype.str != f.dtype or arr.shape[0] != shard.rows:
                    raise UserError(f"shards {self.path}: {p} is {arr.dtype.str} {list(arr.shape)}, the manifest "
                                    f"says {f.dtype} {f.shape} ({shard.rows} rows)")

    def __len__(self) -> int:
        return self.manifest.rows

    def _shard(self, i: int) -> dict[str, np.ndarray]:
        if self._pid != os.getpid():                    # forked into a worker: reopen
            self._maps, self._pid = [None] * len(self.manifest.shards), os.getpid()
        if self._maps[i] is None:
            shard = self.manifest.shards[i]
            self._maps[i] = {k: np.load(self.path / shard.name / f"{k}.npy", mmap_mode="r")
                             for k in shard.files}
        return self._maps[i]

    def __getitem__(self, index: int) -> dict:
        import torch
        if not 0 <= index < len(self):
            raise IndexError(index)
        s, r = divmod(int(index), self.manifest.rows_per_shard)
        a = self._shard(s)
        sample = {k: torch.from_numpy(np.array(v[r] if k != "images" or self._views is None else v[r][self._views]))
                  for k, v in a.items()}
        sample["instruction"] = torch.from_numpy(self.instructions[int(a["task_index"][r])])
        if self.text:
            sample["instruction_text"] = self.manifest.tasks[int(a["task_index"][r])]
        return sample

    def __getitems__(self, indices: list[int]) -> dict:
        """A whole batch at once (the DataLoader calls this): one fancy-indexed read per shard
        and array, straight into the batch buffer, instead of per-sample copies + a stack."""
        import torch
        idx = np.asarray(indices, np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= len(self)):
            raise IndexError(f"row out of range [0, {len(self)})")
        shard, row = np.divmod(idx, self.manifest.rows_per_shard)
        first = self._shard(int(shard[0])) if idx.size else {}
        views = self._views
        out = {k: np.empty((len(idx), *(v.shape[1:] if k != "images" or views is None
                                        else (len(views), *v.shape[2:]))), v.dtype) for k, v in first.items()}
        for s in np.unique(shard):
            pos = np.nonzero(shard == s)[0]
            order = pos[np.argsort(row[pos])]          # ascending rows: sequential page reads
            for k, arr in self._shard(int(s)).items():
                out[k][order] = arr[row[order]] if k != "images" or views is None else arr[row[order]][:, views]
        batch = {k: torch.from_numpy(v) for k, v in out.items()}
        batch["instruction"] = torch.from_numpy(self.instructions[out["task_index"]])
        if self.text:
            batch["instruction_text"] = [self.manifest.tasks[i] for i in out["task_index"].tolist()]
        return batch

    @staticmethod
    def collate(batch):
        """collate_fn for a DataLoader over ShardDataset: batches from __getitems__ pass through."""
        import torch
        return batch if isinstance(batch, dict) else torch.utils.data.default_collate(batch)

    def episode_rows(self, episodes: list[int]) -> np.ndarray:
        """Row indices of the given episode indices (for held-out splits)."""
        keep = set(episodes)
        return np.concatenate([np.arange(e.start_row, e.start_row + e.length)
                               for e in self.manifest.episodes if e.episode_index in keep] or [np.zeros(0, int)])
