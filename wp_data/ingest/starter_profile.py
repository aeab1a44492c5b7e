"""A starter recording profile from `inspect`'s report (wp_data.ingest.recording_report).

Image topics as cameras, JointState topics as state, the gripper state from a topic whose
name or type says so (named gripper/finger/hand/claw, a Float32 or finger joints; open/closed
from the values seen; undecided when several arms each carry a finger), nav_msgs/Odometry as
the base's planar state, the recorded teleop command (a twist, joy or pose; else an array
named like a command) as the action with a base's velocity command (a Twist on cmd_vel) in
`action.also` and a gripper command beside it, the task from a String topic, a marker split
when an episode-event topic says start/stop. Each guess, and what it could not decide, is
written as a comment above its section; with no gripper found the profile says so and the
GRIPPER_* checks are not judged. docs/profile.md is the reference of every field.
"""
from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

from wp_data.core.errors import UserError
from wp_data.ingest.recording_report import GRIPPER_WORDS, SCALAR_TYPES

# a gripper topic is a command when its name says so, else a state when its name or type says so
COMMAND_WORDS = re.compile(r"cmd|command|goal|target|setpoint|desired|teleop|action", re.I)


STATE_WORDS = re.compile(r"state|status|position|feedback|width|joint|measured", re.I)


DOCS = "docs/profile.md"


COMMAND_TYPES = {"geometry_msgs/TwistStamped": "twist", "geometry_msgs/Twist": "twist", "sensor_msgs/Joy": "joy",
                 "geometry_msgs/PoseStamped": "pose"}


EVENT_WORDS = re.compile(r"episode|event|marker", re.I)


# a velocity command for a mobile base (geometry_msgs/Twist on cmd_vel, /base/...): appended to the action
BASE_WORDS = re.compile(r"cmd_vel|base|mobile|wheel|nav", re.I)


PLANAR_TWIST = [0, 1, 5]     # linear.x, linear.y, angular.z: what a base on the floor is commanded


GENERIC_PARTS = {"image_raw", "compressed", "image", "image_rect", "image_color", "color", "rgb", "raw", "camera"}


def _camera_name(topic: str, taken: set[str], guesses: list[str]) -> str:
    """The camera's name in the dataset: its topic's first telling part (`/cam_front/image_raw`
    -> `cam_front`). Names come from the rig, never a role of another robot's: the WAM, the
    shards and the recipes take whatever cameras the dataset has."""
    parts = [p for p in topic.strip("/").split("/") if p and p.lower() not in GENERIC_PARTS]
    name = re.sub(r"\W", "_", parts[0] if parts else "camera")
    base, k = name, 1
    while name in taken:
        k += 1
        name = f"{base}{k}"
    guesses.append(f"camera {topic} -> {name} (after its topic)")
    taken.add(name)
    return name


