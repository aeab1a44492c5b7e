"""Perturbation axes like LIBERO-Plus, applied at reset from a seed; levels 1-5, 0 = none.

Axes: camera (agentview azimuth, elevation, distance about a pivot on the table),
robot (initial joint offsets), language (paraphrased instruction), light (direction,
diffuse, ambient), background (table, floor and wall colours and textures), noise
(Gaussian noise, blur, motion blur or fog on the agentview image), layout (object
placement range shifted, distractor objects). The same (axis, level, seed) always gives the
same scene. `SimTask.reset` restores the nominal scene before applying one.

On LIBERO scenes (`LiberoTask`, whose init states are fixed) every axis acts after the init
state is loaded: robot offsets the loaded arm joints, layout moves the task's first object
of interest (no distractors: LIBERO-PRO's `*_with_*` suites add those), language
paraphrases LIBERO's instruction by rule, the others change the model as for robosuite.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wp_data.core.errors import UserError
from wp_data.sim.envs import SimEnv

AXES = ["camera", "robot", "language", "light", "background", "noise", "layout"]
LEVELS = range(0, 6)
DISTRACTORS = [0, 1, 1, 2, 2, 3]           # layout level -> distractor objects
BACKGROUND_MATERIALS = {"floorplane", "walls_mat", "table_ceramic", "table_mat",
                        "table_legs_metal", "light-wood", "dark-wood",
                        "table_texture", "table_legs"}   # the last two: LIBERO's arenas

# Paraphrases get further from the training instruction as the level rises (LIBERO-Plus
# style: synonyms, then reordering, then verbose or indirect commands).
PARAPHRASES = {
    "lift": ["pick the red cube up", "lift the red block", "grab the red cube and raise it",
             "could you raise the small red block off the table", "the table has a red cube on it; take hold of it and hold it up in the air"],
    "stack": ["put the red cube onto the green cube", "place the red block on top of the green block",
              "stack the red cube on the green one", "set the red block down on the green block",
              "there are two cubes; take the red one and leave it resting on top of the green one"],
    "pickplacecan": ["pick up the can and put it in the bottom right bin", "place the can into the lower right bin",
                     "move the soda can to the bottom right bin", "grab the can and drop it in the bin on the lower right",
                     "the can belongs in the bottom right compartment of the other bin; move it there"],
    "door": ["pull the door open", "open the door please", "swing the door open",
             "grab the handle and open the door", "the door is closed; take its handle and pull it until it is open"],
}


@dataclass(frozen=True)
class Perturbation:
    """One axis at one level for one episode seed."""

    axis: str
    level: int
    seed: int = 0

    def __post_init__(self):
        if self.axis not in AXES and self.axis != "none":
            raise UserError(f"unknown perturbation axis {self.axis!r}; known: none, {', '.join(AXES)}")
        if self.level not in LEVELS:
            raise UserError(f"perturbation level must be 0-5, got {self.level}")

    @property
    def active(self) -> bool:
        return self.axis != "none" and self.level > 0

    @property
    def distractors(self) -> int:
        """Distractor objects the scene must be built with (only the layout axis adds any)."""
        return DISTRACTORS[self.level] if self.axis == "layout" else 0

    def _arm_offsets(self, task: SimEnv) -> np.ndarray:
        n = len(task.robot_spec.sim.arm_joints)
        return self.rng().uniform(0.5, 1.0, n) * self.rng(1).choice([-1, 1], n) * 0.035 * self.level

    def rng(self, salt: int = 0) -> np.random.Generator:
        return np.random.default_rng([self.seed, AXES.index(self.axis) if self.active else 99, self.level, salt])

    def before_reset(self, task: SimEnv) -> None:
        if not self.active or task.fixed_init_states:
            return
        if self.axis == "robot":
            task.robot.init_qpos = np.asarray(task.robot.init_qpos, float) + self._arm_offsets(task)
        elif self.axis == "layout":
            _shift_layout(task, self.rng(), self.level)

    def after_reset(self, task: SimEnv) -> None:
        if not self.active:
            return
        fixed = task.fixed_init_states
        if fixed and self.axis == "robot":
            task.offset_arm(self._arm_offsets(task))
        elif fixed and self.axis == "layout":
            angle = self.rng().uniform(0, 2 * np.pi)
            task.shift_object(0.015 * self.level * np.cos(angle), 0.015 * self.level * np.sin(angle))
        elif self.axis == "camera":
            _move_camera(task, self.rng(), self.level)
        elif self.axis == "language":
            task.instruction = (paraphrase(task.instruction, self.level) if fixed
                                else PARAPHRASES[task.spec.name][self.level - 1])
        elif self.axis == "light":
            _change_light(task, self.rng(), self.level)
        elif self.axis == "background":
            _change_background(task, self.rng(), self.level)
        elif self.axis == "noise":
            task.image_hooks.append(SensorNoise(self.rng(), self.level, task.robot_spec.sim.scene_camera))


def _rotate(axis: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """(3x3 matrix, wxyz quaternion) of a rotation by `angle` about unit `axis`."""
    import mujoco
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, axis / np.linalg.norm(axis), angle)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3), quat


def _move_camera(task: SimEnv, rng: np.random.Generator, level: int) -> None:
    """Orbit the scene camera about the point its optical axis hits on the table."""
    import mujoco
    m = task.env.sim.model
    sim = task.robot_spec.sim
    cam = m.camera(sim.cameras[sim.scene_camera]).id
    pos, quat = m.cam_pos[cam].copy(), m.cam_quat[cam].copy()
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    mat = mat.reshape(3, 3)
    forward, right = -mat[:, 2], mat[:, 0]
    pivot = pos + forward * (pos[2] - task.table_z) / max(-forward[2], 0.2)
    sign = rng.choice([-1, 1], 3)
    azimuth = np.deg2rad(6.0 * level) * rng.uniform(0.8, 1.0) * sign[0]
    elevation = np.deg2rad(3.5 * level) * rng.uniform(0.8, 1.0) * sign[1]
    scale = 1 + 0.07 * level * rng.uniform(0.8, 1.0) * sign[2]
    r_az, q_az = _rotate(np.array([0.0, 0.0, 1.0]), azimuth)
    r_el, q_el = _rotate(right, elevation)
    rot, q = r_az @ r_el, np.zeros(4)
    mujoco.mju_mulQuat(q, q_az, q_el)
    new_quat = np.zeros(4)
    mujoco.mju_mulQuat(new_quat, q, quat)
    m.cam_pos[cam] = pivot + rot @ (pos - pivot) * scale
    m.cam_quat[cam] = new_quat


# LIBERO instructions are templated ("pick up the X and place it in the basket"), so their
# paraphrases are made by rule: verb synonyms, then politeness, questions, indirection.
_SYNONYMS = [("pick up", "grab"), ("place", "set"), ("put", "move"), ("turn on", "switch on"),
             ("turn off", "switch off"), ("open", "pull open"), ("close", "shut")]
_FRAMES = ["{}", "please {}", "could you {}?", "i need you to {}, thanks",
           "look at the scene in front of the robot; your job is to {}, carefully"]


def paraphrase(instruction: str, level: int) -> str:
    """A LIBERO instruction reworded, further from the original as `level` (1-5) rises."""
    text = " " + instruction.strip().lower() + " "
    for word, other in _SYNONYMS:
        if f" {word} " in text:
            text = text.replace(f" {word} ", f" {other} ", 1)
    return _FRAMES[min(max(level, 1), 5) - 1].format(text.strip())


def _change_light(task: SimEnv, rng: np.random.Generator, level: int) -> None:
    m = task.env.sim.model
    for i in range(m.nlight):
        axis = np.r_[rng.normal(size=2), 0.0]
        rot, _ = _rotate(axis, np.deg2rad(9.0 * level))
        m.light_dir[i] = rot @ m.light_dir[i]
        factor = 1 + rng.choice([-1, 1]) * 0.16 * level
        tint = 1 + rng.uniform(-0.06, 0.06, 3) * level
        m.light_diffuse[i] = np.clip(m.light_diffuse[i] * factor * tint, 0, 1)
        m.light_ambient[i] = np.clip(m.light_ambient[i] + rng.uniform(0, 0.06) * level, 0, 1)
    m.vis.headlight.ambient[:] = np.clip(m.vis.headlight.ambient * (1 + rng.uniform(-0.15, 0.3) * level), 0, 1)
    m.vis.headlight.diffuse[:] = np.clip(m.vis.headlight.diffuse * (1 + rng.choice([-1, 1]) * 0.12 * level), 0, 1)


def _change_background(task: SimEnv, rng: np.random.Generator, level: int) -> None:
    """Tint table/floor/wall materials toward random colours; from level 3 swap their textures."""
    m = task.env.sim.model
    mats = [i for i in range(m.nmat) if m.material(i).name in BACKGROUND_MATERIALS]
    for i in mats:
        colour = rng.uniform(0.1, 1.0, 3)
        mix = min(0.16 * level, 0.9)
        m.mat_rgba[i, :3] = (1 - mix) * m.mat_rgba[i, :3] + mix * colour
    if level >= 3 and len(mats) > 1:
        geoms = [g for g in range(m.ngeom) if m.geom_matid[g] in mats]
        swap = dict(zip(mats, rng.permutation(mats)))
        for g in geoms:
            if rng.random() < 0.3 * (level - 2):
                m.geom_matid[g] = swap[int(m.geom_matid[g])]


def _shift_layout(task, rng: np.random.Generator, level: int) -> None:
    """Shift the first (task object) sampler's x/y range by up to 1.5 cm per level."""
    sampler = task.samplers()[0]
    angle = rng.uniform(0, 2 * np.pi)
    dx, dy = 0.015 * level * np.cos(angle), 0.015 * level * np.sin(angle)
    sampler.x_range = [sampler.x_range[0] + dx, sampler.x_range[1] + dx]
    sampler.y_range = [sampler.y_range[0] + dy, sampler.y_range[1] + dy]


