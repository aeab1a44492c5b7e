"""A zoo of drawn rigs, each with the truth a correct pipeline must recover.

`draw(seed)` draws one rig spec from a seeded grid: one arm of 4-7 joints, a bimanual pair
(2 x 6 joints + fingers: 14-D), or an arm on a mobile base; the gripper in 0..1, metres,
0..100, 0..255 or radians, either way round, on its own topic (a bare Float32 or a
JointState), inside the arm's JointState, or absent; a gripper command with its own range;
1-4 cameras with arbitrary names at 10-60 Hz, mixed, 0-80 ms latency, JPEG or raw; and a
container (ROS 2 bag, ROS 1 bag, MCAP with ROS 2 messages, MCAP with Foxglove schemas as
protobuf or JSON). `write(draw, folder, n)` writes `n` one-episode recordings of it with
tests/support/rigs.py's generator and returns their truth.

`Draw.truth` says what the pipeline must find: which topic (and joint name) is the gripper and
its raw open/closed, the command's own range, each camera's name, topic and latency, the
state width after ingest. The zoo's tests hold the pipeline to it: right, or a line saying
what it could not decide; never a silently wrong result.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from support.rigs import Camera, Rig, write_rig

# the gripper's raw (open, closed) in each unit a rig may use
UNITS = {"unit": (0.0, 1.0), "metres": (0.085, 0.0), "percent": (100.0, 0.0), "byte": (0.0, 255.0),
         "radians": (0.8, 0.0)}
PLACEMENTS = ("float_topic", "joint_topic", "in_joints", None)
COMMAND_RANGES = {"state": None, "unit": (0.0, 1.0), "signed": (-1.0, 1.0), "inverted_unit": (1.0, 0.0)}
CAMERA_NAMES = ["front", "side", "top", "wrist", "cam_high", "cam_low", "overhead", "left_view", "zed", "d405",
                "scene", "table"]
RATES = [10.0, 15.0, 20.0, 30.0, 60.0]
CONTAINERS = ("rosbag2_sqlite3", "rosbag2_mcap", "rosbag1", "mcap", "foxglove_protobuf", "foxglove_json", "lerobot")
JOINT_STYLES = ("joint_{i}", "j{i}", "{arm}_joint{i}", "axis_{i}")


@dataclass(frozen=True)
class Draw:
    seed: int
    rig: Rig
    container: str
    units: str | None               # the gripper's unit (None: no gripper)
    placement: str | None
    command: str | None             # the gripper command's range key (None: no gripper command)
    truth: dict = field(default_factory=dict)

    def __str__(self) -> str:
        cams = ", ".join(f"{c.name}@{c.hz:g}Hz+{c.latency_ms:g}ms" for c in self.rig.cameras)
        arms = "+".join(f"{len(j)}j" for j in self.rig.arms.values())
        return (f"draw {self.seed}: {self.container}, arms {arms}{' + base' if self.rig.base else ''}, "
                f"gripper {self.units} {self.placement} cmd {self.command}, cameras {cams}")


def draw(seed: int, containers: tuple[str, ...] = CONTAINERS) -> Draw:
    rng = np.random.default_rng([30, seed])
    layout = rng.choice(["arm", "arm", "arm", "bimanual", "mobile"])
    style = str(rng.choice(JOINT_STYLES))
    arm_names = ["left", "right"] if layout == "bimanual" else ["arm"]
    n_joints = 6 if layout == "bimanual" else int(rng.integers(4, 8))
    arms = {a: [style.format(i=i + 1, arm=a) if layout != "bimanual" or "{arm}" in style
                else f"{a}_{style.format(i=i + 1, arm=a)}" for i in range(n_joints)] for a in arm_names}
    joint_topics = {a: "/joint_states" if len(arms) == 1 else f"/{a}/joint_states" for a in arms}

    units = str(rng.choice(list(UNITS)))
    lo_hi = UNITS[units]
    if rng.random() < 0.3:                               # the other way round
        lo_hi = lo_hi[::-1]
    placement = "in_joints" if layout == "bimanual" else PLACEMENTS[int(rng.integers(len(PLACEMENTS)))]
    if placement is None:
        units = None
    gripper_topic = gripper_type = None
    if placement == "float_topic":
        gripper_topic, gripper_type = "/gripper/state", "std_msgs/msg/Float32"
    elif placement == "joint_topic":
        gripper_topic, gripper_type = "/gripper/joint_states", "sensor_msgs/msg/JointState"
    finger_names = {a: f"{a}_finger_joint" if len(arms) > 1 else "gripper_finger_joint" for a in arms}

    command = None
    cmd_range = None
    twist = layout != "bimanual" and rng.random() < 0.85
    if placement is not None and layout != "bimanual" and rng.random() < 0.7:
        command = str(rng.choice(list(COMMAND_RANGES)))
        cmd_range = COMMAND_RANGES[command]

    n_cams = int(rng.integers(1, 5))
    names = [str(n) for n in rng.choice(CAMERA_NAMES, n_cams, replace=False)]
    cameras = []
    for k, name in enumerate(names):
        hz = 30.0 if k == 0 else float(rng.choice(RATES))   # the reference camera sets the fps
        latency = 0.0 if rng.random() < 0.5 else float(np.round(rng.uniform(10, 80)))
        jpeg = bool(rng.random() < 0.75)
        topic = f"/{name}/image_raw/compressed" if jpeg else f"/{name}/image_raw"
        mount = "wrist:" + arm_names[0] if "wrist" in name else ("base" if layout == "mobile" else "world")
        cameras.append(Camera(name, topic, hz, jpeg=jpeg, latency_ms=latency, mount=mount))
    rig = Rig(f"zoo{seed}", arms, cameras, joint_topics, finger_in_joints=placement == "in_joints",
              gripper_topic=gripper_topic, gripper_type=gripper_type or "sensor_msgs/msg/JointState",
              twist_topic="/servo/delta_twist" if twist else None,
              gripper_cmd_topic="/gripper/command" if command else None,
              array_cmd_topic="/bimanual/command" if layout == "bimanual" else None,
              base=layout == "mobile", gripper_open=lo_hi[0], gripper_closed=lo_hi[1],
              cmd_open=None if cmd_range is None else cmd_range[0],
              cmd_closed=None if cmd_range is None else cmd_range[1],
              finger_names=finger_names)
    container = containers[int(rng.integers(len(containers)))]
    if container == "lerobot":       # frames on one clock: no per-camera stamps, so no latency to find
        rig = replace(rig, cameras=[replace(c, latency_ms=0.0, hz=30.0) for c in rig.cameras])
    return Draw(seed, rig, container, units, placement, command, _truth(rig, placement, lo_hi, cmd_range))


def _truth(rig: Rig, placement: str | None, lo_hi: tuple[float, float], cmd_range) -> dict:
    grip = None
    if placement is not None:
        grip = {"topic": rig.gripper_topic or next(iter(rig.joint_topics.values())),
                "name": None if placement in ("float_topic",) else (
                    "gripper_finger_joint" if placement == "joint_topic" else rig.finger_name(next(iter(rig.arms)))),
                "open": lo_hi[0], "closed": lo_hi[1]}
    joints = sum(len(j) for j in rig.arms.values())
    fingers = len(rig.arms) if placement == "in_joints" else 0
    return {"gripper": grip,
            "command": None if not rig.gripper_cmd_topic else {
                "topic": rig.gripper_cmd_topic,
                "open": lo_hi[0] if cmd_range is None else cmd_range[0],
                "closed": lo_hi[1] if cmd_range is None else cmd_range[1]},
            "cameras": {c.name: {"topic": c.topic, "hz": c.hz, "latency_ms": c.latency_ms} for c in rig.cameras},
            "state_dim": joints + fingers + (1 if rig.gripper_topic else 0) + (6 if rig.base else 0)}


def suffix(container: str) -> str:
    return {"rosbag1": ".bag", "mcap": ".mcap", "foxglove_protobuf": ".mcap", "foxglove_json": ".mcap"}.get(container, "")


def write(d: Draw, folder: Path, n: int = 2, seconds: float = 3.0, size: tuple[int, int] = (24, 32)) -> list[dict]:
    """`n` one-episode recordings of the draw in `folder` (made), one file or bag folder each;
    a LeRobot draw is one dataset of `n` episodes at `folder`."""
    if d.container == "lerobot":
        return [write_lerobot(d, folder, n, seconds, size)]
    folder.mkdir(parents=True, exist_ok=True)
    return [write_rig(folder / f"take_{i}{suffix(d.container)}", d.rig, d.container, seconds, seed=i,
                      size=size) for i in range(n)]


# ---- judging: right, or said; never silently wrong ----

LATENCY_TOL_MS = 8.0


def undecided(profile_text: str) -> list[str]:
    """The starter profile's `# undecided:` lines."""
    return [ln.split("undecided:", 1)[1].strip() for ln in profile_text.splitlines()
            if ln.lstrip("# ").startswith("undecided:")]


