"""What every robosuite-family env shares (the embedded robosuite tasks, LIBERO, LIBERO-Pro,
LIBERO-Plus): the robot as data (wp_data/embodiments/), the camera check, the step, the
frames (drawn at once, turned upright, then the perturbation hooks), the observation and
closing. A subclass builds `self.env` (whose `.sim` is robosuite's MjSim), sets `image_size`,
`cameras`, `instruction`, `image_hooks` and `_raw`, and defines `reset` and `state`.
"""
from __future__ import annotations

import numpy as np

from wp_data.core.errors import UserError
from wp_data.embodiments import Embodiment as Robot
from wp_data.sim.envs import Embodiment
from wp_data.sim.envs.rendering import CameraThreads


class RobosuiteEnv:
    robot_spec: Robot                        # set by the subclass: its robot's embodiment file
    embodiment: Embodiment
    _drawing: CameraThreads | None = None    # made on the first frame, closed with the env

    def __init_subclass__(cls, **kw) -> None:
        super().__init_subclass__(**kw)
        if "robot_spec" in cls.__dict__:
            cls.embodiment = Embodiment.of(cls.robot_spec)

    def check_cameras(self, cameras: tuple[str, ...]) -> tuple[str, ...]:
        known = self.robot_spec.sim.cameras
        for cam in cameras:
            if cam not in known:
                raise UserError(f"unknown camera {cam!r}; known: {', '.join(known)}")
        return tuple(cameras)

    def step(self, action: np.ndarray, render: bool = True) -> dict:
        """One action (clipped to the controller's [-1, 1]); with render=False the images are left out."""
        dim = self.embodiment.action_dim
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[:dim], -1.0, 1.0)
        self._raw, _, _, _ = self.env.step(action)
        return self.observation(render)

    @property
    def raw(self) -> dict:
        """robosuite's own observation dict (object poses: privileged, for the experts)."""
        return self._raw

    def _camera_threads(self) -> CameraThreads:
        if self._drawing is None:
            self._drawing = CameraThreads()
        return self._drawing

    def open_cameras(self) -> None:
        cams = self.robot_spec.sim.cameras
        self._camera_threads().open(self.env.sim, [cams[c] for c in self.cameras])

    def raw_frames(self, cameras: list[str]) -> list[np.ndarray]:
        """Each camera's frame as MuJoCo renders it (OpenGL rows), drawn at once (`CameraThreads`)."""
        cams = self.robot_spec.sim.cameras
        return self._camera_threads().render(self.env.sim, self.image_size, [cams[c] for c in cameras])

    def render_raw(self, camera: str) -> np.ndarray:
        """The frame as robosuite renders it, no perturbation hooks (what LIBERO's HDF5 files hold
        under `macros_image_convention: opengl`)."""
        return self.raw_frames([camera])[0]

    def frames(self, cameras: list[str]) -> dict[str, np.ndarray]:
        """Each camera's frame upright (the robot's `image_flip`), after the perturbation hooks."""
        rotate = self.robot_spec.sim.image_flip == "rotate_180"
        out = {}
        for camera, raw in zip(cameras, self.raw_frames(cameras)):
            img = np.ascontiguousarray(raw[::-1, ::-1] if rotate else raw[::-1])
            for hook in self.image_hooks:
                img = hook(camera, img)
            out[camera] = img
        return out

    def render(self, camera: str) -> np.ndarray:
        return self.frames([camera])[camera]

    def observation(self, render: bool = True) -> dict:
        obs = self.frames(list(self.cameras)) if render else {}
        obs.update({name: obs[cam] for name, cam in self.robot_spec.sim.aliases.items() if cam in obs})
        obs["state"] = self.state()
        obs["instruction"] = self.instruction
        return obs

    def close(self) -> None:
        if self._drawing is not None:
            self._drawing.close()
        self.env.close()
