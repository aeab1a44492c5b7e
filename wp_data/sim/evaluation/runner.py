"""One process's trials: its policy and environments, and the closed loop of one trial.

Reset (seeded, perturbed) -> observation -> policy -> action chunk -> execute n steps (n =
--replan, default the whole chunk) -> query again, until the task's own success check fires or
the horizon ends. With a LIBERO suite, 10 waiting steps come first and the policy then has the
suite's max steps. Envs are built lazily and reused across episodes; images are rendered only
where a policy looks (before each query) or a video records.
"""
from __future__ import annotations

import os
import time
from dataclasses import asdict

import numpy as np

from wp_data.core.errors import UserError
from wp_data.sim.envs import SimEnv
from wp_data.sim.envs.perturb import Perturbation
from wp_data.policies.adapters import EvalPolicy
from wp_data.sim.evaluation.plan import EvalConfig, Trial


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