def starter_profile(report: dict, action_topic: str | None = None, gripper_topic: str | None = None,
                    guesses: list[str] | None = None, undecided: list[str] | None = None) -> dict:
    """A profile dict a user edits: see the module docstring for what goes where. What was
    guessed, and why, is appended to `guesses`; what could not be decided to `undecided`
    (each starts with the section it is about)."""
    from wp_data.sources import messages as m
    guesses = [] if guesses is None else guesses
    undecided = [] if undecided is None else undecided
    by_topic = {t["topic"]: t for t in report["topics"]}
    usable = [t for t in report["topics"] if not t["note"] and t["count"]]
    taken: set[str] = set()
    named = {t["topic"]: _camera_name(t["topic"], taken, guesses) for t in usable if t["kind"] == "image"}
    cameras = [{"name": named[t["topic"]], "topic": t["topic"], "clock": _clock(t)}
               for t in usable if t["kind"] == "image"]
    _unread_cameras(report, {c["topic"] for c in cameras}, undecided)
    joints = [t for t in usable if m.canonical_type(t["type"]) == "sensor_msgs/JointState"]
    # two arms: left before right, as a bimanual command array usually has them
    joints.sort(key=lambda t: 0 if re.search(r"left", t["topic"], re.I) else 1 if re.search(r"right", t["topic"], re.I) else 2)
    with_fingers = [t for t in joints if any(GRIPPER_WORDS.search(n) for n in t.get("joint_names") or [])
                    and not GRIPPER_WORDS.search(t["topic"])]
    if len(with_fingers) > 1:   # two arms (bimanual), each with its finger: the gripper section takes one
        gripper, arm_names = None, {}
        undecided.append(f"gripper: {len(with_fingers)} arms carry a finger joint ("
                         + ", ".join(f"{t['topic']}: {_finger(t)}" for t in with_fingers)
                         + "); the gripper section takes one gripper, so each finger stays in the state as a "
                         "joint and the GRIPPER_* checks are not judged")
    else:
        gripper, arm_names = _gripper_state(usable, guesses, undecided)
    profile: dict[str, Any] = {"format": "auto"}
    reference = None
    if cameras:
        # the reference is the fastest camera (ties: the first listed), so aligning onto it
        # drops no frame of any camera; a slower reference would keep only every other frame
        # of a 30 Hz camera beside a 15 Hz one
        rates = [by_topic[c["topic"]]["rate_hz"] or 0.0 for c in cameras]
        reference = cameras[max(range(len(cameras)), key=lambda i: (round(rates[i]), -i))]
        rate = by_topic[reference["topic"]]["rate_hz"]
        profile["fps"] = max(1, round(rate)) if rate else 20
        why = (f"the fastest of {len(cameras)} cameras" if len(set(round(r) for r in rates)) > 1
               else "the first camera; all run at one rate")
        guesses.append(f"fps -> {profile['fps']} (the rate of {reference['topic']}, the reference camera: {why})")
        guesses.append(f"align.reference -> {reference['name']} ({why}; frames are timed on it)")
    state = []
    for t in joints:
        if gripper and t["topic"] == gripper["topic"] and t["topic"] not in arm_names:
            continue
        names = arm_names.get(t["topic"], t.get("joint_names") or None)
        state.append({"topic": t["topic"], "field": "position", "names": names, "clock": _clock(t)})
        guesses.append(f"state -> {t['topic']} ({len(names or [])} joints: {', '.join(names or [])})")
    for t in usable:
        if m.canonical_type(t["type"]) == m.ODOMETRY:
            state.append({"topic": t["topic"], "field": "planar", "clock": _clock(t)})
            guesses.append(f"state -> {t['topic']} (nav_msgs/Odometry: the base's x, y, yaw and its velocity "
                           "vx, vy, wz; field planar)")
    if not joints:
        undecided.append("state: no JointState topic; list the state topics by hand")
    texts = [t for t in usable if t["kind"] == "text"]
    events = [t for t in texts if EVENT_WORDS.search(t["topic"]) and {"start", "stop"} <= set(t.get("texts", []))]
    if events:
        profile["episodes"] = {"split": "marker", "topic": events[0]["topic"]}
        guesses.append(f"episodes -> marker split on {events[0]['topic']} (it says start/stop)")
    tasks = [t for t in texts if t not in events]
    if tasks:
        profile["task"] = {"topic": tasks[0]["topic"]}
        guesses.append(f"task -> {tasks[0]['topic']} (a String topic)")
    profile["cameras"] = cameras
    profile["state"] = state
    profile["gripper"] = gripper
    also: list[dict] = []
    if not action_topic:
        action_topic, gripper_topic, also = _command_topics(usable, gripper, guesses, undecided)
    profile["action"] = _action_section(by_topic, action_topic, gripper_topic)
    own = gripper.pop("command_range", None) if gripper else None
    if own and profile["action"].get("gripper_topic"):
        profile["action"]["gripper_open"], profile["action"]["gripper_closed"] = own
    if also and profile["action"].get("from") == "command":   # written before the gripper, as it is appended
        a = profile["action"]
        grip = a.pop("gripper_topic", None)
        a["also"] = also
        if grip:
            a["gripper_topic"] = grip
    if profile["action"].get("from") == "command" and not gripper_topic and gripper:
        undecided.append("action: no gripper command topic; the action has no gripper, so GRIPPER_POLARITY, "
                         "GRIPPER_LAG and the command checks are not judged (set action.gripper_topic)")
    # no policy: the default (hold for observations, nearest for commands) is causal
    profile["align"] = {"reference": reference["name"] if reference else None, "tolerance_ms": 50.0}
    from wp_data.core.profile import Profile
    Profile.model_validate(profile)   # what we write must load
    return profile


def _unread_cameras(report: dict, cameras: set[str], undecided: list[str]) -> None:
    """Each topic that looks like a camera but is not read as one is said, never left out
    silently: a dataset without its images still ingests."""
    from wp_data.sources import messages as m
    for t in report["topics"]:
        if t["topic"] in cameras or not m.image_like(t["type"], t["topic"]):
            continue
        why = t["note"] or ("no messages" if not t["count"] else
                            f"type {t['type'] or 'unknown'} is not an image type that is read")
        undecided.append(f"camera {t['topic']} ({t['type'] or 'no schema, ' + t['message_encoding']}) looks like a "
                         f"camera but is not in cameras: {why}. Readable: sensor_msgs Image/CompressedImage, "
                         "foxglove.CompressedImage/RawImage (JPEG, PNG, raw); docs/recordings.md")


