"""Record scripted sim demos the way a real teleop rig logs them.

Per episode one recording (MCAP, ROS 1 .bag or ROS 2 bag folder) with:

| topic | type | rate | clock |
|---|---|---|---|
| /cam_agentview/image_raw/compressed, /cam_wrist/image_raw/compressed | sensor_msgs/CompressedImage (JPEG) | fps (20 Hz; `--fps` 10, 30) | header = capture + lag + jitter + clock offset |
| /joint_states | sensor_msgs/JointState (7 arm joints, position + velocity) | 100 Hz (every 5th physics substep) | header |
| /gripper/joint_states | sensor_msgs/JointState (2 finger joints, robosuite signs) | 100 Hz | header |
| /eef_state | std_msgs/Float64MultiArray [x y z ax ay az] | 100 Hz | log only |
| /teleop/twist | geometry_msgs/TwistStamped: the OSC delta command in controller units [-1, 1] | fps | header |
| /teleop/gripper | std_msgs/Float32: commanded finger width, 0.04 open .. 0.0 closed | fps | log only |
| /task | std_msgs/String: the instruction | once | log only |

Realism knobs with known ground truth (`Knobs`) are written to `truth.json`: camera stamp
jitter, a constant lag per camera, dropped frames, a camera-header vs log clock offset and
an inverted gripper command. A camera lag means the image shows the scene `lag` ms before
its stamp: content of capture time t, stamped t + lag, while the joint states are stamped
when sampled. `truth/episode_NNNN.npz` keeps the exact per-frame state and
action, so a round trip through `wp-data ingest` can be checked to the bit. `--format
lerobot` skips the rig and writes the frames straight through the dataset writer.
"""
from __future__ import annotations

import io
import json
import os
import shutil
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from wp_data.core.errors import UserError
from wp_data.embodiments import simulated
from wp_data.core.executor import Executor, PerWorker
from wp_data.core.outputs import output_lock, staged_dir

FORMATS = ("mcap", "rosbag1", "rosbag2", "lerobot")
ROBOT = simulated("panda")    # the robosuite suite's robot (wp_data/embodiments/panda.yaml)
TOPICS = {
    **{cam: f"/cam_{cam}/image_raw/compressed" for cam in ROBOT.sim.cameras},
    "joint_states": "/joint_states",
    "gripper_state": "/gripper/joint_states",
    "eef_state": "/eef_state",
    "twist": "/teleop/twist",
    "gripper_command": "/teleop/gripper",
    "task": "/task",
}
JOINT_RATE_HZ = 100
GRIPPER_OPEN_WIDTH, GRIPPER_CLOSED_WIDTH = ROBOT.gripper.open, ROBOT.gripper.closed
ARM_JOINTS = list(ROBOT.sim.arm_joints)
FINGER_JOINTS = list(ROBOT.sim.finger_joints)
EPOCH_NS = 1_767_225_600 * 10**9          # 2026-01-01T00:00:00Z: header stamps look like wall time
TRANSPORT_MS = 1.0                        # camera driver -> logger delay (log time after capture)


@dataclass
class Knobs:
    """Defects a rig has, each with known ground truth (all off by default)."""
    camera_jitter_ms: float = 0.0                          # std of per-frame stamp noise
    camera_lag_ms: dict[str, float] = field(default_factory=dict)   # constant, per camera
    drop_rate: float = 0.0                                 # probability a camera frame is lost
    clock_offset_ms: float = 0.0                           # camera header clock minus log clock
    invert_gripper: bool = False                           # gripper command published inverted
    # Scene randomisation (not a rig defect): each episode gets one of these perturbation
    # axes at a random level, e.g. a broader corpus for the WAM than the policy sees.
    randomize: tuple[str, ...] = ()
    randomize_max_level: int = 3

    def check(self) -> None:
        if bad := [a for a in self.randomize if a not in RANDOMIZABLE]:
            raise UserError(f"--randomize: cannot randomise {bad}; choose from {', '.join(RANDOMIZABLE)}")
        if not 1 <= self.randomize_max_level <= 5:
            raise UserError(f"--randomize-max-level must be 1-5, got {self.randomize_max_level}")
        if not 0 <= self.drop_rate < 1:
            raise UserError(f"--drop-rate must be in [0, 1), got {self.drop_rate}")
        if self.camera_jitter_ms < 0:
            raise UserError(f"--camera-jitter-ms must be >= 0, got {self.camera_jitter_ms}")

    @property
    def any(self) -> bool:
        return bool(self.camera_jitter_ms or any(self.camera_lag_ms.values()) or self.drop_rate
                    or self.clock_offset_ms or self.invert_gripper)


