"""Closed-loop evaluation in MuJoCo: tasks x perturbation axes x levels x episodes.

The loop per trial: reset (seeded, perturbed) -> observation -> policy -> action chunk ->
execute n steps (n = --replan, default the whole chunk) -> query again, until the task's
own success check fires or the horizon ends. Trials run in worker processes, each with its
own environments and its own policy (a ws:// policy gets one connection per worker).
Episode seeds are shared across axes and levels, so every cell starts from the same
initial states (paired, as LIBERO-Plus does).

With a LIBERO suite (`--suite libero_object`, or a LIBERO-PRO suite such as
`libero_object_swap`), tasks are the suite's task ids and LIBERO's protocol holds: episode
e starts from the suite's fixed init state e (in order), 10 waiting steps come first, the
policy then has the suite's max steps (spatial 220, object 280, goal 300, libero_10 520),
and success is the env's own predicate. One env per task and worker, reused across
episodes. Images are rendered only where a policy looks (before each query) or a video
records.

Outputs in OUT: results.json (per task, axis and level: successes, trials, rate and its
95% Wilson interval; per axis; total weighted by trials), results.md (the table),
results.png (rate against level per axis), videos/*.mp4 (K rollouts), trials.jsonl.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from wp_data.core.errors import UserError
from wp_data.core.executor import Executor
from wp_data.core.outputs import claim_output, staged_dir, staged_file, write_text
from wp_data.sim.envs import SimEnv
from wp_data.sim.envs.perturb import Perturbation
from wp_data.policies.adapters import EvalPolicy, render_size

RESULTS_VERSION = 1


@dataclass(frozen=True)
class Trial:
    task: str
    axis: str
    level: int
    episode: int
    seed: int
    video: bool = False
    name: str = ""      # a LIBERO-Plus task's official name (its `task` is the index)


@dataclass
class EvalConfig:
    policy: str
    wam: str | None = None
    image_size: int = 64
    replan: int | None = None        # steps executed per chunk; None = the whole chunk
    render_all: bool = False         # render both cameras even if the policy needs none
    horizon: int | None = None       # override every task's horizon (short smoke runs)
    seed: int = 0
    suite: str | None = None         # a LIBERO (or LIBERO-PRO) suite; None: the robosuite tasks
    benchmark: str | None = None     # "libero-plus": tasks are LIBERO-Plus task indexes of `suite`,
    #                                  axis and level their category and level (the scene carries them)


def plan_trials(tasks: list[str], axes: list[str], levels: list[int], episodes: int,
                seed: int = 0, videos: int = 0, suite: str | None = None, first_init: int = 0) -> list[Trial]:
    """Every (task, axis, level, episode); axis `none` runs once at level 0.

    With a LIBERO `suite`, `tasks` are task ids (strings) and episode e is init state e, for
    e in first_init .. first_init + episodes - 1."""
    from wp_data.sim.envs.tasks import task_spec
    names = tasks if suite else [task_spec(t).name for t in tasks]
    trials = []
    for ti, task in enumerate(names):
        for axis in axes:
            for level in ([0] if axis == "none" else levels):
                trials += [Trial(task, axis, level, e, seed + 1000 * ti + e)
                           for e in range(first_init, first_init + episodes)]
    return with_videos(trials, videos)


def with_videos(trials: list[Trial], videos: int) -> list[Trial]:
    """The trials, `videos` of them spread evenly over the list marked for a rollout video."""
    if not videos:
        return trials
    picks = set(np.linspace(0, len(trials) - 1, min(videos, len(trials))).round().astype(int).tolist())
    return [Trial(**{**asdict(t), "video": i in picks}) for i, t in enumerate(trials)]


class Runner:
    """Holds one process's policy and environments (built lazily, reused across trials)."""

    def __init__(self, cfg: EvalConfig, cores: int | None = None):
        from wp_data.policies.adapters import ALL_CAMERAS, make_policy
        self.cfg = cfg
        # cores this process has to itself: with two or more, the cameras are drawn at once
        # (each on a thread; with 2 workers on 2 cores measured no faster, and each built
        # scene then uploads itself again, ~1.4 s)
        self.cores = (os.cpu_count() or 1) if cores is None else cores
        self.policy: EvalPolicy = make_policy(cfg.policy, cfg.wam, seed=cfg.seed)
        self.all_cameras = ALL_CAMERAS   # what a video shows
        self.cameras = ALL_CAMERAS if cfg.render_all else tuple(c for c in ALL_CAMERAS if c in self.policy.cameras)
        self.envs: dict[tuple[str, int], SimEnv] = {}

    def env(self, task: str, distractors: int, cameras: tuple[str, ...]) -> SimEnv:
        """The trial's env, built or kept, rendering `cameras` (drawn at once where a core is spare)."""
        if self.cfg.benchmark == "libero-plus":
            env = self._plus_env(int(task), cameras)
        else:
            env = self._task_env(task, distractors, cameras)
        env.cameras = cameras
        if self.cores > 1:
            env.open_cameras()
        return env

    def _task_env(self, task: str, distractors: int, cameras: tuple[str, ...]) -> SimEnv:
        key = (task, distractors)
        if key not in self.envs:
            if self.cfg.suite:
                from wp_data.sim.envs.libero_env import LiberoTask
                self.envs[key] = LiberoTask(self.cfg.suite, int(task), self.cfg.image_size, cameras)
            else:
                from wp_data.sim.envs.tasks import SimTask
                self.envs[key] = SimTask(task, self.cfg.image_size, cameras=cameras, distractors=distractors)
        return self.envs[key]

    def _plus_env(self, index: int, cameras: tuple[str, ...]) -> SimEnv:
        """A LIBERO-Plus task's env: the built scene it shares with the last task (camera, robot,
        language and noise tasks of one base task) retargeted, else a new build (the old one closed)."""
        from wp_data.sim.envs.libero_plus import scene_key, tasks
        from wp_data.sim.envs.libero_plus_env import LiberoPlusTask
        key = (scene_key(tasks(self.cfg.suite)[index]), 0)
        if key in self.envs:
            if self.envs[key].task_id != index:
                self.envs[key].retarget(index)
        else:
            self.close_envs()   # one trial per task: keep one scene alive
            self.envs[key] = LiberoPlusTask(self.cfg.suite, index, self.cfg.image_size, cameras)
        return self.envs[key]

    def close_envs(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()

    def close(self) -> None:
        """The envs, and the policy's connections (a remote policy's or WAM's websocket)."""
        self.close_envs()
        close = getattr(self.policy, "close", None)
        if close is not None:
            close()

    def _start(self, env: SimEnv, trial: Trial, pert: Perturbation | None) -> tuple[dict, int, int]:
        """Reset for the trial: (first observation, policy steps allowed, wait steps run)."""
        if not self.cfg.suite:
            return env.reset(trial.seed, pert), self.cfg.horizon or env.spec.horizon, 0
        from wp_data.sim.envs.libero_env import WAIT_STEPS, max_steps
        env.reset(trial.episode, pert, render=False)
        return env.wait(WAIT_STEPS), self.cfg.horizon or max_steps(self.cfg.suite), WAIT_STEPS

    def run(self, trial: Trial) -> dict:
        # a LIBERO-Plus scene carries its own perturbation
        pert = None if self.cfg.benchmark else Perturbation(trial.axis, trial.level, trial.seed)
        cameras = self.all_cameras if trial.video else self.cameras
        env = self.env(trial.task, 0 if self.cfg.suite else pert.distractors, cameras)
        start = time.perf_counter()   # scene building is not part of the episode
        obs, horizon, waited = self._start(env, trial, pert)
        spent = {"reset": time.perf_counter() - start, "physics": 0.0, "render": 0.0, "policy": 0.0}
        before = dict(self.policy.seconds)
        self.policy.bind(env, trial.seed)
        if self.policy.io is not None:   # the policy's declared dims against the env's
            self.policy.io.check_env(env.embodiment, self.cfg.policy, self.cfg.suite or trial.task)
        self.policy.reset()
        action_dim = env.embodiment.action_dim
        frames = [_frame(obs, cameras)] if trial.video else None
        steps = queries = 0
        success = False
        while steps < horizon and not success:
            t0 = time.perf_counter()
            chunk = np.asarray(self.policy.act(obs), np.float64).reshape(-1, action_dim)
            spent["policy"] += time.perf_counter() - t0
            queries += 1
            if not len(chunk) or not np.isfinite(chunk).all():
                raise UserError(f"policy {self.cfg.policy}: empty or non-finite action chunk at step {steps} "
                                f"of {trial.task}/{trial.axis}/L{trial.level} episode {trial.episode}")
            todo = chunk[: self.cfg.replan or len(chunk)]
            for i, action in enumerate(todo):
                t0 = time.perf_counter()
                obs = env.step(action, render=False)
                t1 = time.perf_counter()
                spent["physics"] += t1 - t0
                steps += 1
                success = env.success()
                done = success or steps >= horizon
                # the frames inside an open-loop chunk are never looked at: render before a
                # query, and none after the episode's last step
                if frames is not None or (i == len(todo) - 1 and not done):
                    t1 = time.perf_counter()
                    obs = env.observation(render=True)
                    spent["render"] += time.perf_counter() - t1
                if frames is not None:
                    frames.append(_frame(obs, cameras))
                if done:
                    break
        spent.update({part: t - before.get(part, 0.0) for part, t in self.policy.seconds.items()})
        return {**asdict(trial), "success": bool(success), "steps": steps + waited, "queries": queries,
                "instruction": obs["instruction"], "seconds": time.perf_counter() - start,
                "profile": {k: round(v, 4) for k, v in spent.items()},
                "frames": np.stack(frames) if frames is not None else None}


def _frame(obs: dict, cameras: tuple[str, ...]) -> np.ndarray:
    """The rendered cameras side by side (a video frame)."""
    return np.concatenate([obs[c] for c in cameras if c in obs], axis=1)


_RUNNER: Runner | None = None


def _worker_init(cfg: EvalConfig, torch_threads: int) -> None:
    global _RUNNER
    import torch
    # one process per core's share: with 2 workers on 2 cores, each worker's default 2 torch
    # threads spun against the other's physics and rendering (measured: policy and WAM 17-34%
    # of an episode instead of 6%, docs/sim.md)
    torch.set_num_threads(torch_threads)
    _RUNNER = Runner(cfg, cores=torch_threads)


def _worker_run(trial: Trial) -> dict:
    return _RUNNER.run(trial)


def run_trials(cfg: EvalConfig, trials: list[Trial], workers: int = 1, progress: bool = True) -> tuple[list[dict], float]:
    """Run every trial (in `workers` processes); returns (records in trial order, wall seconds)."""
    global _RUNNER
    from tqdm import tqdm
    bar = tqdm(total=len(trials), desc="eval", unit="ep", file=sys.stderr, disable=not progress)
    start = time.perf_counter()
    records, ok = [], 0
    import torch
    threads = torch.get_num_threads()   # this process's, given back when the trials are done
    # this process runs trials too, and loads the policy first: one that cannot load fails once, clearly.
    # The bar moves as each trial ends (records come back in trial order, and this process's own
    # trials, taken from the back, all come back at the end)
    results = Executor(workers=workers).map(_worker_run, [(t,) for t in trials], setup=_worker_init,
                                            setup_args=(cfg, max(1, (os.cpu_count() or 1) // workers)),
                                            parent_works=True, on_done=lambda i: bar.update(1))
    try:
        for rec in results:
            records.append(rec)
            ok += rec["success"]
            bar.set_postfix(success=f"{ok}/{len(records)}")
    finally:
        bar.close()
        torch.set_num_threads(threads)
        if _RUNNER is not None:   # this process's envs (GL contexts, ~1 GB a LIBERO scene) and sockets go now
            _RUNNER.close()
            _RUNNER = None
    return records, time.perf_counter() - start


def wilson(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval for a success rate."""
    if trials == 0:
        return 0.0, 0.0
    p, n = successes / trials, trials
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def _cell(successes: int, trials: int) -> dict:
    lo, hi = wilson(successes, trials)
    return {"successes": successes, "trials": trials, "rate": successes / trials if trials else 0.0,
            "ci95": [round(lo, 4), round(hi, 4)]}


def summarize(records: list[dict]) -> dict:
    """Per (task, axis, level) cells, per axis and per task totals, and the trial-weighted total."""
    def group(key) -> dict:
        out: dict = {}
        for r in records:
            k = key(r)
            s, n = out.get(k, (0, 0))
            out[k] = (s + r["success"], n + 1)
        return out

    cells = [{"task": t, "axis": a, "level": lv, **_cell(s, n)}
             for (t, a, lv), (s, n) in group(lambda r: (r["task"], r["axis"], r["level"])).items()]
    return {
        "cells": cells,
        "by_axis": {a: _cell(s, n) for a, (s, n) in group(lambda r: r["axis"]).items()},
        "by_task": {t: _cell(s, n) for t, (s, n) in group(lambda r: r["task"]).items()},
        "total": _cell(sum(r["success"] for r in records), len(records)),
    }


def write_results(out: Path, cfg: EvalConfig, records: list[dict], wall_s: float, workers: int,
                  extra: dict | None = None) -> dict:
    """results.json (last), results.md, results.png, trials.jsonl and the videos; `extra` adds
    keys to results.json (a benchmark's own tables)."""
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(records)
    steps = sum(r["steps"] for r in records)
    videos = [_write_video(out / "videos", r) for r in records if r.get("frames") is not None]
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


def plot_results(summary: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    axes = sorted({c["axis"] for c in summary["cells"]} - {"none"}) or ["none"]
    fig, panels = plt.subplots(1, len(axes), figsize=(2.6 * len(axes), 2.6), squeeze=False, sharey=True)
    for ax, name in zip(panels[0], axes):
        for task in sorted({c["task"] for c in summary["cells"]}):
            cells = sorted((c for c in summary["cells"] if c["task"] == task and c["axis"] in (name, "none")),
                           key=lambda c: c["level"])
            if cells:
                lv = [c["level"] for c in cells]
                rate = np.array([c["rate"] for c in cells])
                err = np.array([[c["rate"] - c["ci95"][0], c["ci95"][1] - c["rate"]] for c in cells]).T
                ax.errorbar(lv, rate, yerr=err, marker="o", capsize=2, label=task)
        ax.set_title(name)
        ax.set_xlabel("level")
        ax.set_ylim(-0.05, 1.05)
    panels[0][0].set_ylabel("success rate")
    panels[0][-1].legend(fontsize=7)
    fig.tight_layout()
    with staged_file(path) as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)


def _write_video(folder: Path, rec: dict) -> Path:
    import av
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{rec['task']}_{rec['axis']}_L{rec['level']}_ep{rec['episode']}_{'ok' if rec['success'] else 'fail'}.mp4"
    frames = rec["frames"]
    with staged_file(path) as tmp, av.open(str(tmp), "w") as container:
        stream = container.add_stream("libx264", rate=20)
        stream.height, stream.width = frames.shape[1], frames.shape[2]
        stream.pix_fmt = "yuv420p"
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def evaluate(policy: str, out: str | Path, tasks: list[str] | None = None, axes: list[str] = ("none",),
             levels: list[int] | str = "1-5", episodes: int = 10, workers: int = 1, videos: int = 0,
             wam: str | None = None, image_size: int | None = None, replan: int | None = None,
             render_all: bool = False, horizon: int | None = None, seed: int = 0, suite: str | None = None,
             overwrite: bool = False, first_init: int = 0) -> dict:
    """Evaluate `policy` on every (task, axis, level) `episodes` times and write `out`
    (results.json, results.md, plots, videos); returns the results. `levels` is a list or
    the CLI's text form (`1-5`, `1,3,5`); axis `none` always runs level 0. With `suite` (a
    LIBERO or LIBERO-PRO suite), `tasks` are task ids (text like `0-9`, default all) and
    LIBERO's protocol applies; otherwise robosuite tasks (default lift). `first_init` (a
    suite only) starts the episodes at that init state instead of 0: a policy's own training
    scenes (the LIBERO demo records from init state 10). `out` follows the output rule
    (`wp_data.core.outputs`)."""
    from wp_data.sim.envs.perturb import AXES, parse_levels
    if unknown := [a for a in axes if a not in AXES and a != "none"]:
        raise UserError(f"--axes: unknown axis {unknown}; known: none, {', '.join(AXES)}")
    if episodes < 1 or workers < 1:
        raise UserError("--episodes and --workers must be at least 1")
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
                records, wall = run_trials(cfg, trials, workers)
                return write_results(tmp, cfg, records, wall, workers)
        except OSError as e:
            raise UserError(f"{out}: cannot write the results ({e.strerror or e}); nothing was left behind") from None



def check_init_states(suite: str, tasks: list[str], first_init: int, episodes: int) -> None:
    """Refuse init states a task does not ship (LiberoTask.reset would wrap around to state 0)."""
    from wp_data.sim.envs.libero_env import get_suite
    if first_init < 0:
        raise UserError(f"--first-init {first_init}: init states count from 0")
    s = get_suite(suite)
    for t in tasks:
        try:
            n = len(s.get_task_init_states(int(t)))
        except FileNotFoundError:
            continue   # LiberoTask names the missing file when it is built
        if first_init + episodes > n:
            raise UserError(f"suite {suite} task {t} ships {n} init states (0-{n - 1}); --first-init {first_init} "
                            f"with --episodes {episodes} asks for {first_init}-{first_init + episodes - 1}")


def evaluate_suites(policy: str, suites: list[str], out: str | Path, tasks: list[str] | None = None,
                    axes: list[str] = ("none",), levels: list[int] | str = "1-5", episodes: int = 10,
                    workers: int = 1, wam: str | None = None, image_size: int | None = None,
                    horizon: int | None = None, seed: int = 0, overwrite: bool = False) -> dict[str, dict]:
    """`evaluate` on each LIBERO (or LIBERO-PRO) suite in turn, into `out/<suite>`, with the
    same arguments; returns the results by suite."""
    if not suites:
        raise UserError("evaluate_suites: no suites given")
    return {suite: evaluate(policy, Path(out) / suite, tasks=tasks, axes=axes, levels=levels, episodes=episodes,
                            workers=workers, wam=wam, image_size=image_size, horizon=horizon, seed=seed,
                            suite=suite, overwrite=overwrite)
            for suite in suites}
