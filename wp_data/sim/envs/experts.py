"""Scripted experts: phase controllers (approach, descend, grasp, lift, place, ...).

An expert reads privileged object poses from robosuite's own observation (`SimTask.raw`)
and outputs the same 7-D OSC delta actions a teleoperator would. Per-episode randomness
(seeded) makes demos vary like a human's: a speed gain, action noise, a small detour
waypoint on the approach, and how long the gripper is held before lifting.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

OPEN, CLOSE = -1.0, 1.0
POS_SCALE = 0.05      # OSC_POSE maps action 1.0 to a 5 cm position goal
ROT_SCALE = 0.5       # ... and to 0.5 rad of rotation


@dataclass
class Phase:
    """One phase of a scripted expert (both families: the robosuite tasks' here, LIBERO's in
    libero_experts, which plan larger scenes and tune the defaults)."""
    name: str
    # eef position goal: from robosuite's obs (a function), or fixed in world coordinates
    target: Callable[[dict], np.ndarray] | np.ndarray
    gripper: float
    tol: float = 0.012                     # reached when closer than this (m)
    hold: int = 0                          # then stay this many steps (grasp closing)
    max_steps: int = 60
    speed: float = 1.0                     # cap on the position action


def _lift(env, rng) -> list[Phase]:
    up = rng.uniform(0.06, 0.1)
    return [
        Phase("hover", lambda o: o["cube_pos"] + [0, 0, up], OPEN, tol=0.015),
        Phase("descend", lambda o: o["cube_pos"] + [0, 0, -0.003], OPEN, tol=0.008),
        Phase("grasp", lambda o: o["cube_pos"] + [0, 0, -0.003], CLOSE, tol=1.0,
              hold=int(rng.integers(7, 11))),
        Phase("lift", lambda o: o["cube_pos"] * [1, 1, 0] + [0, 0, 1.05], CLOSE, tol=0.01, max_steps=80),
    ]


def _stack(env, rng) -> list[Phase]:
    up = rng.uniform(0.06, 0.1)
    place = {}

    def above_b(o):
        place.setdefault("b", o["cubeB_pos"].copy())
        return place["b"] + [0, 0, 0.12]

    return [
        Phase("hover", lambda o: o["cubeA_pos"] + [0, 0, up], OPEN, tol=0.015),
        Phase("descend", lambda o: o["cubeA_pos"] + [0, 0, -0.003], OPEN, tol=0.008),
        Phase("grasp", lambda o: o["cubeA_pos"] + [0, 0, -0.003], CLOSE, tol=1.0,
              hold=int(rng.integers(7, 11))),
        Phase("lift", lambda o: o["cubeA_pos"] * [1, 1, 0] + [0, 0, o["cubeB_pos"][2] + 0.12], CLOSE, tol=0.02),
        Phase("carry", above_b, CLOSE, tol=0.01),
        Phase("lower", lambda o: place["b"] + [0, 0, 0.05], CLOSE, tol=0.006),
        Phase("release", lambda o: place["b"] + [0, 0, 0.05], OPEN, tol=1.0, hold=6),
        Phase("retreat", lambda o: place["b"] + [0, 0, 0.15], OPEN, tol=0.02),
    ]


def _pickplacecan(env, rng) -> list[Phase]:
    up = rng.uniform(0.06, 0.1)
    goal = np.array(env.target_bin_placements[env.object_id])

    return [
        Phase("hover", lambda o: o["Can_pos"] + [0, 0, up], OPEN, tol=0.015),
        Phase("descend", lambda o: o["Can_pos"] + [0, 0, 0.005], OPEN, tol=0.012, max_steps=30),
        Phase("grasp", lambda o: o["Can_pos"] + [0, 0, 0.005], CLOSE, tol=1.0,
              hold=int(rng.integers(7, 11))),
        Phase("lift", lambda o: o["Can_pos"] * [1, 1, 0] + [0, 0, goal[2] + 0.2], CLOSE, tol=0.02),
        Phase("carry", lambda o: goal * [1, 1, 0] + [0, 0, goal[2] + 0.2], CLOSE, tol=0.03, max_steps=80),
        Phase("lower", lambda o: goal * [1, 1, 0] + [0, 0, goal[2] + 0.12], CLOSE, tol=0.02),
        Phase("release", lambda o: goal * [1, 1, 0] + [0, 0, goal[2] + 0.1], OPEN, tol=1.0, hold=8),
        Phase("retreat", lambda o: goal * [1, 1, 0] + [0, 0, goal[2] + 0.25], OPEN, tol=0.03),
    ]


def _door(env, rng) -> list[Phase]:
    """Grasp the handle bar from above, then pull it round the hinge (z axis)."""
    sim = env.sim
    hinge = sim.data.xanchor[sim.model.joint(env.door.joints[0]).id].copy()
    up = rng.uniform(0.06, 0.1)

    def swing(o):   # the handle's current position turned a little further open
        r = o["handle_pos"][:2] - hinge[:2]
        c, s = np.cos(0.25), np.sin(0.25)
        return np.r_[hinge[:2] + [c * r[0] - s * r[1], s * r[0] + c * r[1]], o["handle_pos"][2]]

    return [
        Phase("hover", lambda o: o["handle_pos"] + [0, 0, up], OPEN, tol=0.015),
        Phase("descend", lambda o: o["handle_pos"] + [0, 0, -0.005], OPEN, tol=0.01, max_steps=40),
        Phase("grasp", lambda o: o["handle_pos"] + [0, 0, -0.005], CLOSE, tol=1.0,
              hold=int(rng.integers(7, 11))),
        Phase("pull", swing, CLOSE, tol=0.0, max_steps=150),
    ]


PLANS = {"lift": _lift, "stack": _stack, "pickplacecan": _pickplacecan, "door": _door}


class Expert:
    """A seeded phase controller for one SimTask episode: `act(obs) -> 7-D action`."""

    def __init__(self, task, seed: int):
        from wp_data.sim.envs.tasks import task_spec
        self.task = task
        self.name = task_spec(task.spec.name).name
        self.rng = np.random.default_rng(seed)
        self.gain = self.rng.uniform(0.8, 1.3)        # operator speed
        self.noise = self.rng.uniform(0.0, 0.08)      # hand tremor
        self.reset()

    def reset(self) -> None:
        raw = self.task.raw
        self.phases = PLANS[self.name](self.task.env, self.rng)
        if self.rng.random() < 0.5:   # a small detour on the way in, like a hesitant human
            start = raw["robot0_eef_pos"].copy()
            first = self.phases[0].target(raw)
            via = (start + first) / 2 + np.r_[self.rng.uniform(-0.04, 0.04, 2), self.rng.uniform(0.0, 0.04)]
            self.phases.insert(0, Phase("detour", lambda o, v=via: v, OPEN, tol=0.03, max_steps=20))
        self.index, self.steps, self.held = 0, 0, 0
        self.quat0 = raw["robot0_eef_quat"].copy()

    @property
    def phase(self) -> str:
        return self.phases[min(self.index, len(self.phases) - 1)].name

    def act(self, obs: dict | None = None) -> np.ndarray:
        raw = self.task.raw
        phase = self.phases[min(self.index, len(self.phases) - 1)]
        err = phase.target(raw) - raw["robot0_eef_pos"]
        if self.index < len(self.phases):
            self.steps += 1
            reached = np.linalg.norm(err) < phase.tol
            if reached:
                self.held += 1
            # holds and limits are tuned in 20 Hz steps: the same seconds at any control rate
            if (reached and self.held > self.task.steps(phase.hold)) or self.steps > self.task.steps(phase.max_steps):
                self.index, self.steps, self.held = self.index + 1, 0, 0
        action = np.zeros(self.task.embodiment.action_dim)
        action[:3] = np.clip(2.0 * self.gain * err / POS_SCALE, -1, 1)
        action[3:6] = np.clip(_rotation_error(self.quat0, raw["robot0_eef_quat"]) / ROT_SCALE, -0.3, 0.3)
        action[:6] += self.rng.normal(0, self.noise, 6) * [1, 1, 1, 0.2, 0.2, 0.2]
        action[6] = phase.gripper
        return np.clip(action, -1, 1)


def _rotation_error(q_goal: np.ndarray, q_now: np.ndarray) -> np.ndarray:
    """Axis-angle (world frame) that turns q_now into q_goal; quaternions are xyzw."""
    from robosuite.utils.transform_utils import quat2axisangle, quat_inverse, quat_multiply
    q = quat_multiply(q_goal, quat_inverse(q_now))
    if q[3] < 0:
        q = -q
    return quat2axisangle(q)
