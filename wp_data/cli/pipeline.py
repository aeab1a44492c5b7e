"""CLI for pipeline files and the demo: `run`, `demo`, `summarize`, `probe`."""
from __future__ import annotations

import time
from pathlib import Path

from wp_data.cli import output_path, ranges


def _run(args) -> int:
    from wp_data.pipeline.run import parse_sets, run_pipeline
    records = run_pipeline(args.pipeline, out=args.out, preset=args.preset, overrides=parse_sets(args.set),
                           only=args.only.split(",") if args.only else None, force=args.force)
    ran = sum(r["status"] == "ran" for r in records)
    print(f"pipeline done: {ran} stage(s) ran, {len(records) - ran} up to date")
    return 0


def _demo(args) -> int:
    from wp_data.examples.demo import demo
    start = time.perf_counter()
    records = demo(args.out, quick=args.quick, force=args.force)
    # the last stage is the summary; its outputs say where it wrote
    summary = [Path(p) for p in records[-1].get("outputs", []) if p.endswith(".md")]
    for md in summary:
        print(md.read_text())
        print(f"demo finished in {time.perf_counter() - start:.0f} s; open {md.with_suffix('.html')}")
    return 0 if summary else 1


def _summarize(args) -> int:
    from wp_data.pipeline.run import run_stage
    summary = run_stage(args.pipeline, "summary", out=args.out)
    print(f"wrote {summary['markdown']} and {summary['markdown'].with_suffix('.html')}")
    return 0


def _probe(args) -> int:
    from wp_data.serving.probe import probe
    from wp_data.core.errors import UserError
    if not (args.wam or args.policy or args.sim):
        raise UserError("probe: give at least one of --wam, --policy, --sim")
    rows = probe(args.wam, args.policy, args.sim, args.image_size)
    print(f"{'layer':<40}{'ok':<6}{'ms':>9}  detail")
    for r in rows:
        ms = f"{r['ms']:.1f}" if r["ms"] is not None else "-"
        print(f"{r['layer'][:39]:<40}{'PASS' if r['ok'] else 'FAIL':<6}{ms:>9}  {r['detail']}")
    return 0 if all(r["ok"] for r in rows) else 1


def register(cli) -> None:
    p = cli.add("run", _run, "run a pipeline file (stages skipped when their inputs did not change)")
    p.add_argument("pipeline", help="a pipeline file, or a shipped one by name: demo, libero")
    p.add_argument("--out", type=output_path, help="output folder (the {out} variable)")
    p.add_argument("--preset", help="a named preset of variables from the pipeline file")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a variable (a list as [a,b])")
    p.add_argument("--only", help="comma-separated stage names to run (others are skipped)")
    p.add_argument("--force", action="store_true", help="rerun stages even when up to date")

    p = cli.add("demo", _demo, "the main job end to end on embedded data (MuJoCo demos -> eval table)")
    p.add_argument("--quick", action="store_true", help="a smoke run for CI (minutes)")
    p.add_argument("--out", default="demo_out", type=output_path)
    p.add_argument("--force", action="store_true", help="rerun every stage")

    p = cli.add("summarize", _summarize, "write summary.md/.html for a demo or pipeline output folder "
                "(the pipeline file's `summary` stage)")
    p.add_argument("out", type=output_path)
    p.add_argument("--pipeline", default="demo", help="the pipeline file that wrote OUT")

    p = cli.add("probe", _probe, "check the WAM server, the policy server and the simulator one at a time")
    p.add_argument("--wam", help="WAM_DIR or ws://host:port")
    p.add_argument("--policy", help="run folder, ws://host:port, expert, zero or random")
    p.add_argument("--sim", help="task name, e.g. lift")
    p.add_argument("--image-size", type=ranges.image_size, default=64)
