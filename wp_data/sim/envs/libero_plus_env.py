"""One LIBERO-Plus task's env (a `SimEnv`), built by liberoplus's own env classes (its
`OffScreenRenderEnv`), so cameras, robot init poses, lights, textures and layouts are
upstream's by construction; the tasks, categories and setup are in
`wp_data.sim.envs.libero_plus`. What this module adds:

- Prompt: the BDDL's instruction (`env.language_instruction`); `Task.language` is built
  from the file name and carries the suffix ("... view 12 15 100 0 0 initstate 0").
- Robot init (`_view_0_0_100_0_0_initstate_N`): liberoplus builds the arm at its perturbed
  `init_qpos`, then `set_init_state` loads the base task's state and with it the base arm
  pose. As LIBERO-Plus's evaluation must, the arm is put back at the perturbed pose (at rest)
  after the state is loaded; objects keep the init state's placement.
- Sensor noise: on agentview only, on every frame rendered after the first `step` (upstream
  noises `reset()`'s and `step()`'s observations, not `set_init_state`'s), on the raw frame
  before it is turned upright, with upstream's corruption functions; fog and glass use the
  frame's size (as upstream later fixed) and fog `np.float64` (the wheel's `np.float_` is gone
  in NumPy 2).
- Images, state, embodiment, step and the 10 settling steps are LIBERO's
  (`LiberoFamilyEnv` in wp_data.sim.envs.libero_env).
"""
from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import numpy as np

from wp_data.core.errors import UserError
from wp_data.sim.envs import EnvPerturbation
from wp_data.sim.envs.libero_env import LiberoFamilyEnv
from wp_data.sim.envs.libero_plus import (MAGICKWAND_APT, PlusTask, view_params, init_variant, base_bddl,
                                          benchmark_suite, missing_files, noise_of, package_dir, scene_key, setup,
                                          tasks, wand_available)
from wp_data.sim.envs.robosuite_compat import reset_gripper


