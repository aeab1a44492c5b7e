"""CLI for prior caches: `cache verify|export|import|info|schema`."""
from __future__ import annotations

from wp_data.cli import output_path
from wp_data.cli import ranges


def register(cli) -> None:
    p = cli.add("verify", _verify, "check a prior cache: checksums, shapes, coverage of its dataset", group="cache")
    p.add_argument("cache", metavar="CACHE")
    p.add_argument("--dataset", metavar="DATASET")
    p = cli.add("export", _export, "write the World Pilot <out>/<split>/episode_XXXXXX.npz layout", group="cache")
    p.add_argument("cache", metavar="CACHE")
    p.add_argument("--out", required=True, type=output_path)
    p.add_argument("--split", required=True, help="e.g. libero_10_no_noops_1.0.0_lerobot")
    p = cli.add("import", _import, "read a World Pilot .npz cache into prior-cache shards", group="cache")
    p.add_argument("src", metavar="NPZ_DIR")
    p.add_argument("--out", required=True, metavar="CACHE", type=output_path)
    p.add_argument("--split")
    p.add_argument("--dataset", metavar="DATASET", help="bind to this dataset (checks episode lengths)")
    p.add_argument("--shard-rows", type=ranges.positive_int, default=1024)
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out (never an input)")
    p = cli.add("info", _info, "summarise a prior cache", group="cache")
    p.add_argument("cache", metavar="CACHE")
    cli.add("schema", _schema, "print the JSON Schema of manifest.json", group="cache")


def _verify(args) -> int:
    from wp_data.cache.prior_cache import CacheError
    from wp_data.cache.worldpilot_npz import verify
    try:
        findings = verify(args.cache, args.dataset)
    except CacheError as e:
        findings = [str(e)]
    for f in findings:
        print(f"FAIL {f}")
    if not findings:
        print(f"{args.cache}: ok")
    return 1 if findings else 0


def _export(args) -> int:
    from wp_data.cache.worldpilot_npz import export_npz
    files = export_npz(args.cache, args.out, args.split)
    print(f"wrote {len(files)} episode files to {args.out}/{args.split}")
    return 0


def _import(args) -> int:
    from wp_data.cache.worldpilot_npz import import_npz
    m = import_npz(args.src, args.out, args.split, args.dataset, args.shard_rows, overwrite=args.overwrite)
    print(f"{args.out}: imported {m['rows']} rows of {m['index']['episodes']} episodes"
          + (f", bound to {args.dataset}" if args.dataset else ""))
    return 0


def _info(args) -> int:
    from wp_data.cache.worldpilot_npz import info
    print(info(args.cache))
    return 0


def _schema(args) -> int:
    from wp_data.pipeline.schemas import render
    print(render("cache_manifest.schema.json"), end="")
    return 0
