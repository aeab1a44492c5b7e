"""Simulated environments and their scripted experts: robosuite tasks, LIBERO, perturbations."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Protocol

import numpy as np


@dataclass(frozen=True)
class Embodiment:
    """What a simulated robot takes and gives, declared by its adapter: the action and state
    it uses (by name) and the cameras an observation can carry; `aliases` are further names
    under which a rendered camera appears (LIBERO's dataset layout)."""
    action_names: tuple[str, ...]
    state_names: tuple[str, ...]
    cameras: tuple[str, ...]
    aliases: tuple[tuple[str, str], ...] = ()      # (name, rendered camera)

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @classmethod
    def of(cls, robot: Any) -> Embodiment:
        """A simulated robot's (wp_data/embodiments/, its `sim` section), cameras in the WAM's
        view order (World Pilot's request order: wrist first)."""
        sim = robot.sim
        cameras = tuple(dict.fromkeys([*sim.wam_views.values(), *sim.cameras]))
        return cls(tuple(sim.action_names), tuple(sim.state_names), cameras, tuple(sim.aliases.items()))

    def rendered(self, camera: str) -> str | None:
        """The rendered camera behind `camera` (itself, or an alias's), None when there is none."""
        return camera if camera in self.cameras else dict(self.aliases).get(camera)


class EnvPerturbation(Protocol):
    """What an env asks of a perturbation (wp_data.sim.envs.perturb.Perturbation): whether it
    acts, and its hooks around a reset (before: the scene a seeded reset builds; after: the
    loaded state, and `image_hooks` for every frame)."""
    active: bool

    def before_reset(self, env: SimEnv) -> None: ...

    def after_reset(self, env: SimEnv) -> None: ...


class SimEnv(Protocol):
    """A simulated environment the evaluator, the recorders and the perturbations drive:
    `SimTask` (robosuite, wp_data.sim.envs.tasks) and `LiberoTask` (wp_data.sim.envs.libero_env).

    Observations are dicts: each camera by name (uint8 HxWx3, upright; only the `cameras`
    rendered), `state` (float32), `instruction`; `embodiment` declares their names and sizes
    and the action's (the robosuite and LIBERO Panda: 7-D OSC_POSE deltas, 8-D state).
    """
    embodiment: Embodiment      # action, state and camera names the adapter declares
    robot_spec: Any             # the robot's file in wp_data/embodiments/ (its `sim` section)
    fixed_init_states: bool     # episodes start from a suite's recorded states, not a seed:
    #                             perturbations then act after the state is loaded
    table_z: float              # table height (m), the camera axis' pivot
    cameras: tuple[str, ...]    # rendered into each observation; the caller may change it
    instruction: str
    image_hooks: list[Callable[[str, np.ndarray], np.ndarray]]   # applied to every rendered frame
    env: Any                    # the underlying robosuite / LIBERO env (its `sim`)
    robot: Any                  # its robosuite robot

    def reset(self, episode: int, perturbation: EnvPerturbation | None = None, /) -> dict:
        """Restore the nominal scene, start episode `episode` (a seed, or an init state's
        index when `fixed_init_states`), apply `perturbation`; the first observation."""
        ...

    def step(self, action: np.ndarray, render: bool = True) -> dict:
        """One action (`embodiment.action_dim`); with render=False the images are left out of the observation."""
        ...

    def success(self) -> bool: ...

    @property
    def raw(self) -> dict:
        """The simulator's own observation dict (privileged object poses, for the experts)."""
        ...

    def state(self) -> np.ndarray: ...

    def render(self, camera: str) -> np.ndarray: ...

    def observation(self, render: bool = True) -> dict: ...

    def open_cameras(self) -> None:
        """Draw `cameras` at once from now on, each on a thread of its own (GL contexts,
        `wp_data.sim.envs.rendering.CameraThreads`); without it they are drawn one after
        another. The evaluator calls it as it builds a scene, where its process has a core to spare."""
        ...

    def close(self) -> None: ...