class SensorNoise:
    """A per-episode corruption of the scene camera: Gaussian noise, blur, motion blur or fog."""

    KINDS = ("gaussian", "blur", "motion_blur", "fog")

    def __init__(self, rng: np.random.Generator, level: int, camera: str):
        self.rng, self.level, self.camera = rng, level, camera
        self.kind = self.KINDS[int(rng.integers(len(self.KINDS)))]

    def __call__(self, camera: str, img: np.ndarray) -> np.ndarray:
        if camera != self.camera:
            return img
        x, lv, size = img.astype(np.float32), self.level, img.shape[0]
        if self.kind == "gaussian":
            x = x + self.rng.normal(0, 7.0 * lv, x.shape)
        elif self.kind == "blur":
            from PIL import Image, ImageFilter
            radius = lv * size / 128.0
            x = np.asarray(Image.fromarray(img).filter(ImageFilter.GaussianBlur(radius)), np.float32)
        elif self.kind == "motion_blur":
            length = max(2, int(round(lv * size / 40.0)) + 1)
            x = sum(np.roll(x, s - length // 2, axis=1) for s in range(length)) / length
        else:   # fog: a whitish veil, thicker towards the top (further away)
            depth = np.linspace(1.0, 0.5, img.shape[0])[:, None, None]
            alpha = min(0.14 * lv, 0.8) * depth
            x = (1 - alpha) * x + alpha * 210.0
        return np.clip(x, 0, 255).astype(np.uint8)


def parse_levels(text: str) -> list[int]:
    """'1-5' -> [1..5]; '0,3,5' -> [0, 3, 5]."""
    try:
        if "-" in text:
            lo, hi = (int(v) for v in text.split("-", 1))
            levels = list(range(lo, hi + 1))
        else:
            levels = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"--levels: expected a range like 1-5 or a list like 1,3,5, got {text!r}") from None
    bad = [lv for lv in levels if lv not in LEVELS]
    if bad or not levels:
        raise UserError(f"--levels: levels must be within 0-5, got {text!r}")
    return levels
