"""LIBERO evaluator throughput: env steps per second with 1 and 2 worker processes.

    .venv/bin/python benchmarks/eval_libero.py [--suite libero_object] [--episodes N] [--horizon H]

Same trials in every row: task 0 of the suite, init states 0..N-1, LIBERO's 10 waiting
steps, the `random` policy (8-step chunks) with both cameras rendered at 128 px as a vision
policy needs them. The anchor is 1 worker rendering only before each query (what `wp-data
eval` does); one more row renders at every step, to show what that saves. `wall` counts
everything (spawning workers, building the scene: ~15 s per worker); `in-episode` only the
stepping. Writes benchmarks/results/eval_libero.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def measure(suite: str, workers: int, episodes: int, horizon: int, replan: int) -> dict:
    from wp_data.sim.evaluation.evaluate import EvalConfig, plan_trials, run_trials
    cfg = EvalConfig(policy="random", horizon=horizon, render_all=True, image_size=128, replan=replan,
                     suite=suite)
    trials = plan_trials(["0"], ["none"], [0], episodes, suite=suite)
    records, wall = run_trials(cfg, trials, workers, progress=False)
    steps = sum(r["steps"] for r in records)
    busy = sum(r["seconds"] for r in records)
    return {"suite": suite, "workers": workers, "render": "every step" if replan == 1 else f"every {replan} steps",
            "episodes": episodes, "env_steps": steps, "wall_s": round(wall, 2),
            "steps_per_s_wall": round(steps / wall, 2), "steps_per_s_in_episode": round(steps / busy * workers, 2)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--horizon", type=int, default=100, help="policy steps per episode (after the wait)")
    ap.add_argument("--workers-only", action="store_true", help="skip the render-every-step row")
    ap.add_argument("--out", default="benchmarks/results/eval_libero.json")
    args = ap.parse_args(argv)
    rows = [measure(args.suite, 1, args.episodes, args.horizon, 8),
            measure(args.suite, 2, args.episodes, args.horizon, 8)]
    if not args.workers_only:
        rows.append(measure(args.suite, 1, args.episodes, args.horizon, 1))
    anchor = rows[0]["steps_per_s_in_episode"]
    print("| workers | render | env steps | wall s | steps/s wall | steps/s in-episode | ratio |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        r["ratio_in_episode"] = round(r["steps_per_s_in_episode"] / anchor, 2)
        print(f"| {r['workers']} | {r['render']} | {r['env_steps']} | {r['wall_s']} | {r['steps_per_s_wall']} | "
              f"{r['steps_per_s_in_episode']} | {r['ratio_in_episode']} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rows": rows, "cpus": os.cpu_count(), "load_avg": os.getloadavg()}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
