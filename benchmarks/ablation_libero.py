"""The pathway ablation on the LIBERO demo: policies with priors none, latent, action and both.

    .venv/bin/python benchmarks/ablation_libero.py --run libero_demo_out                  # a finished demo run
    .venv/bin/python benchmarks/ablation_libero.py --run libero_demo_out --preset full    # run the demo first
    .venv/bin/python benchmarks/ablation_libero.py --run /tmp/ablation_quick --preset quick

With `--preset`, `wp-data run pipelines/libero_demo.yaml` runs into `--run` first (`full`: its
defaults, hours on 2 cores; `quick`: the CI smoke run, minutes; a finished stage is
skipped, so rerunning only reads). Then, from the run folder: each policy's results on the
same trials (`eval*/<priors>/`, so an evaluation folder added per policy later joins the
table), the WAM's error per axis and per LIBERO-Plus category (`wam_by_axis.json`,
`wam_by_category.json`) and the stage times. Prints the table
and its reading (`wp_data.examples.demo_report.ablation_reading`); writes
benchmarks/results/ablation_libero.json (or `--out`).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

ROOT = Path(__file__).resolve().parents[1]
POLICIES = ("none", "latent", "action", "both")


def run_demo(run: Path, preset: str) -> None:
    from wp_data.pipeline.run import run_pipeline
    run_pipeline(ROOT / "pipelines" / "libero_demo.yaml", out=str(run), preset=None if preset == "full" else preset)


def read_ablation(run: Path) -> dict:
    """The ablation's rows and reading from a demo run folder, and its stage times."""
    from wp_data.examples.demo_report import ablation_reading, ablation_rows, format_cell
    folders = {p: sorted(f for f in run.glob(f"eval*/{p}") if f.is_dir()) for p in POLICIES}
    if missing := [p for p, f in folders.items() if not f]:
        sys.exit(f"{run}: no evaluation of priors={missing} (eval*/<priors>/); run with --preset first")
    wam_errors = [json.loads(p.read_text()) for p in (run / "wam_by_axis.json", run / "wam_by_category.json")
                  if p.exists()]
    rows = ablation_rows(folders, wam_errors)
    stages_path = run / ".pipeline" / "last_run.json"
    stages = json.loads(stages_path.read_text()) if stages_path.exists() else []
    return {"run": str(run), "policies": list(POLICIES), "folders": {p: list(map(str, f)) for p, f in folders.items()},
            "rows": rows, "table": [{"setting": r["setting"], **{p: format_cell(r["cells"][p]) for p in POLICIES},
                                     "wam_ratio": r["wam_ratio"]} for r in rows],
            "reading": ablation_reading(rows),
            "stage_seconds": {s["stage"]: s.get("seconds") for s in stages}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="the LIBERO demo's output folder")
    ap.add_argument("--preset", help="run the demo first: quick, or full (the pipeline's defaults)")
    ap.add_argument("--out", default="benchmarks/results/ablation_libero.json")
    args = ap.parse_args(argv)
    run = Path(args.run)
    if args.preset:
        run_demo(run, args.preset)
    result = read_ablation(run)
    print("| setting | " + " | ".join(POLICIES) + " | WAM / copy |")
    print("|---" * (len(POLICIES) + 2) + "|")
    for r in result["table"]:
        ratio = "-" if r["wam_ratio"] is None else f"{r['wam_ratio']:.2f}"
        print(f"| {r['setting']} | " + " | ".join(r[p] for p in POLICIES) + f" | {ratio} |")
    print("\n" + "\n".join(result["reading"]))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({**result, "preset": args.preset}, indent=2))
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
