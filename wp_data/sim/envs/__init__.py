"""Simulated environments and their scripted experts: robosuite tasks, LIBERO, perturbations."""
from __future__ import annotations

from typing import Any, Callable, Protocol

import numpy as np


class SimEnv(Protocol):
    """A simulated environment the evaluator, the recorders and the perturbations drive:
    `SimTask` (robosuite, wp_data.sim.envs.tasks) and `LiberoTask` (wp_data.sim.envs.libero_env).

    Observations are dicts: `agentview`, `wrist` (uint8 HxWx3, upright; only the `cameras`
    rendered), `state` (8-D float32), `instruction`. Actions are 7-D OSC_POSE deltas.
    """
    fixed_init_states: bool     # episodes start from a suite's recorded states, not a seed:
    #                             perturbations then act after the state is loaded
    table_z: float              # table height (m), the camera axis' pivot
    cameras: tuple[str, ...]    # rendered into each observation; the caller may change it
    instruction: str
    image_hooks: list[Callable[[str, np.ndarray], np.ndarray]]   # applied to every rendered frame
    env: Any                    # the underlying robosuite / LIBERO env (its `sim`)
    robot: Any                  # its robosuite robot

    def reset(self, episode: int, perturbation: Any = None, /) -> dict:
        """Restore the nominal scene, start episode `episode` (a seed, or an init state's
        index when `fixed_init_states`), apply `perturbation`; the first observation."""
        ...

    def step(self, action: np.ndarray, render: bool = True) -> dict:
        """One 7-D action; with render=False the images are left out of the observation."""
        ...

    def success(self) -> bool: ...

    @property
    def raw(self) -> dict:
        """The simulator's own observation dict (privileged object poses, for the experts)."""
        ...

    def state(self) -> np.ndarray: ...

    def render(self, camera: str) -> np.ndarray: ...

    def observation(self, render: bool = True) -> dict: ...

    def close(self) -> None: ...
