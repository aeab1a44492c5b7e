"""The embedded MuJoCo task suite: robosuite Lift, Stack, PickPlaceCan and Door with a Panda.

Built to mirror LIBERO, on the same robosuite (1.4). The robot is data
(wp_data/embodiments/panda.yaml, its `sim` section): the robosuite robot and controller (OSC_POSE:
7-D delta input, gripper -1 open / +1 close), the control rate (20 Hz), the cameras (the
agent view and the eye-in-hand camera as "wrist"), the 8-D state (eef xyz, eef axis-angle,
gripper finger qpos 2). One LIBERO-style instruction per task.

Image convention: MuJoCo renders OpenGL-style (first row = bottom of the image), which is
why robosuite/LIBERO frames look upside down. `SimTask.render` flips the rows, so every
image leaving this module is UPRIGHT (first row = top), i.e. robosuite's "opencv"
convention. `IMAGE_CONVENTION` records that for datasets and servers.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from wp_data.core.errors import UserError
from wp_data.embodiments import simulated
from wp_data.sim.envs import Embodiment, EnvPerturbation
from wp_data.sim.envs.base import RobosuiteEnv
from wp_data.sim.envs.robosuite_compat import reset_gripper

ROBOT = simulated("panda")
CONTROL_HZ = ROBOT.sim.control_hz
FRAME_RATES = (10, 20, 30)     # control (= camera) rates `sim record --fps` offers
CAMERAS = ROBOT.sim.cameras
IMAGE_CONVENTION = "upright"   # rows flipped from MuJoCo's OpenGL order (robosuite "opencv")
STATE_NAMES = list(ROBOT.sim.state_names)
ACTION_NAMES = list(ROBOT.sim.action_names)
# the Panda under its controller as a policy sees it; cameras in World Pilot's request order (wrist first)
PANDA = Embodiment.of(ROBOT)


@dataclass(frozen=True)
class TaskSpec:
    name: str
    env_name: str
    horizon: int                 # control steps before the episode counts as failed
    instruction: str             # LIBERO style: lower case imperative
    env_kwargs: tuple = ()
    # where distractors may sit: (x range, y range) in world coordinates, and their z
    distractor_region: tuple = ((-0.12, 0.12), (-0.18, 0.18))


TASKS: dict[str, TaskSpec] = {
    "lift": TaskSpec("lift", "Lift", 80, "pick up the red cube"),
    "stack": TaskSpec("stack", "Stack", 160, "put the red cube on top of the green cube"),
    "pickplacecan": TaskSpec("pickplacecan", "PickPlaceCan", 250,
                             "pick up the can and place it in the bottom right bin",
                             distractor_region=((-0.1, 0.1), (-0.38, -0.12))),
    "door": TaskSpec("door", "Door", 200, "open the door", (("use_latch", False),),
                     distractor_region=((-0.25, -0.05), (0.1, 0.3))),
}
ALIASES = {"can": "pickplacecan", "pick_place_can": "pickplacecan"}


def physics_timestep(control_hz: int, joint_hz: int = 100) -> float:
    """The physics step (s) for a control rate: robosuite's 2 ms unless a control step would
    not be a whole number of them, or a `joint_hz` sample not a whole number of substeps
    (30 Hz: 20 substeps of 1/600 s, a 100 Hz sample every 6th)."""
    if control_hz not in FRAME_RATES:
        raise UserError(f"--fps must be one of {', '.join(map(str, FRAME_RATES))}, got {control_hz}")
    n = next(n for n in range(1, 1000) if control_hz * n % joint_hz == 0 and control_hz * n >= 500)
    return 1.0 / (control_hz * n)


def task_spec(name: str) -> TaskSpec:
    key = ALIASES.get(name.lower(), name.lower())
    if key not in TASKS:
        raise UserError(f"unknown sim task {name!r}; known: {', '.join(TASKS)}")
    return TASKS[key]


def _with_distractors(base: type, count: int, region: tuple) -> type:
    """A subclass of a robosuite env that adds `count` free boxes placed on the table at reset."""
    from robosuite.models.objects import BoxObject, CylinderObject

    class WithDistractors(base):
        def _load_model(self):
            super()._load_model()
            palette = [(0.9, 0.8, 0.1, 1), (0.2, 0.4, 0.9, 1), (0.8, 0.3, 0.8, 1), (0.1, 0.8, 0.8, 1)]
            self.distractors = []
            for i in range(count):
                kind = BoxObject if i % 2 == 0 else CylinderObject
                size = [0.022, 0.022, 0.022] if kind is BoxObject else [0.018, 0.025]
                self.distractors.append(kind(name=f"distractor{i}", size=size, rgba=palette[i % 4]))
            self.model.merge_objects(self.distractors)

        def _reset_internal(self):
            super()._reset_internal()
            self.sim.forward()
            taken = [self.sim.data.body_xpos[b][:2].copy() for b in range(1, self.sim.model.nbody)
                     if self.sim.model.body_jntnum[b] and self.sim.model.jnt_type[
                         self.sim.model.body_jntadr[b]] == 0]   # free bodies: the task objects
            (x0, x1), (y0, y1) = region
            z = self._distractor_table_z()
            for obj in self.distractors:
                for _ in range(50):   # rejection sampling away from everything placed so far
                    xy = np.random.uniform([x0, y0], [x1, y1])   # robosuite 1.4's samplers draw here too
                    if all(np.linalg.norm(xy - t) > 0.09 for t in taken):
                        break
                taken.append(xy)
                self.sim.data.set_joint_qpos(obj.joints[0], np.array([*xy, z + 0.03, 1, 0, 0, 0]))

        def _distractor_table_z(self) -> float:
            if hasattr(self, "bin1_pos"):
                return float(self.bin1_pos[2])
            return float(self.table_offset[2])

    WithDistractors.__name__ = f"{base.__name__}WithDistractors"
    return WithDistractors


def quiet_robosuite() -> None:
    """Import robosuite with its console chatter (controller warnings per env) turned down."""
    import logging
    import warnings
    warnings.filterwarnings("ignore", "invalid escape sequence", SyntaxWarning)   # robosuite's logo
    warnings.filterwarnings("ignore", "The 'warn' method is deprecated", DeprecationWarning)   # 1.4's macros note
    logger = logging.getLogger("robosuite_logs")
    if not logger.filters:   # before the import: robosuite logs its optional-package notes then
        logger.addFilter(lambda record: record.levelno >= logging.ERROR)
    logger.propagate = False
    import robosuite  # noqa: F401
    from wp_data.sim.envs import robosuite_compat
    robosuite_compat.apply()


_SCENE_FIELDS = ("cam_pos", "cam_quat", "cam_fovy", "light_dir", "light_pos", "light_diffuse",
                 "light_ambient", "light_specular", "geom_rgba", "geom_matid", "mat_rgba")


def scene_snapshot(model) -> dict:
    """The model fields the perturbation axes change (cameras, lights, colours, materials)."""
    snap = {key: getattr(model, key).copy() for key in _SCENE_FIELDS}
    snap["headlight"] = (model.vis.headlight.ambient.copy(), model.vis.headlight.diffuse.copy())
    return snap


def scene_restore(model, snap: dict) -> None:
    for key in _SCENE_FIELDS:
        getattr(model, key)[:] = snap[key]
    model.vis.headlight.ambient[:], model.vis.headlight.diffuse[:] = snap["headlight"]


class SimTask(RobosuiteEnv):
    """One robosuite task, reset from a seed (and optionally a perturbation), stepped at the
    robot's control rate.

    `reset(seed, perturbation)` restores the nominal scene, lets the perturbation change it,
    and returns the observation dict: each camera (uint8 HxWx3, upright), `state` (float32),
    `instruction`. Images are rendered only for `cameras` (a tuple the caller may change
    between episodes). A `SimEnv`.
    """

    robot_spec = ROBOT
    fixed_init_states = False   # every episode is drawn from its seed
    table_z = 0.8               # robosuite's tables (and bins) sit at z = 0.8 m

    def __init__(self, task: str, image_size: int = 64, cameras: tuple[str, ...] | None = None,
                 distractors: int = 0, control_hz: int = CONTROL_HZ):
        quiet_robosuite()
        import robosuite.macros
        from robosuite.controllers import load_controller_config
        from robosuite.environments.base import REGISTERED_ENVS

        self.spec = task_spec(task)
        self.image_size = int(image_size)
        self.cameras = self.check_cameras(tuple(CAMERAS) if cameras is None else cameras)
        cls = REGISTERED_ENVS[self.spec.env_name]
        np.random.seed(0)   # robosuite 1.4 draws model details (Lift's cube size) from numpy's generator
        if distractors:
            cls = _with_distractors(cls, distractors, self.spec.distractor_region)
        self.control_hz = int(control_hz)
        default_timestep = robosuite.macros.SIMULATION_TIMESTEP
        robosuite.macros.SIMULATION_TIMESTEP = physics_timestep(self.control_hz)   # read while the env is built
        try:
            self.env = cls(
                robots=ROBOT.sim.robosuite_robot,
                controller_configs=load_controller_config(default_controller=ROBOT.sim.controller),
                has_renderer=False, has_offscreen_renderer=True, use_camera_obs=False,
                use_object_obs=True, control_freq=self.control_hz, horizon=self.steps(self.spec.horizon),
                ignore_done=True, hard_reset=False, reward_shaping=False,
                **dict(self.spec.env_kwargs))
        finally:
            robosuite.macros.SIMULATION_TIMESTEP = default_timestep
        self.robot = self.env.robots[0]
        self.perturbation = None
        self.instruction = self.spec.instruction
        self.image_hooks: list[Callable[[str, np.ndarray], np.ndarray]] = []
        self._nominal = self._snapshot()
        self._raw: dict[str, Any] = {}

    def steps(self, steps_at_20hz: int) -> int:
        """A step count tuned at the robot's control rate (horizons, expert holds), for this
        task's rate."""
        return round(steps_at_20hz * self.control_hz / CONTROL_HZ)

    # -- nominal scene, restored before every reset -------------------------------------
    def _snapshot(self) -> dict:
        samplers = self.samplers()
        return {
            "scene": scene_snapshot(self.env.sim.model),
            "init_qpos": np.array(self.robot.init_qpos, dtype=float).copy(),
            "ranges": [(list(s.x_range), list(s.y_range)) for s in samplers],
        }

    def _restore(self) -> None:
        n = self._nominal
        scene_restore(self.env.sim.model, n["scene"])
        self.robot.init_qpos = n["init_qpos"].copy()
        for s, (xr, yr) in zip(self.samplers(), n["ranges"]):
            s.x_range, s.y_range = list(xr), list(yr)
        self.instruction = self.spec.instruction
        self.image_hooks = []

    def samplers(self) -> list:
        """The env's object placement samplers (a composite sampler is opened up)."""
        p = self.env.placement_initializer
        return list(p.samplers.values()) if hasattr(p, "samplers") else [p]

    # -- episode ------------------------------------------------------------------------
    def reset(self, seed: int, perturbation: EnvPerturbation | None = None) -> dict:
        self._restore()
        # robosuite 1.4 draws placements and init noise from numpy's global generator
        np.random.seed(seed)
        reset_gripper(self.robot)
        self.perturbation = perturbation
        if perturbation is not None:
            perturbation.before_reset(self)
        self._raw = self.env.reset()
        if perturbation is not None:
            perturbation.after_reset(self)
            self.env.sim.forward()
            self._raw = self.env._get_observations(force_update=True)
        return self.observation()

    def success(self) -> bool:
        return bool(self.env._check_success())

    def state(self) -> np.ndarray:
        """float32: eef xyz, eef axis-angle, finger qpos (2), read from the live sim data."""
        return self.eef_state().astype(np.float32)

    def eef_state(self) -> np.ndarray:
        """float64 [eef xyz, eef axis-angle, finger q1, q2]; robosuite's (and LIBERO's) recipe:
        position of the grip site, orientation of the eef body (xyzw -> axis-angle)."""
        from robosuite.utils.transform_utils import convert_quat, quat2axisangle
        d, r = self.env.sim.data, self.robot
        pos = d.site_xpos[r.eef_site_id]
        quat = convert_quat(d.get_body_xquat(r.robot_model.eef_name), to="xyzw")
        fingers = d.qpos[r._ref_gripper_joint_pos_indexes]
        return np.concatenate([pos, quat2axisangle(quat), fingers])

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Arm joint (positions, velocities), one per arm joint."""
        d, r = self.env.sim.data, self.robot
        return d.qpos[r._ref_joint_pos_indexes].copy(), d.qvel[r._ref_joint_vel_indexes].copy()