def _clock(t: dict) -> str:
    return "header" if t["header_minus_log_ms"] is not None else "log"


def _finger(t: dict) -> str:
    return next(n for n in t.get("joint_names") or [] if GRIPPER_WORDS.search(n))


def _gripper_role(t: dict) -> str | None:
    """"state", "command" or None (the name and type do not say)."""
    from wp_data.sources import messages as m
    if m.canonical_type(t["type"]) == "sensor_msgs/JointState":
        return "state"
    if COMMAND_WORDS.search(t["topic"]):
        return "command"
    return "state" if STATE_WORDS.search(t["topic"]) else None


def _gripper_candidates(usable: list[dict]) -> list[dict]:
    """Topics a gripper may be on: named like one, or a JointState with finger joints."""
    from wp_data.sources import messages as m
    out = []
    for t in usable:
        ctype = m.canonical_type(t["type"])
        if t["kind"] in ("image", "text") or ctype in COMMAND_TYPES:
            continue
        fingers = [n for n in t.get("joint_names") or [] if GRIPPER_WORDS.search(n)]
        if GRIPPER_WORDS.search(t["topic"]) or fingers:
            out.append(t)
    return out


def _gripper_state(usable: list[dict], guesses: list[str], undecided: list[str]) -> tuple[dict | None, dict]:
    """The gripper section (or None: no gripper found) and, for a JointState that holds arm and
    finger joints together, the arm's joint names by topic."""
    from wp_data.sources import messages as m
    cands = _gripper_candidates(usable)
    states = [t for t in cands if _gripper_role(t) == "state"]
    # a topic of its own before finger joints inside the arm's joint states
    states.sort(key=lambda t: not GRIPPER_WORDS.search(t["topic"]))
    unsure = [t for t in cands if _gripper_role(t) is None]
    why = "named like a gripper"
    if not states and unsure:
        states = unsure[:1]
        undecided.append(f"gripper: {unsure[0]['topic']} is named like a gripper but not like a state or a "
                         "command; taken as the gripper state")
        why = "named like a gripper; state or command not said"
    if not states:
        undecided.append("gripper: no gripper found (no topic named gripper/finger/hand/claw, no finger "
                         f"joints); the GRIPPER_* checks are not judged. A gripper? add a gripper: section ({DOCS})")
        return None, {}
    t = states[0]
    ctype = m.canonical_type(t["type"])
    spec: dict[str, Any] = {"topic": t["topic"]}
    arm: dict[str, list[str]] = {}
    if ctype == "sensor_msgs/JointState":
        names = t.get("joint_names") or []
        fingers = [n for n in names if GRIPPER_WORDS.search(n)]
        spec["field"] = "position"
        if fingers:
            spec["names"] = fingers[:1]
            why = f"JointState with finger joint {fingers[0]}"
            if len(fingers) < len(names) and not GRIPPER_WORDS.search(t["topic"]):
                arm[t["topic"]] = [n for n in names if n not in fingers]
                why += f", beside the arm joints of {t['topic']}"
        else:
            spec["index"] = 0
            why = "a JointState named like a gripper (its first joint)"
    elif ctype in SCALAR_TYPES:
        spec["field"] = "data"
        if ctype.endswith("MultiArray"):
            spec["index"] = 0
        why = f"{ctype} named like a gripper state"
    else:
        undecided.append(f"gripper: {t['topic']} ({t['type']}) is named like a gripper; set gripper.field to "
                         "the message field that holds the opening")
        spec["field"] = "position"
    spec["clock"] = _clock(t)
    lo, hi = t.get("value_range") or (None, None)
    if lo is not None and hi - lo > 1e-9:
        spec["open"], spec["closed"] = round(hi, 6), round(lo, 6)
        guesses.append(f"gripper open {spec['open']:g}, closed {spec['closed']:g} (the widest and narrowest "
                       f"values seen on {t['topic']})")
        undecided.append("gripper: which end is open is not known from the data (taken: the larger value, as "
                         "for a finger width); `validate` says GRIPPER_POLARITY if it is the other way")
    else:
        spec["open"], spec["closed"] = 1.0, 0.0
        undecided.append(f"gripper: {t['topic']} never moved in this recording; open/closed are placeholders "
                         "(1 / 0), set them to the gripper's own values")
    spec["normalize"] = "unit"
    guesses.insert(len(guesses), f"gripper state -> {t['topic']} ({why}; "
                   f"{'no header: log clock' if spec['clock'] == 'log' else 'header clock'})")
    others = [x["topic"] for x in states[1:]]
    if others:
        undecided.append(f"gripper: also gripper-like: {', '.join(others)}")
    return spec, arm


