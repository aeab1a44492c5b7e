"""Scripted LIBERO demos: the expert over a suite's fixed init states, kept as LIBERO HDF5,
straight as a LeRobot v3.0 dataset, or as rig recordings (MCAP, ROS 1 .bag, ROS 2 bag).

`record_libero` runs the expert on init states 0, 1, 2, ... of each task (LIBERO's 10
settling steps first) until it has `episodes` successes or runs out of init states, and
writes one `<task>_demo.hdf5` per task. The expert runs without cameras (rendering is
almost all of a step's cost); a successful episode's frames are then rendered from its
recorded MuJoCo states, which is exactly what a replay of `states` reproduces.
`record.json` lists, per task, the init states tried and which succeeded.

The rig formats write one recording per demo (`episode_NNNN`, numbered across tasks) with
the topics of `wp-data sim record` (`recorder.rig_messages`, no rig defects): both
cameras upright as JPEG, joint states, gripper fingers, eef state, the twist and gripper
commands, the instruction; state and commands at the 20 Hz control rate (LIBERO keeps
no substeps), joint velocities by finite differences. `pipelines/sim_mcap.yaml` ingests
them into LIBERO's 8-D state and 7-D action.

`randomize` (e.g. camera, light, background) gives each episode one of those perturbation
axes at a random level 1..`randomize_max_level`, as `wp-data eval` applies them to LIBERO
scenes: a broader corpus, e.g. for the WAM. `first_init` starts at a later init state, so
two recordings of a task can use different ones.
"""
from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wp_data.core.errors import UserError
from wp_data.core.executor import Executor
from wp_data.core.episode import AlignedEpisode
from wp_data.embodiments import simulated
from wp_data.sim.envs.libero_experts import Goal, PickPlaceExpert, parse_goal
from wp_data.sim.recording.libero_hdf5_writer import LiberoDemo, TaskInfo, write_demo_file
from wp_data.sim.recording.recorder import EpisodeLog, staged_recording

ROBOT = simulated("libero_panda")   # LIBERO's Panda (wp_data/embodiments/libero_panda.yaml)
HDF5_CAMERAS = ROBOT.sim.hdf5_cameras                                          # HDF5 key -> LiberoTask's camera
RAW_CAMERAS = {key: ROBOT.sim.cameras[cam] for key, cam in HDF5_CAMERAS.items()}   # HDF5 key -> robosuite's
RIG_FORMATS = ("mcap", "rosbag1", "rosbag2")
LIBERO_FORMATS = ("libero-hdf5", "lerobot", *RIG_FORMATS)
# the axes a LIBERO recording can randomise: language would change the task's instruction,
# which a LIBERO file holds once; layout moves objects the expert was planned around
LIBERO_RANDOMIZABLE = ("camera", "robot", "light", "background", "noise")


@dataclass
class Rollout:
    """One expert episode: observation t (robosuite's dict), MuJoCo state t, action t."""
    init_index: int
    success: bool
    obs: list[dict]
    states: np.ndarray
    actions: np.ndarray


def task_goal(task) -> Goal:
    """The goal of a LiberoTask, from its BDDL file."""
    return parse_goal(Path(task.bddl_file).read_text())


def rollout(task, init_index: int, goal: Goal | None = None, max_steps: int | None = None,
            perturbation=None) -> Rollout:
    """Run the expert from init state `init_index` (perturbed by `perturbation`, a
    `wp_data.sim.envs.perturb.Perturbation`) until success or the suite's max steps.

    Steps count LIBERO's settling steps, as the public evaluations do; the episode ends at
    the first step after which the env's own predicate holds.
    """
    from wp_data.sim.envs.libero_env import WAIT_ACTION, WAIT_STEPS
    from wp_data.sim.envs.libero_env import max_steps as suite_max_steps
    goal = goal or task_goal(task)
    limit = max_steps or suite_max_steps(task.suite_name)
    task.reset(init_index, perturbation, render=False)
    obs, states, actions = [], [], []
    expert, success = None, False
    for t in range(limit):
        raw = task.raw
        if t == WAIT_STEPS:
            expert = PickPlaceExpert(task.robosuite_env, goal, raw)
        action = WAIT_ACTION.copy() if expert is None else expert.act(raw)
        obs.append(raw)
        states.append(task.sim_state())
        actions.append(action)
        task.step(action, render=False)
        if task.success():
            success = True
            break
    return Rollout(init_index, success, obs, np.array(states), np.array(actions))