def _close(a: float, b: float, span: float) -> bool:
    return abs(a - b) <= 0.02 * max(span, 1e-9)


def judge_profile(d: Draw, profile: dict, text: str) -> list[str]:
    """What the starter profile got silently wrong about the draw (empty: right, or said)."""
    wrong, said = [], " ".join(undecided(text))
    t = d.truth
    cams = {c["topic"]: c["name"] for c in profile.get("cameras") or []}
    for name, c in t["cameras"].items():
        if c["topic"] not in cams and c["topic"] not in said:
            wrong.append(f"camera {name} ({c['topic']}) neither in the profile nor undecided")
    if len(set(cams.values())) != len(cams):
        wrong.append(f"camera names not unique: {sorted(cams.values())}")
    if extra := sorted(set(cams) - {c["topic"] for c in t["cameras"].values()}):
        wrong.append(f"cameras that are not cameras: {extra}")
    g, pg = t["gripper"], profile.get("gripper")
    if g is None and pg is not None and "gripper" not in said:
        wrong.append(f"a gripper found on {pg.get('topic')} in a rig with none, and nothing said")
    if g is not None and pg is None and "gripper" not in said:
        wrong.append(f"the gripper on {g['topic']} missed, and nothing said")
    if g is not None and pg is not None:
        if pg.get("topic") != g["topic"] or (g["name"] and pg.get("names") not in (None, [g["name"]])):
            if "gripper" not in said:
                wrong.append(f"gripper taken from {pg.get('topic')} {pg.get('names')}, truth {g['topic']} {g['name']}")
        else:
            span = abs(g["open"] - g["closed"])
            got = sorted([pg.get("open", 0.04), pg.get("closed", 0.0)])
            if not (_close(got[0], min(g["open"], g["closed"]), span)
                    and _close(got[1], max(g["open"], g["closed"]), span)):
                wrong.append(f"gripper range {got} but the rig's is {g['open']}..{g['closed']}")
            swapped = _close(pg.get("open", 0.04), g["closed"], span)
            if swapped and "open" not in said:
                wrong.append("gripper open/closed the wrong way round, and nothing said")
    cmd, action = t["command"], profile.get("action") or {}
    if cmd is not None and pg is not None and action.get("gripper_topic") != cmd["topic"] \
            and "gripper command" not in said and "gripper_topic" not in said:
        wrong.append(f"the gripper command {cmd['topic']} not mapped, and nothing said")
    return wrong