def _command_topics(usable: list[dict], gripper: dict | None, guesses: list[str],
                    undecided: list[str]) -> tuple[str | None, str | None, list[dict]]:
    """The recorded teleop command (twist, joy or pose; else an array named like a command),
    a gripper command beside it, if any, and a base's velocity command for `action.also`."""
    from wp_data.sources import messages as m
    commands = [t for t in usable if m.canonical_type(t["type"]) in COMMAND_TYPES]
    # a base's velocity command goes after the arm's command; the arm's leads the action
    bases = [t for t in commands if m.canonical_type(t["type"]) == "geometry_msgs/Twist"
             and BASE_WORDS.search(t["topic"])]
    arms = [t for t in commands if t not in bases]
    arrays = [t for t in usable if m.canonical_type(t["type"]).endswith("MultiArray")
              and COMMAND_WORDS.search(t["topic"]) and not GRIPPER_WORDS.search(t["topic"])]
    if not arms and arrays:    # joint targets (e.g. both arms' joints and fingers) as one array
        arms = arrays[:1]
        guesses.append(f"action -> command {arrays[0]['topic']} ({m.canonical_type(arrays[0]['type'])}"
                       f"{', %d-D' % arrays[0]['width'] if arrays[0].get('width') else ''}, named like a command: "
                       "taken as the commanded joint targets, type array)")
        undecided.append(f"action: {arrays[0]['topic']} is read as a whole array; which entries are which joint "
                         "(and whether they are absolute targets: conventions.action) the recording does not say")
    elif not arms and bases:
        arms, bases = bases[:1], bases[1:]
    if not arms:
        guesses.append("action -> state_delta (no twist/joy/pose command topic is recorded)"
                       + ("; its gripper from the gripper state" if gripper else ""))
        state_topic = gripper["topic"] if gripper else None
        unused = [t["topic"] for t in _gripper_candidates(usable) if t["topic"] != state_topic
                  and m.canonical_type(t["type"]) in SCALAR_TYPES and _gripper_role(t) == "command"]
        if unused:
            undecided.append(f"action: the gripper command {unused[0]} is recorded, but with no arm command the "
                             "action is the state's change, its gripper the gripper state's: the command is "
                             "not used, and GRIPPER_POLARITY / GRIPPER_LAG are not judged")
        return None, None, []
    c = arms[0]
    if c not in arrays:
        guesses.append(f"action -> command {c['topic']} ({m.canonical_type(c['type'])}, the recorded teleop "
                       f"command{'; also ' + ', '.join(t['topic'] for t in arms[1:]) if arms[1:] else ''})")
    also = [{"topic": b["topic"], "type": "twist", "index": PLANAR_TWIST, "name": "base", "clock": _clock(b)}
            for b in bases[:1]]
    for b in bases[:1]:
        guesses.append(f"action also -> {b['topic']} (geometry_msgs/Twist named like a base velocity command: "
                       "its linear.x, linear.y, angular.z as base_vx, base_vy, base_wz after the arm's command)")
    if bases[1:]:
        undecided.append(f"action: also base-like velocity commands: {', '.join(t['topic'] for t in bases[1:])}")
    state_topic = gripper["topic"] if gripper else None
    cands = [t for t in _gripper_candidates(usable) if t["topic"] != state_topic
             and m.canonical_type(t["type"]) in SCALAR_TYPES]
    grippers = [t for t in cands if _gripper_role(t) == "command"] or [t for t in cands if _gripper_role(t) is None]
    if not grippers:
        return c["topic"], None, also
    g = grippers[0]
    guesses.append(f"action gripper command -> {g['topic']} ({m.canonical_type(g['type'])}, "
                   f"{'named like a gripper command' if _gripper_role(g) else 'named like a gripper, not a state'})")
    if gripper and (r := g.get("value_range")) and (own := _command_range(gripper, r)):
        gripper["command_range"] = own
        undecided.append(f"action: the gripper command's values [{r[0]:g}, {r[1]:g}] are not in the gripper state's "
                         f"units ({gripper['open']:g}..{gripper['closed']:g}): taken as its own range, open "
                         f"{own[0]:g}, closed {own[1]:g} (gripper_open / gripper_closed); which end is open is a "
                         "guess, and `validate` says GRIPPER_POLARITY if it is the other way")
    return c["topic"], g["topic"], also