def _render(task, state: np.ndarray) -> dict[str, np.ndarray]:
    """Both cameras at `state`, as robosuite renders them (OpenGL convention: upside down),
    through the perturbation's image hooks (sensor noise) if it has any."""
    sim = task.robosuite_env.sim
    sim.set_state_from_flattened(state)
    sim.forward()
    frames = {}
    cameras = list(HDF5_CAMERAS.values())
    for (key, camera), img in zip(HDF5_CAMERAS.items(), task.raw_frames(cameras)):
        for hook in task.image_hooks:   # hooks see frames upright, as in evaluation
            img = hook(camera, np.ascontiguousarray(img[::-1, ::-1]))[::-1, ::-1]
        frames[key] = np.ascontiguousarray(img)
    return frames


def to_demo(task, run: Rollout) -> LiberoDemo:
    """The LIBERO HDF5 arrays of a rollout, its frames rendered from its states."""
    from robosuite.utils.transform_utils import quat2axisangle
    frames = [_render(task, s) for s in run.states]
    eef_pos = np.array([o["robot0_eef_pos"] for o in run.obs])
    eef_ori = np.array([quat2axisangle(o["robot0_eef_quat"]) for o in run.obs])
    grip = np.array([o["robot0_gripper_qpos"] for o in run.obs])
    obs = {k: np.stack([f[k] for f in frames]) for k in RAW_CAMERAS}
    obs.update(joint_states=np.array([o["robot0_joint_pos"] for o in run.obs]), gripper_states=grip,
               ee_states=np.hstack([eef_pos, eef_ori]), ee_pos=eef_pos, ee_ori=eef_ori)
    robot_states = np.hstack([grip, eef_pos, np.array([o["robot0_eef_quat"] for o in run.obs])])
    return LiberoDemo(actions=run.actions, states=run.states, robot_states=robot_states, obs=obs,
                      model_file=task.robosuite_env.sim.model.get_xml())


def task_info(task) -> TaskInfo:
    """The file attributes of a LiberoTask.

    The instruction is the benchmark's (`task.language`, what evaluations prompt with and
    the public LeRobot conversions carry), not the BDDL's own `:language` line, which
    differs in places ("pick the alphabet soup ..."); the BDDL text is kept whole in
    `bddl_file_content`. The BDDL path is relative to LIBERO's bddl_files folder.
    """
    from libero.libero import get_libero_path
    from libero.libero.envs.bddl_utils import get_problem_info
    info = get_problem_info(task.bddl_file)
    rel = os.path.relpath(task.bddl_file, get_libero_path("bddl_files"))
    return TaskInfo(problem_name=info["problem_name"], domain_name=info["domain_name"],
                    language_instruction=task.instruction, bddl_file_name=rel,
                    bddl_file_content=Path(task.bddl_file).read_text(),
                    env_args={"type": 1, "env_name": info["problem_name"], "problem_name": info["problem_name"],
                              "bddl_file": rel, "env_kwargs": {
                                  **{k: v for k, v in task.env_args.items() if k != "bddl_file_name"},
                                  "robots": [ROBOT.sim.robosuite_robot], "controller": ROBOT.sim.controller,
                                  "control_freq": ROBOT.sim.control_hz,
                                  "camera_names": list(RAW_CAMERAS.values())}})


