"""CLI for the training stage: `wp-data shards build|verify` and `wp-data train`."""
from __future__ import annotations

import argparse
from pathlib import Path

from wp_data.cli import output_path
from wp_data.cli import engine, ranges


def register(cli) -> None:
    p = cli.add("build", _shards_build, "decode a dataset (+ prior cache) once into training shards",
                group="shards")
    p.add_argument("dataset", type=Path, help="LeRobot v3.0 dataset folder")
    p.add_argument("--cache", type=Path, help="WAM prior cache (wp-data precompute); omit for priors=none")
    p.add_argument("--out", type=output_path, required=True, help="shard folder to create")
    p.add_argument("--image-size", type=ranges.image_size, default=64)
    p.add_argument("--horizon", type=ranges.horizon, default=10,
                   help="action chunk length K, at most the longest episode")
    p.add_argument("--views", help="comma-separated camera names (default: all)")
    p.add_argument("--rows-per-shard", type=ranges.positive_int, default=1024)
    p.add_argument("--norm", choices=["minmax", "meanstd", "none"], default="minmax")
    p.add_argument("--action-skip", type=ranges.dim_list, metavar="DIMS",
                   help="action dims left unscaled, each already within [-1, 1], e.g. 6 or 6,13; 'none' for none "
                        "(default: the dims whose feature name says gripper, when within [-1, 1])")
    p.add_argument("--overwrite", action="store_true", help="replace an --out that is not an earlier shards build")
    engine.add_flags(p, engine="ray: episodes decoded in parallel on a Ray cluster (RAY_ADDRESS), else on a local Ray")

    p = cli.add("verify", _shards_verify, "recompute the sha256 of every shard file", group="shards")
    p.add_argument("shards", type=Path)

    p = cli.add("train", _train, "train the World Pilot policy from shards (a recipe + overrides; "
                                     "builds the recipe's shards first when they are missing)")
    p.add_argument("--recipe", type=Path, required=True, help="e.g. train/tiny_cpu.yaml")
    p.add_argument("--out", type=output_path, help="run folder (required, except with --smoke: then its loss check "
                                            "runs in OUT/smoke, or in a temporary folder when --out is left out)")
    p.add_argument("--resume", action="store_true", help="continue from the run's latest checkpoint; the recipe "
                                                         "must match the run's, but for --allow-change keys")
    p.add_argument("--allow-change", action="append", default=[], metavar="KEY",
                   help="with --resume: a recipe key that may differ from the run's (train.lr, train.steps, "
                        "logging...), applied and recorded in RUN/recipe_changes.jsonl; repeatable")
    p.add_argument("--overwrite", action="store_true", help="write into an --out that is not an earlier run")
    p.add_argument("--smoke", action="store_true", help="run the pre-flight checklist instead")
    p.add_argument("--smoke-steps", type=ranges.positive_int, default=200)
    p.add_argument("overrides", nargs="*", metavar="key=value", help="e.g. train.steps=200 model.priors=none")


def _shards_build(args: argparse.Namespace) -> int:
    from wp_data.shards.normalization import NormSpec
    from wp_data.shards import build_shards
    m = build_shards(args.dataset, args.out, cache=args.cache, image_size=args.image_size, horizon=args.horizon,
                     views=args.views.split(",") if args.views else None,
                     norm=NormSpec(mode=args.norm, action_skip=args.action_skip),
                     rows_per_shard=args.rows_per_shard, overwrite=args.overwrite,
                     executor=engine.executor(args))
    print(f"{args.out}: {m.rows} rows, {len(m.shards)} shards, views {m.views}, K={m.horizon}, "
          f"{m.image_size}px, priors {'yes' if m.latent_shape else 'no'}")
    print(f"unscaled action dims {m.normalization.action_skip} ({m.normalization.skip_from})")
    print(f"statistics {m.normalization.stats_from}")
    return 0


def _shards_verify(args: argparse.Namespace) -> int:
    from wp_data.shards import verify_shards
    bad = verify_shards(args.shards)
    for f in bad:
        print(f"checksum mismatch: {f}")
    print(f"{args.shards}: {'OK' if not bad else f'{len(bad)} bad files'}")
    return 1 if bad else 0


def _train(args: argparse.Namespace) -> int:
    if args.smoke:
        from wp_data.train.smoke import run_smoke
        return 0 if run_smoke(args.recipe, args.overrides, args.out, steps=args.smoke_steps) else 1
    if args.out is None:
        from wp_data.core.errors import UserError
        raise UserError("--out RUN is required: the run folder to write (e.g. --out runs/my_rig)")
    from wp_data.train.loop import train_recipe
    result = train_recipe(args.recipe, args.out, args.overrides, resume=args.resume, overwrite=args.overwrite,
                          allow_change=args.allow_change)
    print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in result.items()))
    return 0
