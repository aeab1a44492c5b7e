"""Scripted LIBERO experts: pick the goal's object, place it in or on the goal's target.

The goal comes from the task's BDDL (`(:goal (And (In alphabet_soup_1 basket_1_contain_region)))`,
`(On akita_black_bowl_1 plate_1)`), so the expert needs no per-task table. It works from
privileged state: robosuite's observation (`robot0_eef_pos`, `NAME_pos`) and, once per
episode, the objects' collision geometry (a world bounding box), which sets the grasp
height, the approach and the drop height. It outputs what LIBERO's teleoperators sent:
7-D OSC_POSE delta actions (dx dy dz, droll dpitch dyaw in controller units [-1, 1],
gripper -1 open / +1 close) at 20 Hz.

Phases: hover over the grasp point, descend, close, lift, carry over the target, lower,
open, retreat. Grasps by kind of object:
- boxes, cans and bottles: at their centre height, or 3 cm below the top of objects
  taller than 8 cm (bottles, cartons); the fingers close along the direction that spans
  the object and keeps the hand's footprint clear of the other objects;
- bowls: one finger inside, one outside the rim, on the side nearest the robot.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from wp_data.sim.envs import experts

OPEN, CLOSE = -1.0, 1.0
POS_SCALE = 0.05      # OSC_POSE maps action 1.0 to a 5 cm position goal
ROT_SCALE = 0.5       # ... and to 0.5 rad of rotation
GAIN = 10.0           # position P gain: action per metre of error (saturates at 10 cm)
# The Panda hand's collision footprint around the grip site, measured in robosuite 1.4:
# (half length along the closing axis, half width across it, lowest z above the site).
HAND = (0.11, 0.038, 0.027)
FINGERS = (0.055, 0.014, -0.013)
MAX_SPAN = 0.072      # widest grasp the open fingers (8 cm) take with some margin
STALL_STEPS = 6       # no progress over this many steps ends a phase
FLOOR_CLEARANCE = 0.016   # lowest grip site height above the object's support (fingertips clear it)


# Tasks the expert solves, per suite. libero_goal's others are not one pick-and-place:
# 0 open the middle drawer, 3 open the top drawer and put the bowl inside, 5 push the
# plate, 7 turn on the stove.
EXPERT_TASKS = {"libero_object": tuple(range(10)), "libero_spatial": tuple(range(10)),
                "libero_goal": (1, 2, 4, 6, 8, 9)}


def expert_tasks(suite: str, requested: list[int] | None = None) -> list[int]:
    """The task ids of `suite` the expert solves (all of them, or those `requested`); ValueError if none
    or if a requested one is not covered."""
    covered = EXPERT_TASKS.get(suite)
    if covered is None:
        raise ValueError(f"no scripted LIBERO expert for suite {suite!r}; have {', '.join(EXPERT_TASKS)}")
    if requested is None:
        return list(covered)
    if missing := [t for t in requested if t not in covered]:
        raise ValueError(f"{suite} task(s) {missing} have no scripted expert; covered: "
                         f"{', '.join(map(str, covered))}")
    return list(requested)


@dataclass(frozen=True)
class Goal:
    """What the task asks: put `obj` In or On `target` (body names in the env)."""
    relation: str
    obj: str
    target: str


# `basket_1_contain_region` is the basket's own inside: aim at the basket body
_GOAL = re.compile(r"\(\s*(In|On)\s+(\w+)\s+(\w+?)(?:_contain_region)?\s*\)", re.IGNORECASE)


def parse_goal(bddl: str) -> Goal:
    """The single In/On predicate of a pick-and-place BDDL goal; ValueError otherwise."""
    m = re.search(r"\(:goal(.*)\)\s*\)\s*$", bddl, re.DOTALL | re.IGNORECASE)
    found = _GOAL.findall(m.group(1) if m else "")
    if len(found) != 1:
        raise ValueError(f"not a single pick-and-place goal: {found or 'no In/On predicate'}")
    rel, obj, target = found[0]
    return Goal(rel.capitalize(), obj, target)


def _root_body(env, name: str) -> int:
    """Body id of an object or fixture, or of the fixture a region site (`..._top_side`) is on."""
    if name in env.obj_body_id:
        return env.obj_body_id[name]
    model = env.sim.model
    return int(model.body_rootid[model.site_bodyid[model.site_name2id(name)]])


def target_position(env, name: str) -> np.ndarray:
    """World position of an object, a fixture or a region site."""
    if name in env.obj_body_id:
        return np.array(env.sim.data.body_xpos[env.obj_body_id[name]])
    return np.array(env.sim.data.get_site_xpos(name))


def body_points(env, name: str) -> np.ndarray:
    """World corners (N, 3) of the collision geoms' bounding boxes in body `name`'s subtree
    (for a region site: the fixture it belongs to)."""
    model, data = env.sim.model, env.sim.data
    root = _root_body(env, name)
    bodies = {root}
    for b in range(model.nbody):   # parents come before children in MuJoCo's body order
        if model.body_parentid[b] in bodies:
            bodies.add(b)
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
    corners = []
    for g in range(model.ngeom):
        if model.geom_bodyid[g] not in bodies or not (model.geom_contype[g] or model.geom_conaffinity[g]):
            continue
        center, half = model.geom_aabb[g][:3], model.geom_aabb[g][3:]
        corners.append(data.geom_xpos[g] + (center + signs * half) @ data.geom_xmat[g].reshape(3, 3).T)
    return np.concatenate(corners) if corners else data.body_xpos[root][None].copy()


def body_box(env, name: str) -> tuple[np.ndarray, np.ndarray]:
    """World axis-aligned bounding box (lo, hi) of body `name` (collision geometry)."""
    pts = body_points(env, name)
    return pts.min(0), pts.max(0)


def _quat_to_mat(q_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = q_xyzw
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _rot_vec(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector of rotation matrix r."""
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * np.sin(angle))
    return axis * angle


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _rect_gap(center: np.ndarray, axes: np.ndarray, half: np.ndarray, pts: np.ndarray) -> float:
    """Separation (m, negative if overlapping) of an oriented rectangle and a point set's hull (2-D)."""
    gaps = []
    hull_axes = [np.array([1.0, 0.0]), np.array([0.0, 1.0])]
    for a in list(axes) + hull_axes:
        r = abs(half[0] * axes[0] @ a) + abs(half[1] * axes[1] @ a)
        c = center @ a
        proj = pts @ a
        gaps.append(max(proj.min() - (c + r), (c - r) - proj.max()))
    return max(gaps)


