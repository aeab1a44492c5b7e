"""The trial plan: what an evaluation runs (its config, and every task x axis x level x episode).

Episode seeds are shared across axes and levels, so every cell starts from the same initial
states (paired, as LIBERO-Plus does); with a LIBERO suite, episode e is the suite's init state e.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from wp_data.core.errors import UserError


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