def task_demos(suite: str, task_id: int, episodes: int, image_size: int = 128, randomize: tuple[str, ...] = (),
               randomize_max_level: int = 3, first_init: int = 0) -> tuple[TaskInfo, list, dict]:
    """Up to `episodes` successful demos of one task from init state `first_init` on:
    (file facts, demos, summary of the tries)."""
    from tqdm import tqdm

    from wp_data.sim.envs.libero_env import LiberoTask
    from wp_data.sim.recording.recorder import randomization
    task = LiberoTask(suite, task_id, image_size=image_size, cameras=())
    try:
        goal = task_goal(task)
        demos, tried = [], []
        with tqdm(total=episodes, desc=f"record {suite} {task_id}", unit="ep", file=sys.stderr) as bar:
            for i in range(first_init, len(task.init_states)):
                if len(demos) == episodes:
                    break
                perturbation = randomization(1000 * task_id + i, randomize, randomize_max_level)
                run = rollout(task, i, goal, perturbation=perturbation)
                tried.append({"init_state": i, "success": run.success, "steps": len(run.actions)})
                if perturbation is not None:
                    tried[-1]["perturbation"] = {"axis": perturbation.axis, "level": perturbation.level}
                if run.success:
                    demos.append(to_demo(task, run))
                    bar.update(1)
        info = task_info(task)
        return info, demos, {"task_id": task_id, "instruction": info.language_instruction,
                             "demos": len(demos), "tried": tried}
    finally:
        task.close()


def aligned_episode(suite: str, summary: dict, index: int, demo: LiberoDemo) -> AlignedEpisode:
    """A demo as the LeRobot LIBERO layout has it: upright images, 8-D state, 7-D action, the task."""
    sim = ROBOT.sim
    upright = {cam: np.ascontiguousarray(demo.obs[key][:, ::-1, ::-1]) for key, cam in HDF5_CAMERAS.items()}
    features = {**{f"observation.images.{sim.layout_name(cam)}": img for cam, img in upright.items()},   # LeRobot LIBERO's names
                "observation.state": np.hstack([demo.obs["ee_states"], demo.obs["gripper_states"]]).astype(np.float32),
                "action": demo.actions.astype(np.float32)}
    init = [r["init_state"] for r in summary["tried"] if r["success"]][index]
    return AlignedEpisode(fps=float(ROBOT.sim.control_hz), features=features, task=summary["instruction"],
                          source=f"sim:{suite}/{summary['task_id']}", source_episode=f"init_state_{init}",
                          names={"observation.state": list(sim.state_names), "action": list(sim.action_names)},
                          provenance={"image_orientation": "upright"})