# -- sensor noise (agentview only) -------------------------------------------------------
def _plasma(mapsize: int, wibbledecay: float) -> np.ndarray:
    """Upstream's plasma_fractal (diamond-square), with NumPy 2's float64 for `np.float_`."""
    maparray = np.empty((mapsize, mapsize), dtype=np.float64)
    maparray[0, 0] = 0
    stepsize, wibble = mapsize, 100.0

    def wibbledmean(array):
        return array / 4 + wibble * np.random.uniform(-wibble, wibble, array.shape)

    while stepsize >= 2:
        corner = maparray[0:mapsize:stepsize, 0:mapsize:stepsize]
        square = corner + np.roll(corner, shift=-1, axis=0)
        square += np.roll(square, shift=-1, axis=1)
        maparray[stepsize // 2:mapsize:stepsize, stepsize // 2:mapsize:stepsize] = wibbledmean(square)
        dr = maparray[stepsize // 2:mapsize:stepsize, stepsize // 2:mapsize:stepsize]
        ul = maparray[0:mapsize:stepsize, 0:mapsize:stepsize]
        lt = dr + np.roll(dr, 1, axis=0) + ul + np.roll(ul, -1, axis=1)
        maparray[0:mapsize:stepsize, stepsize // 2:mapsize:stepsize] = wibbledmean(lt)
        tt = dr + np.roll(dr, 1, axis=1) + ul + np.roll(ul, -1, axis=0)
        maparray[stepsize // 2:mapsize:stepsize, 0:mapsize:stepsize] = wibbledmean(tt)
        stepsize //= 2
        wibble /= wibbledecay
    maparray -= maparray.min()
    return maparray / maparray.max()


def _fog(x, severity: int) -> np.ndarray:
    """Upstream's fog, cut to the frame's size (the wheel's assumes 256 px)."""
    c = [(0.5, 3), (1.0, 2.8), (1.5, 2.5), (2.0, 2.2), (2.5, 2.0), (3.0, 1.8), (3.5, 1.6),
         (4.0, 1.5), (4.5, 1.4), (5.0, 1.3)][severity - 1]
    x = np.array(x) / 255.
    h, w = x.shape[:2]
    size = max(256, 1 << (max(h, w) - 1).bit_length())   # upstream's 256, or larger frames' power of two
    max_val = x.max()
    x += c[0] * _plasma(size, c[1])[:h, :w][..., np.newaxis]
    return np.clip(x * max_val / (max_val + c[0]), 0, 1) * 255


def _glass(x, severity: int) -> np.ndarray:
    """Upstream's glass blur over the frame's size (the wheel's loops over 224 px)."""
    from skimage.filters import gaussian
    c = [(0.5, 1, 3), (0.7, 1, 3), (0.9, 2, 3), (1.0, 2, 2), (1.1, 3, 2), (1.3, 3, 2), (1.5, 4, 2),
         (1.8, 4, 2), (2.2, 5, 1), (2.5, 5, 1)][severity - 1]
    x = np.uint8(gaussian(np.array(x) / 255., sigma=c[0], channel_axis=-1) * 255)
    h, w = x.shape[:2]
    for _ in range(c[2]):
        for hh in range(h - c[1], c[1], -1):
            for ww in range(w - c[1], c[1], -1):
                dx, dy = np.random.randint(-c[1], c[1], size=(2,))
                hp, wp = hh + dy, ww + dx
                x[hh, ww], x[hp, wp] = x[hp, wp], x[hh, ww]
    return np.clip(gaussian(x / 255., sigma=c[0], channel_axis=-1), 0, 1) * 255


def corrupt(frame: np.ndarray, noise: int) -> np.ndarray:
    """Upstream's sensor noise `noise` (1-50) on a raw uint8 frame, as its ControlEnv applies it."""
    from PIL import Image
    from liberoplus.liberoplus.envs import env_wrapper as up
    img = Image.fromarray(frame)
    if noise <= 10:
        return up.motion_blur(img, severity=noise)
    if noise <= 20:
        out = up.gaussian_blur(img, severity=noise - 10)
    elif noise <= 30:
        out = up.zoom_blur(img, severity=noise - 20)
    elif noise <= 40:
        out = _fog(img, noise - 30)
    else:
        out = _glass(img, noise - 40)
    return out.astype(np.uint8)


# -- one task's env ----------------------------------------------------------------------
class LiberoPlusTask(LiberoFamilyEnv):
    """One LIBERO-Plus task's env, built by liberoplus's `OffScreenRenderEnv` and reset to the
    task's init states (`LiberoTask`'s interface: a `SimEnv`).

    `reset(i)` loads init state i (modulo their number; layout tasks have one), keeps a
    robot-init task's perturbed arm pose, and returns the observation: `agentview`, `wrist`
    (uint8 HxWx3 upright; only `cameras`), `state` (8-D), `instruction` (the BDDL's).
    """

    def __init__(self, suite: str, index: int, image_size: int = 128, cameras: tuple[str, ...] | None = None):
        all_tasks = tasks(suite)
        if not 0 <= int(index) < len(all_tasks):
            raise UserError(f"LIBERO-Plus {suite} has tasks 0-{len(all_tasks) - 1}, not {index}")
        self.plus = all_tasks[int(index)]
        self.suite_name, self.task_id, self.name = suite, self.plus.index, self.plus.name
        if missing := missing_files(self.plus):
            raise UserError(f"LIBERO-Plus {suite} task {index} ({self.name}) cannot be built here: "
                            f"missing {', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}")
        self.noise = noise_of(self.name)
        if 1 <= self.noise <= 10 and not wand_available():
            raise UserError(f"LIBERO-Plus {suite} task {index} ({self.name}): motion blur needs ImageMagick's "
                            f"MagickWand: apt-get install {MAGICKWAND_APT}")
        self.image_size = int(image_size)
        self.cameras = self.check_cameras(tuple(self.robot_spec.sim.cameras) if cameras is None else cameras)
        bench = benchmark_suite(suite)
        self.task = bench.get_task(self.task_id)
        self.bddl_file = str(bench.get_task_bddl_file_path(self.task_id))
        self.init_states = np.asarray(bench.get_task_init_states(self.task_id))
        # built once: a reset then restores the sim in place rather than rebuilding the scene
        # (robosuite's hard reset, as long again as the build); tests show the same states
        self.env = make_env(self.bddl_file, self.image_size, use_camera_obs=False, hard_reset=False)
        self.env.noise = 0   # applied here, to the frames rendered (its step would look for camera obs)
        self.env.seed(0)     # no reset here: each `reset` starts with one (a hard reset rebuilds the scene)
        # the bddl the env read: for camera/robot/noise tasks the base task's, whose goal the expert reads
        self.bddl_file = str(Path(self.bddl_file).with_name(base_bddl(self.name) + ".bddl"))
        self.language = self.instruction = self.env.language_instruction
        self.scene = scene_key(self.plus)
        self.table_z = float(self.robosuite_env.workspace_offset[2])
        self.image_hooks: list = []
        self.perturbation = None
        self._stepped = False
        self._raw: dict = {}

    def retarget(self, index: int) -> None:
        """Make this built scene task `index`'s, which must share it (`scene_key`): move the
        agentview camera where the task's problem class puts it, give the arm the task's init
        pose (robot class PandaN's `init_qpos`), take its instruction, noise and init states."""
        task = tasks(self.suite_name)[int(index)]
        if scene_key(task) != self.scene:
            raise UserError(f"LIBERO-Plus task {task.name} does not share the scene of {self.scene}")
        bench = benchmark_suite(self.suite_name)
        self.plus, self.task_id, self.name = task, task.index, task.name
        self.task = bench.get_task(task.index)
        self.init_states = np.asarray(bench.get_task_init_states(task.index))
        self.bddl_file = str(package_dir() / "bddl_files" / self.suite_name / f"{base_bddl(task.name)}.bddl")
        from liberoplus.liberoplus.envs import bddl_utils
        self.language = self.instruction = bddl_utils.get_problem_info(self.bddl_file)["language_instruction"]
        self.noise = noise_of(task.name)
        if 1 <= self.noise <= 10 and not wand_available():
            raise UserError(f"LIBERO-Plus {self.suite_name} task {index} ({task.name}): motion blur needs "
                            f"ImageMagick's MagickWand: apt-get install {MAGICKWAND_APT}")
        self._set_agentview(view_params(task.name))
        self.robot.init_qpos = self._arm_pose(task)

    def _arm_pose(self, task: PlusTask) -> np.ndarray:
        """The init pose of the robot class the task's name asks for (`PandaN` for initstate N)."""
        from robosuite.models.robots.robot_model import REGISTERED_ROBOTS
        n = int(init_variant(task.name))
        base = re.sub(r"\d+$", "", type(self.robot.robot_model).__name__)   # OnTheGroundPanda206 -> OnTheGroundPanda
        return np.array(REGISTERED_ROBOTS[f"{base}{n or ''}"]().init_qpos)

    def _set_agentview(self, params: tuple[str, ...]) -> None:
        """The agentview pose liberoplus's problem class computes for these view parameters
        (its own `_setup_camera`, recorded), written into the built model as MuJoCo compiles it."""
        import mujoco
        problem = self.robosuite_env
        h, v, scale, rot, vert = params

        class View:   # the problem, seen with the task's view parameters
            horizon_view, vertical_view, scale_factor = h, v, float(int(scale) / 100)
            end_point_rot, end_point_vertical = rot, vert

            def __getattr__(self, name):
                return getattr(problem, name)

        poses = {}

        class Recorder:
            def set_camera(self, camera_name, pos, quat, **_):
                poses[camera_name] = (pos, quat)

        type(problem)._setup_camera(View(), Recorder())
        scene = self.robot_spec.sim.scene_camera
        pos, quat = poses[self.robot_spec.sim.cameras[scene]]
        # the worldbody camera compiled on its own: MuJoCo's normalisation and reference frames
        one = mujoco.MjModel.from_xml_string(
            f'<mujoco><worldbody><camera name="c" pos="{" ".join(map(repr, map(float, pos)))}" '
            f'quat="{" ".join(map(repr, map(float, quat)))}"/></worldbody></mujoco>')
        model = self.env.sim.model
        cam = model.camera_name2id(self.robot_spec.sim.cameras[scene])
        model.cam_pos[cam], model.cam_quat[cam] = one.cam_pos[0], one.cam_quat[0]
        mujoco.mj_setConst(model._model, self.env.sim.data._data)   # the camera's qpos0 frames, as compiled

    def reset(self, init_index: int, perturbation: EnvPerturbation | None = None, render: bool = True) -> dict:
        """Load init state `init_index`; a robot-init task's arm goes back to its perturbed pose."""
        if perturbation is not None and getattr(perturbation, "active", False):
            raise UserError("LIBERO-Plus tasks carry their own perturbation; run them with axis none")
        self.env.reset()
        reset_gripper(self.robot)
        self._raw = load_init_state(self.env, self.init_states[int(init_index) % len(self.init_states)],
                                    self.plus.category == "robot")
        self._stepped = False
        return self.observation(render)

    def step(self, action: np.ndarray, render: bool = True) -> dict:
        self._stepped = True   # noise starts with the first step's frames
        return super().step(action, render)

    def raw_frames(self, cameras: list[str]) -> list[np.ndarray]:
        """The frames as robosuite renders them (OpenGL rows), with the task's sensor noise on agentview."""
        frames = super().raw_frames(cameras)
        if self.noise and self._stepped:
            frames = [corrupt(img, self.noise) if camera == self.robot_spec.sim.scene_camera else img
                      for camera, img in zip(cameras, frames)]
        return frames


def make_env(bddl_file: str, image_size: int, use_camera_obs: bool = True, hard_reset: bool = True):
    """liberoplus's OffScreenRenderEnv for a task's (encoded) BDDL path, as upstream's evaluation
    makes it; use_camera_obs=False leaves the cameras to the caller, hard_reset=False keeps the
    built scene across resets."""
    setup()
    from liberoplus.liberoplus.envs import OffScreenRenderEnv
    with contextlib.redirect_stdout(io.StringIO()):
        return OffScreenRenderEnv(bddl_file_name=str(bddl_file), camera_heights=image_size,
                                  camera_widths=image_size, use_camera_obs=use_camera_obs,
                                  ignore_done=True, horizon=10_000, hard_reset=hard_reset)


def load_init_state(env, state: np.ndarray, keep_arm_pose: bool) -> dict:
    """`set_init_state`, then (robot-init tasks) the arm back at its perturbed `init_qpos`, at rest."""
    obs = env.set_init_state(state)
    if keep_arm_pose:
        robot = env.env.robots[0]
        data = env.sim.data
        data.qpos[robot._ref_joint_pos_indexes] = robot.init_qpos
        data.qvel[robot._ref_joint_vel_indexes] = 0.0
        env.sim.forward()
        obs = env.regenerate_obs_from_state(env.get_sim_state())
    return obs