def _command_range(gripper: dict, r: tuple[float, float]) -> tuple[float, float] | None:
    """The gripper command's own (open, closed), or None when it reads in the state's units (its
    values span at least half the state's range, inside it). A command within [-1, 1] is taken
    as closedness (low open: the signed and unit conventions), any other the state's way round."""
    lo, hi = sorted((gripper["open"], gripper["closed"]))
    span = hi - lo
    if lo - 0.05 * span <= r[0] and r[1] <= hi + 0.05 * span and r[1] - r[0] >= 0.5 * span:
        return None
    if r[1] - r[0] <= 1e-9:
        return None                        # never moved: nothing to take a range from
    if -1 - 1e-6 <= r[0] and r[1] <= 1 + 1e-6:
        return round(r[0], 6), round(r[1], 6)
    return (round(r[1], 6), round(r[0], 6)) if gripper["open"] > gripper["closed"] else (round(r[0], 6), round(r[1], 6))


def _action_section(by_topic: dict, action_topic: str | None, gripper_topic: str | None) -> dict:
    from wp_data.sources import messages as m
    if not action_topic:
        return {"from": "state_delta"}
    t = by_topic.get(action_topic)
    if t is None:
        raise UserError(f"--action-topic {action_topic}: not a topic of the recording")
    action = {"from": "command", "topic": action_topic, "type": COMMAND_TYPES.get(m.canonical_type(t["type"]), "array"),
              "clock": "header" if t["header_minus_log_ms"] is not None else "log"}
    if gripper_topic:
        if gripper_topic not in by_topic:
            raise UserError(f"--gripper-topic {gripper_topic}: not a topic of the recording")
        action["gripper_topic"] = gripper_topic
    return action


# which top-level section a guess or an open question is about (by its first word)
SECTION_OF = {"camera": "cameras", "fps": "fps", "state": "state", "gripper": "gripper", "action": "action",
              "task": "task", "episodes": "episodes"}


def starter_yaml(report: dict, profile: dict, guesses: list[str], undecided: list[str]) -> str:
    """The starter profile as YAML, each section headed by the guesses behind it and what is
    left to decide, as comments."""
    import yaml
    notes: dict[str, list[str]] = {}
    for kind, items in (("guessed", guesses), ("undecided", undecided)):
        for g in items:
            section = SECTION_OF.get(re.split(r"\W", g, maxsplit=1)[0], "format")
            notes.setdefault(section, []).append(f"# {kind}: {g}")
    head = [f"# starter recording profile written by wp-data inspect {report['file']}",
            f"# every field, its type, default and an example: {DOCS}",
            "# check the lines marked undecided; then: wp-data validate REC --profile THIS_FILE"]
    body = []
    for key, value in profile.items():
        body += notes.get(key, [])
        body.append(yaml.safe_dump({key: value}, sort_keys=False).rstrip("\n"))
    return "\n".join(head + body) + "\n"


def write_starter_profile(report: dict, path: str | Path, action_topic: str | None = None,
                          gripper_topic: str | None = None, overwrite: bool = False) -> Path:
    """Write `starter_profile(report, ...)` as YAML to `path` (atomically), each section headed
    by what was guessed and what is left to decide; the same lines go to stderr. An existing
    file (perhaps the profile the user edited since) is kept unless `overwrite`."""
    from wp_data.core.outputs import write_text
    lerobot = report.get("kind") == "lerobot"
    if lerobot and (action_topic or gripper_topic):
        raise UserError(f"{report['file']}: --action-topic / --gripper-topic name recording topics; a LeRobot "
                        "dataset's action is its `action` feature")
    if Path(path).exists() and not overwrite:
        raise UserError(f"{path}: exists (a profile you may have edited); choose another file or pass --overwrite")
    guesses: list[str] = []
    undecided: list[str] = []
    if lerobot:   # a dataset's own starter profile and YAML; the rest is the same for both
        from wp_data.ingest import inspect_lerobot
        profile = inspect_lerobot.starter_profile(report, guesses, undecided)
        text = inspect_lerobot.starter_yaml(report, profile, guesses, undecided)
    else:
        profile = starter_profile(report, action_topic, gripper_topic, guesses, undecided)
        text = starter_yaml(report, profile, guesses, undecided)
    for g in guesses:
        print(f"guessed: {g}", file=sys.stderr)
    for u in undecided:
        print(f"undecided: {u}", file=sys.stderr)
    print(f"profile reference: {DOCS}", file=sys.stderr)
    return write_text(path, text)
