"""The tiny WAM's held-out error on LIBERO scenes, per perturbation axis.

For each axis (at one level; `none` is the nominal scene) the scripted expert runs from
held-out init states of each task, perturbed as `wp-data eval` perturbs them; every
`stride`-th frame t is rendered with the frame t + horizon (clamped at the episode's end,
as in `wam train`), and the WAM's predicted future latent is scored against the latent of
that future frame, next to the trivial baseline of copying the current latent. A ratio
near 1 means the WAM predicts no better than "nothing changes" on that axis: priors from
it carry little there, which helps explain a closed-loop result.

`wam_error_by_category` scores it the same way on LIBERO-Plus's own perturbed tasks, per
category (the expert on each task's scene, its sensor noise on the frames).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from wp_data.core import outputs
from wp_data.core.errors import UserError
from wp_data.core.executor import Executor


def _frames(task, run, rows: list[int]) -> dict[str, np.ndarray]:
    """The observation at each row of a rollout (upright, through the perturbation's hooks)."""
    from robosuite.utils.transform_utils import quat2axisangle
    sim = task.robosuite_env.sim
    images, states = {cam: [] for cam in task.cameras}, []
    for t in rows:
        sim.set_state_from_flattened(run.states[t])
        sim.forward()
        for cam, img in task.frames(list(images)).items():
            images[cam].append(img)
        o = run.obs[t]
        states.append(np.concatenate([o["robot0_eef_pos"], quat2axisangle(o["robot0_eef_quat"]),
                                      o["robot0_gripper_qpos"]]))
    return {"images": {k: np.stack(v) for k, v in images.items()}, "state": np.array(states, np.float32)}


def _errors(wam, now: dict, future: dict, instruction: str) -> tuple[float, float, int]:
    """Summed squared errors (model, copy current) and the element count of one episode."""
    import torch
    from wp_data.wam.live import LIVE_CAMERA
    from wp_data.wam.transform import input_transform
    transform = input_transform(wam.spec, LIVE_CAMERA, "upright", now["state"].shape[1], "state")
    texts = [instruction] * len(now["state"])
    batch = transform.apply(now["images"], now["state"], texts)
    target = transform.apply(future["images"], future["state"], texts)
    with torch.inference_mode():
        z, z_future = wam.net.encode(wam.images(batch)), wam.net.encode(wam.images(target))
        pred = wam.net(z, wam.condition(batch))[0]
    return float(((pred - z_future) ** 2).sum()), float(((z - z_future) ** 2).sum()), z.numel()


def _score(model, task, run, stride: int) -> tuple[float, float, int, int]:
    """One rollout's model SSE, copy SSE, elements and frames scored (every `stride`-th)."""
    n = len(run.actions)
    rows = list(range(0, n, stride))
    future = [min(t + model.spec.horizon, n - 1) for t in rows]
    model_sse, copy_sse, count = _errors(model, _frames(task, run, rows), _frames(task, run, future), task.instruction)
    outputs.require_finite(np.array([model_sse, copy_sse]),
                           f"WAM error on {task.suite_name} task {task.task_id} ({task.name}), init state {run.init_index}")
    return model_sse, copy_sse, count, len(rows)


def _add(sums: dict[str, list], key: str, part: tuple) -> None:
    s = sums.setdefault(key, [0.0, 0.0, 0, 0])
    for i, v in enumerate(part):
        s[i] += v


def _task_sums(job: tuple) -> dict[str, list]:
    """Per axis for one task: model SSE, copy SSE, elements, frames."""
    from wp_data.sim.envs.libero_env import LiberoTask
    from wp_data.sim.recording.libero_record import rollout, task_goal
    from wp_data.sim.envs.perturb import Perturbation
    from wp_data.wam.tiny import TinyWam
    wam, suite, task_id, axes, level, episodes, first_init, stride, image_size = job
    model = TinyWam.load(wam)
    sums = {a: [0.0, 0.0, 0, 0] for a in axes}
    task = LiberoTask(suite, task_id, image_size)   # every camera
    try:
        goal = task_goal(task)
        for axis in axes:
            for e in range(episodes):
                init = first_init + e
                pert = Perturbation(axis, 0 if axis == "none" else level, 1000 * task_id + init)
                _add(sums, axis, _score(model, task, rollout(task, init, goal, perturbation=pert), stride))
    finally:
        task.close()
    return sums


def _plus_sums(job: tuple) -> dict[str, list]:
    """Per category for LIBERO-Plus tasks that share one built scene (retargeted in turn)."""
    from wp_data.sim.envs.libero_plus_env import LiberoPlusTask
    from wp_data.sim.recording.libero_record import rollout, task_goal
    from wp_data.wam.tiny import TinyWam
    wam, suite, indexes, first_init, stride, image_size = job
    model = TinyWam.load(wam)
    sums: dict[str, list] = {}
    task = None
    try:
        for index in indexes:
            if task is None:
                task = LiberoPlusTask(suite, index, image_size)   # every camera
            else:
                task.retarget(index)
            run = rollout(task, first_init % len(task.init_states), task_goal(task))
            _add(sums, task.plus.category, _score(model, task, run, stride))
    finally:
        if task is not None:
            task.close()
    return sums


def _summed(fn, jobs: list[tuple], executor: Executor, desc: str, tasks: list[int]) -> dict[str, list]:
    """`fn` over the jobs (wherever `executor` runs them), their sums added up in job order; the bar
    counts tasks (`tasks[i]` in job i) as each job ends, in whatever order they end."""
    from tqdm import tqdm
    sums: dict[str, list] = {}
    with tqdm(total=sum(tasks), desc=desc, unit="task", file=sys.stderr) as bar:
        for job_sums in executor.map(fn, [(j,) for j in jobs], on_done=lambda i: bar.update(tasks[i])):
            for key, part in job_sums.items():
                _add(sums, key, part)
    return sums


def _by_key(sums: dict[str, list]) -> dict[str, dict]:
    return {k: {"frames": f, "future_latent_mse": m / c, "future_latent_mse_copy_current": cp / c,
                "ratio": m / cp if cp else None} for k, (m, cp, c, f) in sums.items()}


def wam_error_by_axis(wam: str | Path, suite: str, out: str | Path, tasks: list[int] | None = None,
                      axes: list[str] = ("none", "camera", "light", "background"), level: int = 3,
                      episodes: int = 1, first_init: int = 40, stride: int = 8, image_size: int = 64,
                      executor: Executor = Executor()) -> dict:
    """Score the tiny WAM at `wam` per axis (see the module doc) and write `out` (JSON):
    per axis the frames scored, the future-latent MSE, the MSE of copying the current
    latent, and their ratio. Episodes use init states `first_init`, `first_init + 1`, ...
    of each task (default all tasks the expert covers), which the demos should not use.
    The executor runs the tasks (`workers` at a time); the sums add up in task order whatever it is."""
    from wp_data.sim.envs.libero_env import get_suite, parse_tasks
    from wp_data.sim.envs.libero_experts import expert_tasks
    from wp_data.wam.tiny import TinyWam
    if stride < 1 or episodes < 1:
        raise UserError("wam_error_by_axis: stride and episodes must be at least 1")
    model = TinyWam.load(wam)   # fails here, not in a worker, on a bad path
    ids = expert_tasks(suite, parse_tasks(",".join(map(str, tasks)), get_suite(suite).get_num_tasks())
                       if tasks is not None else None)
    jobs = [(str(wam), suite, t, tuple(axes), level, episodes, first_init, stride, image_size) for t in ids]
    sums = _summed(_task_sums, jobs, executor, "WAM error per axis", [1] * len(jobs))
    by_axis = _by_key({a: sums[a] for a in axes})
    result = {"version": 1, "wam": str(Path(wam).resolve()), "suite": suite, "tasks": ids, "level": level,
              "episodes_per_task": episodes, "first_init": first_init, "stride": stride,
              "horizon": model.spec.horizon, "by_axis": by_axis}
    _write(out, result)
    return result


def wam_error_by_category(wam: str | Path, suite: str, out: str | Path, categories: list[str] | str | None = None,
                          levels: str = "1-5", per_category: int = 5, seed: int = 0, first_init: int = 40,
                          stride: int = 8, image_size: int = 64, executor: Executor = Executor()) -> dict:
    """The same score on LIBERO-Plus scenes: per category, the expert's episodes on
    `per_category` buildable tasks drawn with `seed` at `levels` (the eval's way of drawing),
    from init state `first_init` (modulo the task's init states: layout tasks ship one);
    `out` (JSON) has the shape of `wam_error_by_axis`'s, its `by_axis` keyed by category, and
    `benchmark: libero-plus`. Tasks sharing a built scene run in one job, which retargets it."""
    from wp_data.sim.envs import libero_plus as lp
    from wp_data.sim.evaluation.libero_plus_eval import plan
    from wp_data.sim.envs.perturb import parse_levels
    from wp_data.wam.tiny import TinyWam
    if stride < 1 or per_category < 1:
        raise UserError("wam_error_by_category: stride and per_category must be at least 1")
    model = TinyWam.load(wam)   # fails here, not in a worker, on a bad path
    lp.check_suite(suite)
    cats = categories if isinstance(categories, list) else lp.parse_categories(categories)
    if unknown := [c for c in cats if c not in lp.CATEGORIES]:
        raise UserError(f"wam_error_by_category: unknown categories {unknown}; known: {', '.join(lp.CATEGORIES)}")
    chosen, skipped = plan(suite, cats, parse_levels(levels), per_category, seed)
    if not chosen:
        raise UserError(f"LIBERO-Plus {suite}: no buildable task in categories {','.join(cats)} at levels {levels}")
    scenes: dict[str, list[int]] = {}
    for t in chosen:   # `plan` keeps a scene's tasks together
        scenes.setdefault(lp.scene_key(t), []).append(t.index)
    jobs = [(str(wam), suite, tuple(ix), first_init, stride, image_size) for ix in scenes.values()]
    sums = _summed(_plus_sums, jobs, executor, "WAM error per LIBERO-Plus category", [len(ix) for ix in scenes.values()])
    result = {"version": 1, "benchmark": "libero-plus", "wam": str(Path(wam).resolve()), "suite": suite,
              "tasks": [{"task": t.index, "name": t.name, "category": t.category, "level": t.level} for t in chosen],
              "levels": levels, "per_category": per_category, "seed": seed, "first_init": first_init,
              "stride": stride, "horizon": model.spec.horizon,
              "by_axis": _by_key({c: sums[c] for c in cats if c in sums})}
    _write(out, result)
    return result


def _write(out: str | Path, result: dict) -> None:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    outputs.write_json(out, result)


def format_table(result: dict) -> list[str]:
    """Markdown rows of a `wam_error_by_axis` or `wam_error_by_category` result."""
    plus = result.get("benchmark") == "libero-plus"   # its keys are categories, over levels
    lines = [f"| {'category' if plus else 'axis'} | frames | WAM future-latent MSE | copy current latent | WAM / copy |",
             "|---|---|---|---|---|"]
    for axis, r in sorted(result["by_axis"].items(), key=lambda kv: (kv[0] != "none", kv[0])):
        name = axis if plus else "nominal (none)" if axis == "none" else f"{axis} L{result['level']}"
        ratio = "-" if r["ratio"] is None else f"{r['ratio']:.2f}"
        lines.append(f"| {name} | {r['frames']} | {r['future_latent_mse']:.4g} | "
                     f"{r['future_latent_mse_copy_current']:.4g} | {ratio} |")
    return lines
