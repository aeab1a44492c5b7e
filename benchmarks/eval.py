"""Evaluator throughput: env steps per second with 1 and 2 worker processes.

    .venv/bin/python benchmarks/eval.py [--quick] [--episodes N] [--horizon H]

Same trials in every row (Lift, nominal, fixed seeds, `random` policy, both 64 px cameras
rendered as a vision policy needs them). The anchor is 1 worker; the table gives each
row's ratio to it. `wall` counts everything (spawning workers, building scenes);
`in-episode` counts only the stepping inside episodes. A physics-only row (no cameras)
shows what rendering costs. Writes benchmarks/results/eval.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def measure(workers: int, episodes: int, horizon: int, render: bool) -> dict:
    from wp_data.sim.evaluation.evaluate import run_trials
    from wp_data.core.executor import Executor
    from wp_data.sim.evaluation.plan import EvalConfig, plan_trials
    cfg = EvalConfig(policy="random", horizon=horizon, render_all=render)
    trials = plan_trials(["lift"], ["none"], [0], episodes)
    records, wall = run_trials(cfg, trials, Executor(workers=workers), progress=False)
    steps = sum(r["steps"] for r in records)
    busy = sum(r["seconds"] for r in records)
    return {"workers": workers, "cameras": 2 if render else 0, "episodes": episodes, "env_steps": steps,
            "wall_s": round(wall, 2), "steps_per_s_wall": round(steps / wall, 2),
            "steps_per_s_in_episode": round(steps / busy * workers, 2)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 episodes of 30 steps")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--horizon", type=int, default=60)
    ap.add_argument("--out", default="benchmarks/results/eval.json")
    args = ap.parse_args(argv)
    episodes, horizon = (4, 30) if args.quick else (args.episodes, args.horizon)
    load = os.getloadavg()[0]   # the machine is shared: record how busy it was
    rows = [measure(1, episodes, horizon, True), measure(2, episodes, horizon, True),
            measure(1, episodes, horizon, False)]
    anchor = rows[0]
    print(f"{'workers':>7} {'cameras':>7} {'steps':>6} {'wall s':>7} {'steps/s wall':>13} "
          f"{'steps/s in-ep':>14} {'x anchor':>9}")
    for r in rows:
        r["ratio_wall_vs_1_worker"] = round(r["steps_per_s_wall"] / anchor["steps_per_s_wall"], 2)
        print(f"{r['workers']:>7} {r['cameras']:>7} {r['env_steps']:>6} {r['wall_s']:>7} "
              f"{r['steps_per_s_wall']:>13} {r['steps_per_s_in_episode']:>14} {r['ratio_wall_vs_1_worker']:>9}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"benchmark": "eval", "task": "lift", "policy": "random", "image_size": 64,
                               "horizon": horizon, "cpus": os.cpu_count(), "load_avg_1m_at_start": round(load, 2),
                               "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
