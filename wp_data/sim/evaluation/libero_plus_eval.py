"""LIBERO-Plus, the official way: one trial per task, reported per category and per level.

`list_suite` says, per category, how many tasks a suite has, how many the installed assets
can build and, for the rest, which assets are missing. `evaluate_plus` picks tasks (N per
category drawn with a seed from the buildable ones, or all of them), runs one trial each
through the evaluator's Runner (LIBERO's protocol: init state 0, 10 settling steps, the
suite's max steps), and writes results.json with a row per task (official name, category,
level, success, steps), a table per category and per level (95% Wilson intervals) and the
tasks it skipped because they cannot be built here (never counted as failures).
"""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

from wp_data.core.errors import UserError
from wp_data.core.executor import Executor
from wp_data.core.outputs import claim_output, staged_dir
from wp_data.sim.envs import libero_plus as lp
from wp_data.sim.evaluation.evaluate import run_trials
from wp_data.sim.evaluation.plan import EvalConfig, Trial, with_videos
from wp_data.sim.evaluation.results import write_results
from wp_data.sim.evaluation.stats import rate_cell
from wp_data.policies.adapters import render_size


def asset_group(path: str) -> str:
    """What kind of asset a missing file is: its first two folders (`scenes/lights`, `new_objects/apple`)."""
    parts = Path(path).parts
    return "/".join(parts[:2]) if len(parts) > 2 else parts[0]


def list_suite(suite: str) -> dict[str, dict]:
    """Per category: tasks, buildable here, and the missing asset groups (group -> tasks needing it)."""
    missing = lp.buildable(suite)
    out = {c: {"tasks": 0, "buildable": 0, "missing": Counter()} for c in lp.CATEGORIES}
    for t in lp.tasks(suite):
        row = out[t.category]
        row["tasks"] += 1
        row["buildable"] += not missing[t.index]
        row["missing"].update({asset_group(f) for f in missing[t.index]})
    return out


def list_text(suite: str, listing: dict[str, dict]) -> str:
    lines = [f"LIBERO-Plus {suite}: category, tasks, buildable here, and what the others lack"]
    for cat, row in listing.items():
        why = ", ".join(f"{g} ({n} tasks)" for g, n in row["missing"].most_common(4))
        more = len(row["missing"]) - 4
        why += f", and {more} more asset groups" if more > 0 else ""
        lines.append(f"  {cat:<11} {row['tasks']:>5} tasks, {row['buildable']:>5} buildable"
                     + (f"; missing: {why}" if why else ""))
    total = sum(r["tasks"] for r in listing.values())
    lines.append(f"  {'total':<11} {total:>5} tasks, {sum(r['buildable'] for r in listing.values()):>5} buildable")
    return "\n".join(lines)


def plan(suite: str, categories: list[str], levels: list[int], per_category: int | None,
         seed: int = 0) -> tuple[list[lp.PlusTask], list[dict]]:
    """(tasks to run, tasks skipped with why). per_category None: every buildable task;
    else that many per category, drawn with `seed` from the buildable ones at `levels`."""
    missing = lp.buildable(suite)
    chosen, skipped = [], []
    for cat in categories:
        pool = [t for t in lp.tasks(suite) if t.category == cat and t.level in levels]
        skipped += [{"task": t.index, "name": t.name, "category": cat, "level": t.level,
                     "reason": "missing assets: " + ", ".join(missing[t.index][:3])
                     + (" ..." if len(missing[t.index]) > 3 else "")}
                    for t in pool if missing[t.index]]
        ok = [t for t in pool if not missing[t.index]]
        if per_category is not None and len(ok) > per_category:
            rng = np.random.default_rng([seed, list(lp.CATEGORIES).index(cat)])
            ok = [ok[i] for i in sorted(rng.choice(len(ok), per_category, replace=False))]
        chosen += ok
    # tasks sharing a built scene run back to back (the Runner retargets it)
    return sorted(chosen, key=lambda t: (lp.scene_key(t), t.index)), skipped