def profile_polarity(d: Draw, profile: dict) -> int | None:
    """+1 when the profile maps the gripper state and its command the same way round as the
    rig, -1 when one of them is inverted against the other; None: no command to compare."""
    g, cmd, pg = d.truth["gripper"], d.truth["command"], profile.get("gripper")
    action = profile.get("action") or {}
    if g is None or cmd is None or pg is None or action.get("gripper_topic") != cmd["topic"]:
        return None
    span = abs(g["open"] - g["closed"])
    state_right = _close(pg.get("open", 0.04), g["open"], span)
    c_open = action.get("gripper_open", pg.get("open"))
    c_closed = action.get("gripper_closed", pg.get("closed"))
    cspan = abs(cmd["open"] - cmd["closed"])
    cmd_right = (c_open - c_closed) * (cmd["open"] - cmd["closed"]) > 0 if cspan > 0 else True
    return 1 if state_right == cmd_right else -1


def judge_report(d: Draw, profile: dict, report: dict) -> list[str]:
    """What `validate` of the raw recordings got silently wrong about the draw."""
    wrong = []
    checks = {c["id"]: c for c in report["checks"]}
    findings = [f for f in report["findings"]]
    pol = checks.get("GRIPPER_POLARITY")
    sign = profile_polarity(d, profile)
    if pol is not None:
        judged = pol["status"] != "not judged"
        if sign is None and judged and pol["status"] == "pass":
            wrong.append("GRIPPER_POLARITY passes with no gripper command to compare")
        if sign == -1 and judged and pol["findings"] == 0:
            wrong.append("GRIPPER_POLARITY passes an inverted gripper")
        if sign == 1 and pol["findings"]:
            wrong.append("GRIPPER_POLARITY flags a gripper mapped the right way round")
    if profile.get("gripper") is None:
        for cid, c in checks.items():
            if cid.startswith("GRIPPER_") and c["status"] == "pass":
                wrong.append(f"{cid} passes on a profile with no gripper")
    lat = checks.get("CAMERA_LATENCY")
    names = {c["topic"]: c["name"] for c in profile.get("cameras") or []}
    for cam in d.truth["cameras"].values():
        name = names.get(cam["topic"])
        if name is None or lat is None:
            continue
        est = [f["value"] for f in findings if f["check"] == "CAMERA_LATENCY" and f.get("stream") == name]
        if est:
            if abs(est[0] - cam["latency_ms"]) > LATENCY_TOL_MS:
                wrong.append(f"CAMERA_LATENCY says {name} is {est[0]:.0f} ms late, truth {cam['latency_ms']:g} ms")
        elif name not in (lat.get("not_judged") or {}) and lat["status"] != "not judged":
            limit = lat["thresholds"]["max_latency_ms"] + LATENCY_TOL_MS
            if cam["latency_ms"] > limit:
                wrong.append(f"CAMERA_LATENCY passes {name}, {cam['latency_ms']:g} ms late")
    return wrong


