"""Scripted LIBERO expert success per task, over each suite's own fixed init states.

    .venv/bin/python benchmarks/libero_experts.py --suite libero_object --inits 0-9 [--tasks 0-9]
    (libero_goal: the tasks the expert covers, 1 2 4 6 8 9)

Runs the expert camera-less (rendering does not change the physics) from init states in
order, LIBERO's 10 settling steps first, up to the suite's max steps (object 280,
spatial 220, goal 300), success from the env's own predicate: the protocol of the public
evaluations. Prints a markdown table and writes
benchmarks/results/libero_experts_<suite>_inits<INITS>.json.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def measure(suite: str, task_ids: list[int], inits: list[int]) -> list[dict]:
    from wp_data.sim.envs.libero_env import LiberoTask
    from wp_data.sim.recording.libero_record import rollout, task_goal
    rows = []
    for t in task_ids:
        task = LiberoTask(suite, t, cameras=())
        goal, start = task_goal(task), time.time()
        runs = [rollout(task, i, goal) for i in inits]
        task.close()
        rows.append({"task_id": t, "instruction": task.instruction, "inits": inits,
                     "successes": sum(r.success for r in runs), "trials": len(runs),
                     "failed_inits": [r.init_index for r in runs if not r.success],
                     "mean_steps": round(sum(len(r.actions) for r in runs) / len(runs), 1),
                     "seconds": round(time.time() - start, 1)})
        print(f"task {t}: {rows[-1]['successes']}/{len(runs)}  {task.instruction}", flush=True)
    return rows


def table(suite: str, rows: list[dict]) -> str:
    lines = [f"| {suite} task | success | failed init states |", "|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['task_id']} {r['instruction']} | {r['successes']}/{r['trials']} | "
                     f"{', '.join(map(str, r['failed_inits'])) or '-'} |")
    ok, n = sum(r["successes"] for r in rows), sum(r["trials"] for r in rows)
    lines.append(f"| **all** | **{ok}/{n} = {ok / n:.0%}** | |")
    return "\n".join(lines)


def main() -> None:
    from wp_data.sim.envs.libero_env import get_suite, parse_tasks
    from wp_data.sim.envs.libero_experts import expert_tasks
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--tasks", default=None, help="e.g. 0-9 (default all)")
    ap.add_argument("--inits", default="0-9", help="init state indices, e.g. 0-9 or 0-49")
    args = ap.parse_args()
    n_tasks = get_suite(args.suite).get_num_tasks()
    task_ids = expert_tasks(args.suite, parse_tasks(args.tasks, n_tasks) if args.tasks else None)
    inits = parse_tasks(args.inits, 50)
    rows = measure(args.suite, task_ids, inits)
    print(table(args.suite, rows))
    out = Path(__file__).parent / "results" / f"libero_experts_{args.suite}_inits{args.inits}.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"suite": args.suite, "inits": inits, "tasks": rows}, indent=2))


if __name__ == "__main__":
    main()
