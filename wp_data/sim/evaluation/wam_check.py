"""The tiny WAM's held-out error on LIBERO scenes, per perturbation axis.

For each axis (at one level; `none` is the nominal scene) the scripted expert runs from
held-out init states of each task, perturbed as `wp-data eval` perturbs them; every
`stride`-th frame t is rendered with the frame t + horizon (clamped at the episode's end,
as in `wam train`), and the WAM's predicted future latent is scored against the latent of
that future frame, next to the trivial baseline of copying the current latent. A ratio
near 1 means the WAM predicts no better than "nothing changes" on that axis: priors from
it carry little there, which helps explain a closed-loop result.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from wp_data import outputs
from wp_data.errors import UserError


def _frames(task, run, rows: list[int]) -> dict[str, np.ndarray]:
    """The observation at each row of a rollout (upright, through the perturbation's hooks)."""
    from robosuite.utils.transform_utils import quat2axisangle
    sim = task.robosuite_env.sim
    images, states = {"agentview": [], "wrist": []}, []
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


def _task_sums(job: tuple) -> dict[str, list]:
    """Per axis for one task: model SSE, copy SSE, elements, frames."""
    from wp_data.sim.envs.libero_env import LiberoTask
    from wp_data.sim.recording.libero_record import rollout, task_goal
    from wp_data.sim.envs.perturb import Perturbation
    from wp_data.wam.tiny import TinyWam
    wam, suite, task_id, axes, level, episodes, first_init, stride, image_size = job
    model = TinyWam.load(wam)
    sums = {a: [0.0, 0.0, 0, 0] for a in axes}
    task = LiberoTask(suite, task_id, image_size, cameras=("agentview", "wrist"))
    try:
        goal = task_goal(task)
        for axis in axes:
            for e in range(episodes):
                init = first_init + e
                pert = Perturbation(axis, 0 if axis == "none" else level, 1000 * task_id + init)
                run = rollout(task, init, goal, perturbation=pert)
                n = len(run.actions)
                rows = list(range(0, n, stride))
                future = [min(t + model.spec.horizon, n - 1) for t in rows]
                model_sse, copy_sse, count = _errors(model, _frames(task, run, rows), _frames(task, run, future),
                                                     task.instruction)
                s = sums[axis]
                s[0], s[1], s[2], s[3] = s[0] + model_sse, s[1] + copy_sse, s[2] + count, s[3] + len(rows)
    finally:
        task.close()
    return sums


def wam_error_by_axis(wam: str | Path, suite: str, out: str | Path, tasks: list[int] | None = None,
                      axes: list[str] = ("none", "camera", "light", "background"), level: int = 3,
                      episodes: int = 1, first_init: int = 40, stride: int = 8, image_size: int = 64,
                      workers: int = 1) -> dict:
    """Score the tiny WAM at `wam` per axis (see the module doc) and write `out` (JSON):
    per axis the frames scored, the future-latent MSE, the MSE of copying the current
    latent, and their ratio. Episodes use init states `first_init`, `first_init + 1`, ...
    of each task (default all tasks the expert covers), which the demos should not use.
    `workers` tasks run at a time; the sums add up in task order whatever `workers` is."""
    from wp_data.executor import Executor
    from wp_data.sim.envs.libero_env import get_suite, parse_tasks
    from wp_data.sim.envs.libero_experts import expert_tasks
    from wp_data.wam.tiny import TinyWam
    if stride < 1 or episodes < 1:
        raise UserError("wam_error_by_axis: stride and episodes must be at least 1")
    model = TinyWam.load(wam)   # fails here, not in a worker, on a bad path
    ids = expert_tasks(suite, parse_tasks(",".join(map(str, tasks)), get_suite(suite).get_num_tasks())
                       if tasks is not None else None)
    jobs = [(str(wam), suite, t, tuple(axes), level, episodes, first_init, stride, image_size) for t in ids]
    sums = {a: [0.0, 0.0, 0, 0] for a in axes}
    from tqdm import tqdm
    per_task = Executor(workers=workers).map(_task_sums, [(j,) for j in jobs])   # in task order
    for task_sums in tqdm(per_task, total=len(jobs), desc="WAM error per axis", unit="task", file=sys.stderr):
        for a, (m, cp, c, f) in task_sums.items():
            s = sums[a]
            s[0], s[1], s[2], s[3] = s[0] + m, s[1] + cp, s[2] + c, s[3] + f
    by_axis = {a: {"frames": f, "future_latent_mse": m / c, "future_latent_mse_copy_current": cp / c,
                   "ratio": m / cp if cp else None}
               for a, (m, cp, c, f) in sums.items()}
    result = {"version": 1, "wam": str(Path(wam).resolve()), "suite": suite, "tasks": ids, "level": level,
              "episodes_per_task": episodes, "first_init": first_init, "stride": stride,
              "horizon": model.spec.horizon, "by_axis": by_axis}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    outputs.write_json(out, result)
    return result


def format_table(result: dict) -> list[str]:
    """Markdown rows of a `wam_error_by_axis` result."""
    lines = ["| axis | frames | WAM future-latent MSE | copy current latent | WAM / copy |", "|---|---|---|---|---|"]
    for axis, r in sorted(result["by_axis"].items(), key=lambda kv: (kv[0] != "none", kv[0])):
        name = "nominal (none)" if axis == "none" else f"{axis} L{result['level']}"
        ratio = "-" if r["ratio"] is None else f"{r['ratio']:.2f}"
        lines.append(f"| {name} | {r['frames']} | {r['future_latent_mse']:.4g} | "
                     f"{r['future_latent_mse_copy_current']:.4g} | {ratio} |")
    return lines