def tables(records: list[dict]) -> dict:
    """A row per task, and successes per category and per level with Wilson intervals."""
    def by(key) -> dict:
        groups: dict = {}
        for r in records:
            s, n = groups.get(key(r), (0, 0))
            groups[key(r)] = (s + r["success"], n + 1)
        return {str(k): rate_cell(s, n) for k, (s, n) in sorted(groups.items())}

    rows = [{"task": int(r["task"]), "name": r["name"], "category": r["axis"], "level": r["level"],
             "success": r["success"], "steps": r["steps"], "instruction": r["instruction"]} for r in records]
    return {"tasks": rows, "by_category": by(lambda r: r["axis"]), "by_level": by(lambda r: r["level"])}


def evaluate_plus(policy: str, out: str | Path, suite: str, categories: str | list[str] | None = None,
                  levels: str = "1-5", per_category: int | None = 10, seed: int = 0,
                  wam: str | None = None, image_size: int | None = None, replan: int | None = None,
                  horizon: int | None = None, render_all: bool = False, overwrite: bool = False,
                  videos: int = 0, executor: Executor = Executor()) -> dict:
    """Run `policy` once on each chosen LIBERO-Plus task of `suite` (per_category None: all
    buildable ones) and write `out` (results.json with the per-task rows, per-category and
    per-level tables and the skipped tasks; `videos` rollouts spread over the tasks, as the
    policy saw them, under videos/, named by task index and category); returns the results."""
    from wp_data.sim.envs.perturb import parse_levels
    lp.check_suite(suite)
    cats = categories if isinstance(categories, list) else lp.parse_categories(categories)
    if unknown := [c for c in cats if c not in lp.CATEGORIES]:
        raise UserError(f"--categories: unknown {unknown}; known: {', '.join(lp.CATEGORIES)}")
    level_list = parse_levels(levels)
    if per_category is not None and per_category < 1:
        raise UserError("--tasks-per-category must be at least 1")
    chosen, skipped = plan(suite, cats, level_list, per_category, seed)
    if not chosen:
        raise UserError(f"LIBERO-Plus {suite}: no buildable task in categories {','.join(cats)} at levels "
                        f"{levels} ({len(skipped)} skipped for missing assets; see --list)")
    cfg = EvalConfig(policy=policy, wam=wam, image_size=image_size or render_size(policy, 128), replan=replan, render_all=render_all,
                     horizon=horizon, seed=seed, suite=suite, benchmark="libero-plus")
    trials = with_videos([Trial(str(t.index), t.category, t.level, 0, seed + t.index, name=t.name) for t in chosen],
                         videos)
    from wp_data.policies.adapters import input_folders
    with claim_output(out, "eval", inputs=input_folders(policy, wam), overwrite=overwrite) as out:
        try:
            with staged_dir(out, "eval") as tmp:
                records, wall = run_trials(cfg, trials, executor)
                extra = {"benchmark": "libero-plus", "categories": cats, "levels": level_list,
                         "tasks_per_category": per_category, **tables(records), "skipped": skipped,
                         "skipped_by_category": dict(Counter(s["category"] for s in skipped))}
                return write_results(tmp, cfg, records, wall, executor.workers, extra)
        except OSError as e:
            raise UserError(f"{out}: cannot write the results ({e.strerror or e}); nothing was left behind") from None


def plus_table(result: dict) -> str:
    """The per-category and per-level tables as markdown (for the CLI)."""
    lines = ["| category | successes / trials | rate | 95% CI |", "|---|---|---|---|"]
    for cat, c in result["by_category"].items():
        lines.append(f"| {cat} | {c['successes']} / {c['trials']} | {c['rate']:.2f} | {c['ci95'][0]:.2f}-{c['ci95'][1]:.2f} |")
    lines += ["", "| level | successes / trials | rate | 95% CI |", "|---|---|---|---|"]
    for lv, c in result["by_level"].items():
        lines.append(f"| {lv} | {c['successes']} / {c['trials']} | {c['rate']:.2f} | {c['ci95'][0]:.2f}-{c['ci95'][1]:.2f} |")
    if result.get("skipped_by_category"):
        lines += ["", "skipped (cannot be built here): " + json.dumps(result["skipped_by_category"])]
    return "\n".join(lines) + "\n"
