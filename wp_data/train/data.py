"""The recipe's shards for training: built when missing (`wp-data train`), opened and checked
against the recipe (horizon, size, normalisation, checksums), split into training and held-out rows."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from wp_data.core.errors import UserError
from wp_data.shards import ShardDataset, build_shards, verify_shards
from wp_data.train.recipe import Recipe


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
