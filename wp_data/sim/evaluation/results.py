"""An evaluation's results folder: results.json, results.md, results.png, trials.jsonl, videos/.

results.json holds per task, axis and level the successes, trials, rate and its 95% Wilson
interval; per axis; the total weighted by trials; throughput and where the episodes' time went.
"""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from wp_data.core.outputs import write_text
from wp_data.sim.evaluation.plan import EvalConfig
from wp_data.sim.evaluation.plots import plot_results
from wp_data.sim.evaluation.stats import summarize
from wp_data.sim.evaluation.video import write_video

RESULTS_VERSION = 1


def write_results(out: Path, cfg: EvalConfig, records: list[dict], wall_s: float, workers: int,
                  extra: dict | None = None) -> dict:
    """results.json (last), results.md, results.png, trials.jsonl and the videos; `extra` adds
    keys to results.json (a benchmark's own tables)."""
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(records)
    steps = sum(r["steps"] for r in records)
    videos = [write_video(out / "videos", r) for r in records if r.get("frames") is not None]
    write_text(out / "trials.jsonl", "".join(
        json.dumps({k: v for k, v in r.items() if k != "frames"}) + "\n" for r in records))
    write_text(out / "results.md", results_table(summary))
    plot_results(summary, out / "results.png")
    busy = sum(r["seconds"] for r in records)
    result = {"version": RESULTS_VERSION, "policy": cfg.policy, "suite": cfg.suite or "robosuite",
              "config": asdict(cfg), "workers": workers,
              "env_steps": steps, "wall_s": round(wall_s, 3),
              # wall: everything incl. starting workers and building scenes; per worker: inside episodes
              "env_steps_per_s": round(steps / wall_s, 2) if wall_s else None,
              "env_steps_per_s_per_worker": round(steps / busy, 2) if busy else None,
              "profile": profile(records),
              # each task's own instruction (the language axis rewords it per trial)
              "instructions": {r["task"]: r["instruction"] for r in reversed(records) if r["axis"] != "language"},
              **summary, "videos": [str(v.relative_to(out)) for v in videos], **(extra or {})}
    write_text(out / "results.json", json.dumps(result, indent=2))
    return result


def profile(records: list[dict]) -> dict:
    """Where the episodes' time went, summed over trials, and each part's share of it: reset
    (with LIBERO's wait steps), physics (stepping and the controller), render, the WAM, the
    policy's own compute and, for a remote policy, the transport (its round trips less the
    compute its server reports)."""
    total = {k: sum(r["profile"].get(k, 0.0) for r in records) for k in
             ("reset", "physics", "render", "policy", "wam", "server")}
    episodes = sum(r["seconds"] for r in records)
    remote = any("server" in r["profile"] for r in records)
    ipc = max(total["policy"] - total["server"], 0.0) if remote else 0.0
    parts = {"reset": total["reset"], "physics": total["physics"], "render": total["render"],
             "wam": total["wam"], "policy": max(total["policy"] - total["wam"] - ipc, 0.0), "ipc": ipc}
    parts["other"] = max(episodes - sum(parts.values()), 0.0)
    return {"seconds": {k: round(v, 3) for k, v in parts.items()},
            "share": {k: round(v / episodes, 4) if episodes else 0.0 for k, v in parts.items()}}


def results_table(summary: dict) -> str:
    """results.md: a row per (task, axis, level) cell, then per axis and the total."""
    lines = ["| task | axis | level | successes / trials | rate | 95% CI |", "|---|---|---|---|---|---|"]
    for c in sorted(summary["cells"], key=lambda c: (c["task"], c["axis"] != "none", c["axis"], c["level"])):
        lo, hi = c["ci95"]
        lines.append(f"| {c['task']} | {c['axis']} | {c['level']} | {c['successes']} / {c['trials']} | "
                     f"{c['rate']:.2f} | {lo:.2f}-{hi:.2f} |")
    lines += ["", "| axis | successes / trials | rate | 95% CI |", "|---|---|---|---|"]
    for axis, c in summary["by_axis"].items():
        lines.append(f"| {axis} | {c['successes']} / {c['trials']} | {c['rate']:.2f} | {c['ci95'][0]:.2f}-{c['ci95'][1]:.2f} |")
    t = summary["total"]
    lines.append(f"| **total** | {t['successes']} / {t['trials']} | {t['rate']:.2f} | {t['ci95'][0]:.2f}-{t['ci95'][1]:.2f} |")
    return "\n".join(lines) + "\n"