def episode_log(demo: LiberoDemo, index: int) -> EpisodeLog:
    """A demo as the robosuite recorder's EpisodeLog: samples at the control rate."""
    upright = {cam: np.ascontiguousarray(demo.obs[key][:, ::-1, ::-1]) for key, cam in HDF5_CAMERAS.items()}
    q = demo.obs["joint_states"].astype(np.float64)
    eef = np.hstack([demo.obs["ee_states"], demo.obs["gripper_states"]]).astype(np.float64)
    t = np.arange(len(q), dtype=np.int64) * (10**9 // ROBOT.sim.control_hz)
    return EpisodeLog(seed=index, success=True, images=upright, states=eef.astype(np.float32),
                      actions=demo.actions.astype(np.float32), sample_ns=t, arm_q=q,
                      arm_dq=np.gradient(q, 1 / ROBOT.sim.control_hz, axis=0) if len(q) > 1 else np.zeros_like(q), eef=eef, fps=ROBOT.sim.control_hz)


def write_rig_recording(path: Path, fmt: str, demo: LiberoDemo, index: int, instruction: str) -> dict:
    """One demo as a rig recording at `path`; returns the recorder's truth for it."""
    from wp_data.sim.recording.bag_writers import write_mcap, write_rosbag
    from wp_data.sim.recording.recorder import EPOCH_NS, Knobs, rig_messages
    msgs, truth = rig_messages(episode_log(demo, index), instruction, Knobs(), EPOCH_NS + index * 1000 * 10**9)
    if fmt == "mcap":
        write_mcap(path, msgs)
    else:
        write_rosbag(path, msgs, 1 if fmt == "rosbag1" else 2)
    return truth


def record_libero(suite: str, task_ids: list[int], episodes: int, out: Path, image_size: int = 128,
                  fmt: str = "libero-hdf5", randomize: tuple[str, ...] = (), randomize_max_level: int = 3,
                  first_init: int = 0, executor: Executor = Executor()) -> dict:
    """Record `episodes` expert demos per task of `suite` into `out`, from init state
    `first_init` on, each episode randomised on one of `randomize` (see the module doc),
    the tasks run by `executor` (`workers` at a time). The output does not depend on it.

    `libero-hdf5`: one `<task>_demo.hdf5` per task; `lerobot`: one LeRobot v3.0 dataset in
    `out/dataset` (every frame, settling steps included, as the HDF5 has them); `mcap`,
    `rosbag1`, `rosbag2`: one rig recording per demo (see the module doc). `out` must
    be new or empty; everything is written into a staging folder that replaces it at the
    end, with `record.json` (per task: init states tried, successes) written last.
    """
    if fmt not in LIBERO_FORMATS:
        raise UserError(f"--format with --suite must be one of {', '.join(LIBERO_FORMATS)}, got {fmt!r}")
    if episodes < 1:
        raise UserError("--episodes must be at least 1")
    if bad := [a for a in randomize if a not in LIBERO_RANDOMIZABLE]:
        raise UserError(f"--randomize with --suite: cannot randomise {bad}; choose from {', '.join(LIBERO_RANDOMIZABLE)}")
    if not 1 <= randomize_max_level <= 5:
        raise UserError(f"--randomize-max-level must be 1-5, got {randomize_max_level}")
    tasks: list[dict] = []
    jobs = [(suite, t, episodes, image_size, tuple(randomize), randomize_max_level, first_init) for t in task_ids]

    def recorded():   # a task's demos are in memory from its end until they are written
        # one task per process: each builds its own LIBERO env (about 16 s), so tasks, not
        # episodes, are what parallelises; results in task order whatever the executor
        for info, demos, summary in executor.map(task_demos, jobs):
            tasks.append(summary)
            if fmt == "libero-hdf5":
                summary["file"] = info.file_name if demos else None
                if demos:
                    write_demo_file(staging / info.file_name, info, demos)
            elif fmt in RIG_FORMATS:
                from wp_data.sim.recording.recorder import episode_name
                summary["files"] = []
                for d in demos:
                    index = sum(len(t.get("files", [])) for t in tasks)    # numbered across tasks
                    write_rig_recording(staging / episode_name(index, fmt), fmt, d, index, info.language_instruction)
                    summary["files"].append(episode_name(index, fmt))
            else:
                yield from (aligned_episode(suite, summary, i, d) for i, d in enumerate(demos))

    with staged_recording(out) as staging:
        if fmt == "lerobot":
            from wp_data.lerobot.writer import write_dataset
            write_dataset(recorded(), staging / "dataset", robot_type=ROBOT.robot_type)
        else:
            for _ in recorded():
                pass
        summary = {"version": 1, "suite": suite, "format": fmt, "fps": 20, "image_size": image_size,
                   "image_convention": "opengl" if fmt == "libero-hdf5" else "upright",
                   "profile": "pipelines/sim_mcap.yaml" if fmt in RIG_FORMATS else None,
                   "episodes_per_task": episodes, "randomize": list(randomize),
                   "randomize_max_level": randomize_max_level, "first_init": first_init, "tasks": tasks}
        (staging / "record.json").write_text(json.dumps(summary, indent=2))
    return summary