def _footprint_gap(grasp: np.ndarray, yaw: float, other: np.ndarray) -> float:
    """Clearance of the hand and fingers at `grasp` (closing along `yaw`) to another body's points."""
    u = np.array([np.cos(yaw), np.sin(yaw)])
    axes = np.array([u, [-u[1], u[0]]])
    gap = 1.0
    for half_len, half_wid, dz in (HAND, FINGERS):
        above = other[other[:, 2] > grasp[2] + dz]   # only the parts of it that reach that high
        if len(above):
            gap = min(gap, _rect_gap(grasp[:2], axes, np.array([half_len, half_wid]), above[:, :2]))
    return gap


@dataclass
class Phase(experts.Phase):
    """The robosuite experts' phase, its target fixed in world coordinates, with LIBERO's
    defaults (its scenes are larger: a tighter tolerance, more steps)."""
    target: np.ndarray
    tol: float = 0.01
    max_steps: int = 80


@dataclass
class PickPlaceExpert:
    """Phase controller for one episode of a pick-and-place LIBERO task.

    `act(obs)` takes robosuite's observation dict (env.step's first return) and gives the
    next 7-D action; `done` turns true after the retreat. Build a new one per episode,
    after the init state is loaded: it reads the scene's geometry at construction.
    """
    env: object                       # the robosuite env (LIBERO's BDDL domain)
    goal: Goal
    obs: dict
    phases: list[Phase] = field(default_factory=list)
    index: int = 0
    steps_in_phase: int = 0
    held: int = 0
    trail: list = field(default_factory=list)   # recent eef positions (stall detection)

    def __post_init__(self):
        self.rot_goal = _quat_to_mat(self.obs["robot0_eef_quat"])
        self._plan_grasp()

    # --- planning -------------------------------------------------------------------
    def _closing_axis(self) -> np.ndarray:
        """World direction the fingers close along (horizontal unit vector), from the finger bodies."""
        model, data = self.env.sim.model, self.env.sim.data
        left, right = (data.body_xpos[model.body_name2id(f"gripper0_{s}finger")] for s in ("left", "right"))
        axis = (left - right) * [1, 1, 0]
        return axis / max(np.linalg.norm(axis), 1e-6)

    def _plan_grasp(self) -> None:
        lo, hi = body_box(self.env, self.goal.obj)
        size = hi - lo
        center = (lo + hi) / 2
        if "bowl" in self.goal.obj:
            # Rim grasp on the side nearest the robot base: fingers close radially.
            base = self.env.sim.data.body_xpos[self.env.sim.model.body_name2id("robot0_base")]
            radial = (base - center) * [1, 1, 0]
            radial /= np.linalg.norm(radial)
            yaw = np.arctan2(radial[1], radial[0]) - np.arctan2(self._closing_axis()[1], self._closing_axis()[0])
            self._turn(yaw)
            grasp = center + radial * (min(size[0], size[1]) / 2 - 0.012)
            grasp[2] = hi[2] - 0.025
        else:
            grasp = center.copy()
            # tall bottles and cartons 3 cm below the top: held low they tip over the fingers
            grasp[2] = hi[2] - 0.03 if size[2] > 0.08 else center[2]
            grasp[2] = max(grasp[2], lo[2] + FLOOR_CLEARANCE)
            self._turn(self._grasp_yaw(grasp) - np.arctan2(self._closing_axis()[1], self._closing_axis()[0]))
        self.phases = [
            Phase("hover", grasp + [0, 0, 0.1], OPEN, tol=0.02),
            Phase("descend", grasp, OPEN, tol=0.008, speed=0.5),
            Phase("grasp", grasp, CLOSE, tol=1.0, hold=12),
        ]

    def _grasp_yaw(self, grasp: np.ndarray) -> float:
        """Closing direction (world yaw) that spans the object and keeps the hand off its neighbours.

        Candidates every 10 degrees; among those whose span across the object fits the open
        fingers, the one with the most clearance to other objects (enough at 2 cm), then the
        narrowest span.
        """
        pts = body_points(self.env, self.goal.obj)[:, :2]
        others = [body_points(self.env, n) for n in self.env.objects_dict if n != self.goal.obj]
        best = None
        for yaw in np.deg2rad(np.arange(-90, 90, 10)):
            u = np.array([np.cos(yaw), np.sin(yaw)])
            proj = pts @ u
            span = proj.max() - proj.min()
            gap = min([_footprint_gap(grasp, yaw, o) for o in others] or [1.0])
            score = (span <= MAX_SPAN, min(gap, 0.02), -span)
            if best is None or score > best[0]:
                best = (score, yaw)
        return best[1]

    def _turn(self, yaw: float) -> None:
        # the Panda hand is symmetric about its closing axis: never turn more than 90 deg
        yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2
        self.rot_goal = _yaw(yaw) @ self.rot_goal

    def _plan_place(self, obs: dict) -> None:
        """After the grasp: the carry and place waypoints from where the object now hangs."""
        eef = obs["robot0_eef_pos"]
        _, hi = body_box(self.env, self.goal.target)
        obj_lo, _ = body_box(self.env, self.goal.obj)
        hang = eef[2] - obj_lo[2]                  # eef height above the object's bottom
        obj_xy_off = (obs[f"{self.goal.obj}_pos"] - eef)[:2]
        spot = target_position(self.env, self.goal.target)
        above = hi[2] + hang + (0.04 if self.goal.relation == "In" else 0.02)
        place = np.array([spot[0] - obj_xy_off[0], spot[1] - obj_xy_off[1], above])
        lift = eef.copy()
        lift[2] = max(above, eef[2] + 0.1)
        self.phases += [
            Phase("lift", lift, CLOSE, tol=0.02),
            Phase("carry", place * [1, 1, 0] + [0, 0, lift[2]], CLOSE, tol=0.015),
            Phase("lower", place, CLOSE, tol=0.01, speed=0.7),
            Phase("release", place, OPEN, tol=1.0, hold=10),
            Phase("retreat", place + [0, 0, 0.1], OPEN, tol=0.02),
        ]

    # --- control --------------------------------------------------------------------
    @property
    def done(self) -> bool:
        return self.index >= len(self.phases)

    @property
    def phase(self) -> str:
        return self.phases[self.index].name if not self.done else "done"

    def act(self, obs: dict) -> np.ndarray:
        """The next action for observation `obs` (open and still once done)."""
        self._advance(obs)
        if self.done:
            return np.array([0, 0, 0, 0, 0, 0, OPEN], dtype=np.float64)
        p = self.phases[self.index]
        self.steps_in_phase += 1
        pos = np.clip(GAIN * (p.target - obs["robot0_eef_pos"]), -p.speed, p.speed)
        rot = _rot_vec(self.rot_goal @ _quat_to_mat(obs["robot0_eef_quat"]).T)
        rot = np.clip(rot / ROT_SCALE * 2.0, -0.5, 0.5)
        return np.concatenate([pos, rot, [p.gripper]])

    def _stalled(self, obs: dict) -> bool:
        """The arm has stopped short of the goal (e.g. fingers on a drawer edge): move on."""
        self.trail = (self.trail + [obs["robot0_eef_pos"].copy()])[-STALL_STEPS:]
        return (self.steps_in_phase >= 2 * STALL_STEPS and len(self.trail) == STALL_STEPS
                and np.linalg.norm(self.trail[-1] - self.trail[0]) < 0.002)

    def _advance(self, obs: dict) -> None:
        while not self.done:
            p = self.phases[self.index]
            turned = np.linalg.norm(_rot_vec(self.rot_goal @ _quat_to_mat(obs["robot0_eef_quat"]).T)) < 0.1
            reached = np.linalg.norm(p.target - obs["robot0_eef_pos"]) < p.tol and turned
            if reached and self.held < p.hold:
                self.held += 1
                return
            if not (reached or self._stalled(obs) or self.steps_in_phase >= p.max_steps):
                return
            self.index, self.steps_in_phase, self.held, self.trail = self.index + 1, 0, 0, []
            if p.name == "grasp":
                self._plan_place(obs)


class LiberoExpert:
    """The scripted expert on a LiberoTask (`wp-data eval --policy expert --suite ...`).

    Build it per episode once the init state is loaded (and LIBERO's settling steps run);
    `act(obs)` ignores the policy observation and reads the task's privileged robosuite
    observation. The expert is deterministic: `seed` is accepted for the policy interface.
    """

    def __init__(self, task, seed: int = 0):
        from wp_data.core.errors import UserError
        try:
            goal = parse_goal(Path(task.bddl_file).read_text())
        except ValueError as e:
            raise UserError(f"no scripted LIBERO expert for {task.suite_name} task {task.task_id}: {e}") from None
        self.task, self.seed = task, seed
        self.expert = PickPlaceExpert(task.robosuite_env, goal, task.raw)

    def act(self, obs: dict | None = None) -> np.ndarray:
        return self.expert.act(self.task.raw)