@dataclass
class EpisodeLog:
    """What the sim produced: frames and commands at `fps`, joint samples at 100 Hz."""
    seed: int
    success: bool
    images: dict[str, np.ndarray]      # camera -> [T, H, W, 3] (observation before action k)
    states: np.ndarray                 # [T, 8] float32, the dataset state of frame k
    actions: np.ndarray                # [T, 7] commanded action k
    sample_ns: np.ndarray              # [S] times of the 100 Hz samples, from episode start
    arm_q: np.ndarray                  # [S, 7]
    arm_dq: np.ndarray                 # [S, 7]
    eef: np.ndarray                    # [S, 8] eef xyz, axis-angle, finger q (float64)
    fps: int = 20

    def frame_ns(self, k) -> int:
        """Capture time of frame k from episode start (whole ns; 30 fps is not)."""
        return k * 10**9 // self.fps

    @property
    def steps(self) -> int:
        return len(self.actions)


class SubstepSampler:
    """Samples arm joints and eef state every few physics substeps (wrapping the sim's step).

    robosuite runs 25 substeps of 2 ms per 20 Hz control step; every 5th gives 100 Hz (at
    30 Hz: 20 substeps of 1/600 s, every 6th).
    """

    def __init__(self, task, rate_hz: int = JOINT_RATE_HZ):
        self.task, self.sim = task, task.env.sim
        self.substeps_per_s = int(round(1 / task.env.model_timestep))
        self.every = self.substeps_per_s // rate_hz
        assert self.every * rate_hz == self.substeps_per_s, "joint rate is not a whole number of substeps"
        self.count, self.samples = 0, []

    def sample(self) -> None:
        q, dq = self.task.joint_state()
        self.samples.append((self.count * 10**9 // self.substeps_per_s, q, dq, self.task.eef_state()))

    def _wrap(self, step):
        def run(*args, **kwargs):
            step(*args, **kwargs)
            self.count += 1
            if self.count % self.every == 0:
                self.sample()
        return run

    def __enter__(self) -> "SubstepSampler":
        self.sample()
        self.sim.step = self._wrap(self.sim.step)   # robosuite 1.4 steps physics only here
        return self

    def __exit__(self, *exc) -> None:
        del self.sim.step   # back to the class's own method

    def arrays(self) -> tuple[np.ndarray, ...]:
        t, q, dq, eef = (np.array(v) for v in zip(*self.samples))
        return t.astype(np.int64), q, dq, eef


def simulate(task, seed: int, perturbation=None) -> EpisodeLog:
    """Run the seeded expert for one episode, sampling the arm at 100 Hz from the physics."""
    from wp_data.sim.envs.experts import Expert
    obs = task.reset(seed, perturbation)
    expert = Expert(task, seed)
    images = {c: [] for c in task.cameras}
    states, actions = [], []
    with SubstepSampler(task) as sampler:
        for _ in range(task.steps(task.spec.horizon)):
            for c in task.cameras:
                images[c].append(obs[c])
            states.append(obs["state"])
            action = expert.act(obs)
            actions.append(action)
            obs = task.step(action)
            if task.success():
                break
    assert sampler.count * task.control_hz == len(actions) * sampler.substeps_per_s, "substeps per step changed"
    return EpisodeLog(seed, task.success(), {c: np.stack(v) for c, v in images.items()},
                      np.stack(states).astype(np.float32), np.stack(actions).astype(np.float32),
                      *sampler.arrays(), fps=task.control_hz)


# -- the rig: messages with stamps --------------------------------------------------------

def _stamp(ns: int) -> dict:
    sec, nsec = divmod(int(ns), 10**9)
    return {"sec": sec, "nanosec": nsec}


def _header(ns: int, frame: str) -> dict:
    return {"stamp": _stamp(ns), "frame_id": frame}


def _jpeg(img: np.ndarray) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def rig_messages(log: EpisodeLog, instruction: str, knobs: Knobs, t0_ns: int) -> tuple[list, dict]:
    """(messages [(log_ns, topic, msgtype, fields)], ground truth) for one episode."""
    rng = np.random.default_rng([log.seed, 7])
    ms = 10**6
    msgs = [(t0_ns, TOPICS["task"], "std_msgs/msg/String", {"data": instruction})]
    truth = {"t0_ns": t0_ns, "frames": log.steps, "cameras": {}}
    for cam, frames in log.images.items():
        lag = float(knobs.camera_lag_ms.get(cam, 0.0))
        dropped = []
        for k, img in enumerate(frames):
            jitter = rng.normal(0, knobs.camera_jitter_ms) if knobs.camera_jitter_ms else 0.0
            lost = knobs.drop_rate and rng.random() < knobs.drop_rate and 0 < k < len(frames) - 1
            capture = t0_ns + log.frame_ns(k)
            if lost:
                dropped.append(k)
                continue
            stamp = capture + int(round((lag + jitter) * ms))
            header = stamp + int(round(knobs.clock_offset_ms * ms))
            msgs.append((stamp + int(TRANSPORT_MS * ms), TOPICS[cam], "sensor_msgs/msg/CompressedImage",
                         {"header": _header(header, cam), "format": "jpeg", "data": _jpeg(img)}))
        truth["cameras"][cam] = {
            "topic": TOPICS[cam], "lag_ms": lag, "jitter_ms": knobs.camera_jitter_ms,
            "clock_offset_ms": knobs.clock_offset_ms, "transport_ms": TRANSPORT_MS,
            "header_minus_log_ms": knobs.clock_offset_ms - TRANSPORT_MS,
            "dropped_frames": dropped, "dropped_capture_ns": [t0_ns + log.frame_ns(k) for k in dropped]}
    for i, t in enumerate(log.sample_ns):
        t = t0_ns + int(t)
        log_ns = t   # logged on the robot PC itself: log time = stamp
        msgs.append((log_ns, TOPICS["joint_states"], "sensor_msgs/msg/JointState",
                     {"header": _header(t, ROBOT.sim.base_frame), "name": ARM_JOINTS,
                      "position": log.arm_q[i], "velocity": log.arm_dq[i], "effort": np.zeros(0)}))
        msgs.append((log_ns, TOPICS["gripper_state"], "sensor_msgs/msg/JointState",
                     {"header": _header(t, ROBOT.sim.hand_frame), "name": FINGER_JOINTS,
                      "position": log.eef[i, 6:8], "velocity": np.zeros(0), "effort": np.zeros(0)}))
        msgs.append((log_ns, TOPICS["eef_state"], "std_msgs/msg/Float64MultiArray",
                     {"layout": {"dim": [], "data_offset": 0}, "data": log.eef[i, :6]}))
    for k, a in enumerate(log.actions.astype(np.float64)):
        t = t0_ns + log.frame_ns(k)
        closing = a[6] > 0
        if knobs.invert_gripper:
            closing = not closing
        msgs.append((t, TOPICS["twist"], "geometry_msgs/msg/TwistStamped",
                     {"header": _header(t, ROBOT.sim.base_frame),
                      "twist": {"linear": dict(zip("xyz", a[:3])), "angular": dict(zip("xyz", a[3:6]))}}))
        msgs.append((t, TOPICS["gripper_command"], "std_msgs/msg/Float32",
                     {"data": GRIPPER_CLOSED_WIDTH if closing else GRIPPER_OPEN_WIDTH}))
    truth["gripper_command_inverted"] = knobs.invert_gripper
    truth["joint_rate_hz"] = JOINT_RATE_HZ
    msgs.sort(key=lambda m: m[0])
    return msgs, truth


def episode_name(index: int, fmt: str) -> str:
    return f"episode_{index:04d}" + {"mcap": ".mcap", "rosbag1": ".bag", "rosbag2": ""}[fmt]


# -- episodes in worker processes ---------------------------------------------------------

RANDOMIZABLE = ("camera", "robot", "language", "light", "background", "noise")  # layout rebuilds the scene


def randomization(seed: int, axes: tuple[str, ...], max_level: int):
    """The perturbation a randomised recording gets for `seed`: one of `axes` at level 1..max."""
    from wp_data.sim.envs.perturb import Perturbation
    if not axes:
        return None
    rng = np.random.default_rng([seed, 7])
    return Perturbation(str(rng.choice(axes)), int(rng.integers(1, max_level + 1)), seed)


def _open_task(task: str, image_size: int, fps: int):
    """A worker's simulator, built once and reused for each of its seeds."""
    from wp_data.sim.envs.tasks import SimTask
    return SimTask(task, image_size, control_hz=fps)


def _attempt(sim, job: tuple[int, str, Knobs, str]) -> dict:
    """Simulate one seed on this worker's `sim`; write its recording under a temporary name.
    Returns its record."""
    seed, fmt, knobs, staging = job
    perturbation = randomization(seed, knobs.randomize, knobs.randomize_max_level)
    log = simulate(sim, seed, perturbation)
    rec = {"seed": seed, "success": log.success, "steps": log.steps}
    if perturbation is not None:
        rec["perturbation"] = {"axis": perturbation.axis, "level": perturbation.level}
    if fmt == "lerobot":
        rec["log"] = log
        return rec
    msgs, truth = rig_messages(log, sim.instruction, knobs, EPOCH_NS + seed * 100 * 10**9)
    path = Path(staging) / f"attempt_{seed:06d}{'.bag' if fmt == 'rosbag1' else '.mcap' if fmt == 'mcap' else ''}"
    from wp_data.sim.recording.bag_writers import write_mcap, write_rosbag
    if fmt == "mcap":
        write_mcap(path, msgs)
    else:
        write_rosbag(path, msgs, 1 if fmt == "rosbag1" else 2)
    np.savez(Path(staging) / f"attempt_{seed:06d}.npz", state=log.states, action=log.actions)
    rec.update(truth, path=str(path))
    return rec


def _attempts(task: str, image_size: int, fps: int, jobs: list, executor: Executor):
    """Attempts in seed order, wherever `executor` runs them, each worker with its own SimTask."""
    return executor.map(_attempt, [(job,) for job in jobs], worker=PerWorker(_open_task, (task, image_size, fps)))


def record(task: str, episodes: int, out: Path, fmt: str = "mcap", seed: int = 0, image_size: int = 64,
           knobs: Knobs | None = None, keep_failed: bool = False, fps: int = 20,
           executor: Executor = Executor()) -> dict:
    """Record `episodes` (successful, unless keep_failed) expert episodes into `out`, the
    attempts run by `executor` (`workers` episodes at a time).

    Tries seeds seed, seed+1, ... (at most 3x + 5 attempts). Everything is written into a
    staging folder and renamed into place at the end; truth.json is written last.
    """
    from wp_data.sim.envs.tasks import IMAGE_CONVENTION, physics_timestep, task_spec
    spec, knobs = task_spec(task), knobs or Knobs()
    knobs.check()
    physics_timestep(fps)     # refuses a rate the physics cannot step evenly
    if fmt not in FORMATS:
        raise UserError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "lerobot" and knobs.any:
        raise UserError("rig defects (jitter, lag, drops, clock offset, gripper inversion) need a recording "
                        "format (mcap, rosbag1, rosbag2), not lerobot")
    if episodes < 1:
        raise UserError("--episodes must be at least 1")
    with staged_recording(out) as staging:
        (staging / "truth").mkdir()
        kept, discarded = _run_attempts(spec.name, episodes, fmt, seed, executor, image_size, fps, knobs,
                                        keep_failed, staging)
        if fmt == "lerobot":
            from wp_data.lerobot.writer import write_dataset
            write_dataset((_aligned(r.pop("log"), spec) for r in kept), staging / "dataset",
                          robot_type=ROBOT.robot_type)
        truth = {"version": 1, "task": spec.name, "instruction": spec.instruction, "format": fmt, "fps": fps,
                 "image_size": image_size, "image_orientation": IMAGE_CONVENTION, "topics": TOPICS,
                 "gripper_command": {"open": GRIPPER_OPEN_WIDTH, "closed": GRIPPER_CLOSED_WIDTH},
                 "knobs": asdict(knobs), "episodes": [{k: v for k, v in r.items() if k not in ("log", "path")}
                                                      for r in kept], "discarded": discarded}
        (staging / "truth.json").write_text(json.dumps(truth, indent=2))
    return truth


@contextmanager
def staged_recording(out: Path) -> Iterator[Path]:
    """A fresh staging folder beside `out`, renamed onto it when the block ends without error.

    `out` must be new or empty; one recorder per `out` holds its lock (a second would clear
    the first's staging folder); on any error the staging folder goes, and `out` is untouched.
    """
    if out.exists() and any(out.iterdir()):
        raise UserError(f"--out {out}: folder exists and is not empty")
    with output_lock(out, "sim record"):
        staging = out.with_name(f".{out.name}.partial")
        shutil.rmtree(staging, ignore_errors=True)   # a killed recorder's
        with staged_dir(out, "sim record", staging=staging) as staging:   # never half a recording
            staging.mkdir(parents=True)
            yield staging


def _run_attempts(task: str, episodes: int, fmt: str, seed: int, executor: Executor, image_size: int, fps: int,
                  knobs: Knobs, keep_failed: bool, staging: Path) -> tuple[list[dict], list[int]]:
    """Try seeds in order until `episodes` are kept; returns (kept records, failed seeds)."""
    from tqdm import tqdm
    kept, discarded = [], []
    next_seed, limit = seed, seed + 3 * episodes + 5
    with tqdm(total=episodes, desc=f"record {task}", unit="ep", file=sys.stderr) as bar:
        while len(kept) < episodes and next_seed < limit:
            # a few seeds beyond the need while workers are free, never more workers than episodes
            spare = min(executor.workers, episodes)
            batch = list(range(next_seed, min(limit, next_seed + max(spare, episodes - len(kept)))))
            next_seed = batch[-1] + 1
            for rec in _attempts(task, image_size, fps, [(s, fmt, knobs, str(staging)) for s in batch], executor):
                if len(kept) < episodes and (rec["success"] or keep_failed):
                    _place(rec, len(kept), fmt, staging)
                    kept.append(rec)
                    bar.update(1)
                else:
                    _discard(rec, staging)
                    if not rec["success"]:
                        discarded.append(rec["seed"])
    return kept, discarded


def _place(rec: dict, index: int, fmt: str, staging: Path) -> None:
    if fmt == "lerobot":
        rec["file"] = "dataset"
        return
    name = episode_name(index, fmt)
    os.replace(rec["path"], staging / name)
    os.replace(staging / f"attempt_{rec['seed']:06d}.npz", staging / "truth" / f"episode_{index:04d}.npz")
    rec["file"] = name


def _discard(rec: dict, staging: Path) -> None:
    if "path" in rec:
        p = Path(rec["path"])
        shutil.rmtree(p) if p.is_dir() else p.unlink(missing_ok=True)
        (staging / f"attempt_{rec['seed']:06d}.npz").unlink(missing_ok=True)


def _aligned(log: EpisodeLog, spec):
    from wp_data.core.episode import AlignedEpisode
    from wp_data.sim.envs.tasks import ACTION_NAMES, IMAGE_CONVENTION, STATE_NAMES
    features = {f"observation.images.{c}": v for c, v in log.images.items()}
    features.update({"observation.state": log.states, "action": log.actions})
    return AlignedEpisode(fps=float(log.fps), features=features, task=spec.instruction, source=f"sim:{spec.name}",
                          source_episode=str(log.seed),
                          names={"observation.state": STATE_NAMES, "action": ACTION_NAMES},
                          provenance={"image_orientation": {c: IMAGE_CONVENTION for c in log.images}})