def lerobot_names(d: Draw) -> list[str]:
    """The state's feature names as a LeRobot recorder writes them: the joints, then the gripper
    (named `gripper` unless it is a finger joint of the arm)."""
    names = [n for arm, joints in d.rig.arms.items() for n in
             [*joints, *([d.rig.finger_name(arm)] if d.rig.finger_in_joints else [])]]
    return names + (["gripper"] if d.rig.gripper_topic else [])


def write_lerobot(d: Draw, root: Path, n: int, seconds: float, size: tuple[int, int]) -> dict:
    """The draw as a LeRobot v3.0 dataset written by lerobot itself (tests/support/lerobot_rig.py): every
    camera at 30 fps, the state the joints and the gripper's raw reading in its units, the action
    the next frame's state (absolute targets, as a leader arm gives)."""
    from support.lerobot_rig import write_lerobot_dataset
    from support.rigs import T0_NS, _Plan, closing, joint_positions
    rig, fps, episodes = d.rig, 30, []
    for e in range(n):
        plan = _Plan(rig, seconds, 1, tuple(size), e, "put the part in the bin", 100.0, 90)
        t = (plan.spans[0][0] - T0_NS) / 1e9 + np.arange(int(seconds * fps) + 1) / fps
        cols = []
        for i, (arm, joints) in enumerate(rig.arms.items()):
            cols.append(joint_positions(t, i, len(joints)))
            if rig.finger_in_joints:
                cols.append(rig.closing_to_state(closing(t, seconds, i))[:, None])
        if rig.gripper_topic:
            cols.append(rig.closing_to_state(closing(t, seconds))[:, None])
        state = np.concatenate(cols, 1)
        images = {c.name: np.stack([plan.scene.render(c, float(x)) for x in t]) for c in rig.cameras}
        episodes.append({"state": state[:-1], "action": state[1:], "images": {k: v[:-1] for k, v in images.items()},
                         "task": "put the part in the bin"})
    names = lerobot_names(d)
    write_lerobot_dataset(root, fps, episodes, names, names, None, [c.name for c in rig.cameras])
    return {"path": str(root), "fmt": "lerobot", "state_names": names}


def judge_lerobot_profile(d: Draw, profile: dict, text: str) -> list[str]:
    """What inspect's starter profile of a LeRobot draw got silently wrong: the gripper is the
    state column the names say, with the rig's range, or it is said undecided."""
    wrong, said = [], " ".join(undecided(text))
    g = d.truth["gripper"]
    settings = (profile.get("validate") or {}).get("GRIPPER_RANGE", {})
    names = lerobot_names(d)
    if g is None:
        if settings.get("state_dim") is not None and "gripper" not in said:
            wrong.append(f"a gripper at state dim {settings['state_dim']} in a rig with none, and nothing said")
        return wrong
    if d.rig.finger_in_joints and len(d.rig.arms) > 1:
        return wrong                    # two fingers: one gripper section cannot hold them (said or not judged)
    want = len(names) - 1 if d.rig.gripper_topic else names.index(d.rig.finger_name(next(iter(d.rig.arms))))
    dim = settings.get("state_dim")
    if dim is None:
        if "gripper" not in said:
            wrong.append(f"the gripper ({names[want]}) not found, and nothing said")
        return wrong
    if dim % len(names) != want:
        wrong.append(f"gripper taken from state dim {dim} ({names[dim]}), truth {want} ({names[want]})")
    span = abs(g["open"] - g["closed"])
    got = sorted([settings.get("open", 0.0), settings.get("closed", 0.0)])
    if not (_close(got[0], min(g["open"], g["closed"]), span) and _close(got[1], max(g["open"], g["closed"]), span)) \
            and "gripper" not in said:
        wrong.append(f"gripper range {got}, the rig's {g['open']}..{g['closed']}, and nothing said")
    return wrong


def judge_lerobot_report(d: Draw, report: dict) -> list[str]:
    """What `validate` of a LeRobot draw got silently wrong: its action is the next state, so a
    gripper is never inverted against its command and never out of its range; with no gripper
    no gripper check may pass."""
    wrong, checks = [], {c["id"]: c for c in report["checks"]}
    g = d.truth["gripper"]
    two_fingers = d.rig.finger_in_joints and len(d.rig.arms) > 1
    for cid, c in checks.items():
        if not cid.startswith("GRIPPER_"):
            continue
        if (g is None or two_fingers) and c["status"] == "pass":
            wrong.append(f"{cid} passes on a rig with {'no gripper' if g is None else 'two grippers'}")
        if g is not None and not two_fingers and cid in ("GRIPPER_POLARITY", "GRIPPER_RANGE") and c["findings"]:
            wrong.append(f"{cid} flags a gripper read the right way ({c['findings']} finding(s))")
    return wrong
