"""LIBERO's HDF5 demo layout, as LIBERO's `scripts/create_dataset.py` writes it.

One file per task, `<problem folder stem>_demo.hdf5` named after the BDDL file
(`pick_up_the_alphabet_soup_and_place_it_in_the_basket_demo.hdf5`):

    data.attrs: env_name, problem_info (JSON: problem_name, domain_name,
                language_instruction), macros_image_convention, bddl_file_name,
                bddl_file_content, env_args (JSON), num_demos, total
    data/demo_i/actions        (T, 7) float64   OSC_POSE deltas, gripper -1 open / +1 close
    data/demo_i/states         (T, S) float64   flattened MuJoCo state before action t
    data/demo_i/robot_states   (T, 9) float64   gripper qpos (2), eef pos (3), eef quat (4)
    data/demo_i/rewards, dones (T,)   uint8     1 at the last step only
    data/demo_i/obs/agentview_rgb, eye_in_hand_rgb  (T, H, W, 3) uint8
    data/demo_i/obs/joint_states (T, 7), gripper_states (T, 2), ee_states (T, 6: pos +
                axis-angle), ee_pos (T, 3), ee_ori (T, 3)
    demo attrs: num_samples, model_file (the MuJoCo XML), init_state (= states[0])

One difference from create_dataset.py, on purpose: observation t is the one action t was
taken from (create_dataset.py stores the observation after the action and drops the
first five steps), so `states[t]` re-renders `obs/*_rgb[t]` exactly.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wp_data.core.outputs import staged_file
from wp_data.embodiments import simulated

# the cameras' keys are LIBERO's Panda's (wp_data/embodiments/libero_panda.yaml)
OBS_KEYS = (*simulated("libero_panda").sim.hdf5_cameras, "joint_states", "gripper_states", "ee_states", "ee_pos", "ee_ori")


@dataclass
class LiberoDemo:
    """One demonstration: per-step arrays aligned on t (observation t, then action t)."""
    actions: np.ndarray          # (T, 7)
    states: np.ndarray           # (T, S)
    robot_states: np.ndarray     # (T, 9)
    obs: dict[str, np.ndarray]   # OBS_KEYS -> (T, ...)
    model_file: str

    def check(self) -> None:
        t = len(self.actions)
        lengths = {k: len(v) for k, v in {"states": self.states, "robot_states": self.robot_states,
                                           **self.obs}.items()}
        if t == 0 or any(n != t for n in lengths.values()):
            raise ValueError(f"demo arrays disagree on length: actions {t}, {lengths}")
        if missing := [k for k in OBS_KEYS if k not in self.obs]:
            raise ValueError(f"demo lacks obs {missing}")


@dataclass(frozen=True)
class TaskInfo:
    """The file-level facts of one LIBERO task (the `data` group's attributes)."""
    problem_name: str            # e.g. LIBERO_Floor_Manipulation (the env class's problem)
    domain_name: str
    language_instruction: str
    bddl_file_name: str          # as LIBERO names it (relative to its bddl_files folder)
    bddl_file_content: str
    env_args: dict
    image_convention: str = "opengl"   # robosuite's raw render: upside down

    @property
    def file_name(self) -> str:
        return f"{Path(self.bddl_file_name).stem}_demo.hdf5"


def write_demo_file(path: Path, info: TaskInfo, demos: list[LiberoDemo]) -> Path:
    """Write `demos` of one task to `path` atomically (temp file, then rename)."""
    import h5py
    for d in demos:
        d.check()
    path = Path(path)
    # libver v110: the per-demo model XML is larger than HDF5's 64 kB compact-attribute limit
    with staged_file(path) as tmp, h5py.File(tmp, "w", libver=("v110", "latest")) as f:
        data = f.create_group("data")
        data.attrs["env_name"] = info.problem_name
        data.attrs["problem_info"] = json.dumps({"problem_name": info.problem_name,
                                                 "domain_name": info.domain_name,
                                                 "language_instruction": info.language_instruction})
        data.attrs["macros_image_convention"] = info.image_convention
        data.attrs["bddl_file_name"] = info.bddl_file_name
        data.attrs["bddl_file_content"] = info.bddl_file_content
        data.attrs["env_args"] = json.dumps(info.env_args)
        total = 0
        for i, d in enumerate(demos):
            g = data.create_group(f"demo_{i}")
            obs = g.create_group("obs")
            for k in OBS_KEYS:
                obs.create_dataset(k, data=d.obs[k])
            g.create_dataset("actions", data=np.asarray(d.actions, dtype=np.float64))
            g.create_dataset("states", data=np.asarray(d.states, dtype=np.float64))
            g.create_dataset("robot_states", data=np.asarray(d.robot_states, dtype=np.float64))
            last = np.zeros(len(d.actions), dtype=np.uint8)
            last[-1] = 1
            g.create_dataset("rewards", data=last)
            g.create_dataset("dones", data=last)
            g.attrs["num_samples"] = len(d.actions)
            g.attrs["model_file"] = d.model_file
            g.attrs["init_state"] = np.asarray(d.states[0], dtype=np.float64)
            total += len(d.actions)
        data.attrs["num_demos"] = len(demos)
        data.attrs["total"] = total
    return path
