"""The eval stage: `evaluate` (one suite or the robosuite tasks) and `evaluate_suites`, and the
pool that runs trials (`run_trials`: worker processes, each with its own environments and its own
policy; a ws:// policy gets one connection per worker).

With a LIBERO suite (`--suite libero_object`, or a LIBERO-PRO suite such as
`libero_object_swap`), tasks are the suite's task ids and LIBERO's protocol holds: episode
e starts from the suite's fixed init state e (in order), 10 waiting steps come first, the
policy then has the suite's max steps (spatial 220, object 280, goal 300, libero_10 520),
and success is the env's own predicate. One env per task and worker, reused across
episodes.

Outputs in OUT (`results.write_results`): results.json, results.md (the table), results.png
(rate against level per axis), videos/*.mp4 (K rollouts), trials.jsonl.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from wp_data.core.errors import UserError
from wp_data.core.executor import Executor, PerWorker
from wp_data.core.outputs import claim_output, staged_dir
from wp_data.policies.adapters import render_size
from wp_data.sim.evaluation.plan import EvalConfig, Trial, check_init_states, plan_trials
from wp_data.sim.evaluation.results import write_results
from wp_data.sim.evaluation.runner import Runner


def _open_runner(cfg: EvalConfig, torch_threads: int) -> Runner:
    """A worker's envs and policy, built once and run for each of its trials."""
    import torch
    # one process per core's share: with 2 workers on 2 cores, each worker's default 2 torch
    # threads spun against the other's physics and rendering (measured: policy and WAM 17-34%
    # of an episode instead of 6%, docs/sim.md)
    torch.set_num_threads(torch_threads)
    return Runner(cfg, cores=torch_threads)


def _run_trial(runner: Runner, trial: Trial) -> dict:
    return runner.run(trial)


def run_trials(cfg: EvalConfig, trials: list[Trial], executor: Executor = Executor(),
               progress: bool = True) -> tuple[list[dict], float]:
    """Run every trial (in `executor`'s worker processes); returns (records in trial order, wall seconds)."""
    from tqdm import tqdm
    bar = tqdm(total=len(trials), desc="eval", unit="ep", file=sys.stderr, disable=not progress)
    start = time.perf_counter()
    records, ok = [], 0
    import torch
    threads = torch.get_num_threads()   # this process's, given back when the trials are done
    # this process runs trials too, and loads the policy first: one that cannot load fails once, clearly.
    # The bar moves as each trial ends (records come back in trial order, and this process's own
    # trials, taken from the back, all come back at the end). This process's envs (GL contexts,
    # ~1 GB a LIBERO scene) and sockets close when its trials are done.
    runner = PerWorker(_open_runner, (cfg, max(1, (os.cpu_count() or 1) // executor.workers)))
    results = executor.map(_run_trial, [(t,) for t in trials], worker=runner, parent_works=True,
                           on_done=lambda i: bar.update(1))
    try:
        for rec in results:
            records.append(rec)
            ok += rec["success"]
            bar.set_postfix(success=f"{ok}/{len(records)}")
    finally:
        results.close()
        bar.close()
        torch.set_num_threads(threads)
    return records, time.perf_counter() - start


def evaluate(policy: str, out: str | Path, tasks: list[str] | None = None, axes: list[str] = ("none",),
             levels: list[int] | str = "1-5", episodes: int = 10, videos: int = 0,
             wam: str | None = None, image_size: int | None = None, replan: int | None = None,
             render_all: bool = False, horizon: int | None = None, seed: int = 0, suite: str | None = None,
             overwrite: bool = False, first_init: int = 0, executor: Executor = Executor()) -> dict:
    """Evaluate `policy` on every (task, axis, level) `episodes` times and write `out`
    (results.json, results.md, plots, videos); returns the results. `levels` is a list or
    the CLI's text form (`1-5`, `1,3,5`); axis `none` always runs level 0. With `suite` (a
    LIBERO or LIBERO-PRO suite), `tasks` are task ids (text like `0-9`, default all) and
    LIBERO's protocol applies; otherwise robosuite tasks (default lift). `first_init` (a
    suite only) starts the episodes at that init state instead of 0: a policy's own training
    scenes (the LIBERO demo records from init state 10). `executor` runs the trials (`workers`
    processes, this one among them). `out` follows the output rule (`wp_data.core.outputs`)."""
    from wp_data.sim.envs.perturb import AXES, parse_levels
    if unknown := [a for a in axes if a not in AXES and a != "none"]:
        raise UserError(f"--axes: unknown axis {unknown}; known: none, {', '.join(AXES)}")
    if episodes < 1:
        raise UserError("--episodes must be at least 1")
    if suite:
        from wp_data.sim.envs.libero_env import get_suite, parse_tasks, suites_with_init_states
        if suite not in suites_with_init_states():
            get_suite(suite)   # an unknown name: its own error
            raise UserError(f"--suite {suite}: the package ships no init states for it; suites "
                            f"that have them: {', '.join(suites_with_init_states())}")
        tasks = [str(i) for i in parse_tasks(",".join(tasks) if tasks else None, get_suite(suite).get_num_tasks())]
        check_init_states(suite, tasks, first_init, episodes)
        image_size = image_size or render_size(policy, 128)   # else LIBERO's own demos' 128 px
    else:
        if first_init:
            raise UserError("--first-init picks a LIBERO suite's init states: it needs --suite")
        tasks, image_size = list(tasks or ["lift"]), image_size or render_size(policy, 64)
    cfg = EvalConfig(policy=policy, wam=wam, image_size=image_size, replan=replan, render_all=render_all,
                     horizon=horizon, seed=seed, suite=suite)
    levels = parse_levels(levels if isinstance(levels, str) else ",".join(map(str, levels)))
    from wp_data.policies.adapters import input_folders
    with claim_output(out, "eval", inputs=input_folders(policy, wam), overwrite=overwrite) as out:
        # staged: a failed run (a full disk) leaves nothing, and a rerun replaces the old
        # run's files, videos included, keeping only what a user added
        trials = plan_trials(tasks, list(axes), levels, episodes, cfg.seed, videos, cfg.suite, first_init)
        try:
            with staged_dir(out, "eval") as tmp:
                records, wall = run_trials(cfg, trials, executor)
                return write_results(tmp, cfg, records, wall, executor.workers)
        except OSError as e:
            raise UserError(f"{out}: cannot write the results ({e.strerror or e}); nothing was left behind") from None


def evaluate_suites(policy: str, suites: list[str], out: str | Path, tasks: list[str] | None = None,
                    axes: list[str] = ("none",), levels: list[int] | str = "1-5", episodes: int = 10,
                    wam: str | None = None, image_size: int | None = None, horizon: int | None = None,
                    seed: int = 0, overwrite: bool = False, executor: Executor = Executor()) -> dict[str, dict]:
    """`evaluate` on each LIBERO (or LIBERO-PRO) suite in turn, into `out/<suite>`, with the
    same arguments; returns the results by suite."""
    if not suites:
        raise UserError("evaluate_suites: no suites given")
    return {suite: evaluate(policy, Path(out) / suite, tasks=tasks, axes=axes, levels=levels, episodes=episodes,
                            wam=wam, image_size=image_size, horizon=horizon, seed=seed,
                            suite=suite, overwrite=overwrite, executor=executor)
            for suite in suites}
