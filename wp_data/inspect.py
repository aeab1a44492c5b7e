"""`wp-data inspect SRC`: what a recording holds, the first thing to run on a new rig.

Prints every topic with its type, encoding, message count, rate, time span and
header-minus-log offset (from the first messages of each topic), the findings of the
read (counts that disagree with metadata.yaml or the MCAP statistics, missing split files,
a truncated file: `wp_data.sources.integrity`), and can write a starter
recording profile: image topics as cameras, JointState topics as state (a topic named
like a gripper as the gripper), actions from state deltas unless a command topic is
chosen, the task from a String topic, a marker split when an episode-event topic says
start/stop.
"""
from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from wp_data.errors import UserError
from wp_data.model import SourceError

# The readers (cv2, mcap, rosbags) load inside the functions, so `wp-data --help` stays fast.

HEADER_SAMPLE = 200      # messages per topic decoded for header offsets and first values
GRIPPER_WORDS = re.compile(r"gripper|finger|hand", re.I)
WRIST_WORDS = re.compile(r"wrist|hand|eye_in_hand", re.I)
COMMAND_TYPES = {"geometry_msgs/TwistStamped": "twist", "geometry_msgs/Twist": "twist", "sensor_msgs/Joy": "joy",
                 "geometry_msgs/PoseStamped": "pose"}
EVENT_WORDS = re.compile(r"episode|event|marker", re.I)
GENERIC_PARTS = {"image_raw", "compressed", "image", "image_rect", "image_color", "color", "rgb", "raw", "camera"}


def inspect_recording(path: str | Path, header_sample: int = HEADER_SAMPLE, progress: bool = True) -> dict:
    """Topics with counts, log-time spans, rates and header-minus-log offsets (ms)."""
    from tqdm import tqdm

    from wp_data.sources import messages as m
    from wp_data.sources.integrity import count_problems
    from wp_data.sources.recording import open_recording
    path = Path(path)
    with open_recording(path) as rec:
        infos = {t.topic: t for t in rec.topics()}
        samples: dict[str, list[Any]] = {t: [] for t in infos}
        offsets: dict[str, list[float]] = {t: [] for t in infos}
        times: dict[str, list[int]] = {t: [] for t in infos}
        notes: dict[str, str] = {}
        # delay: a recording read in under a second shows no bar at all
        bar = tqdm(desc="inspect", unit="msg", disable=not progress, file=sys.stderr, mininterval=0.5, delay=1.0)
        n = 0
        for topic, msgtype, log_ns, data, decode in rec.messages(check_types=False):
            t = infos[topic]
            times[topic].append(log_ns)
            t.count += 1
            t.first_ns = log_ns if t.first_ns is None else min(t.first_ns, log_ns)
            t.last_ns = log_ns if t.last_ns is None else max(t.last_ns, log_ns)
            if not t.unsupported and len(samples[topic]) < header_sample and topic not in notes:
                try:
                    msg = decode(data)
                except Exception as e:  # a payload that does not decode is a finding, not a crash
                    notes[topic] = f"cannot decode: {e}"
                    continue
                samples[topic].append(msg)
                if m.has_header(msg):
                    offsets[topic].append((m.header_stamp_ns(msg) - log_ns) / 1e6)
            n += 1
            if n % 2000 == 0:
                bar.update(2000)
        bar.update(n % 2000)
        bar.close()
        # what the indexes declare against what was read, plus missing files and a cut
        problems = list(rec.problems) + count_problems(rec.declared_counts(), {k: t.count for k, t in infos.items()})
    report = _report(path, infos, samples, offsets, notes, times)
    report["findings"] = [p.to_dict() for p in problems]
    return report


def _report(path: Path, infos: dict, samples, offsets, notes, times) -> dict:
    from wp_data.sources import messages as m
    topics = []
    for name, t in infos.items():
        dt = np.diff(np.sort(np.asarray(times[name], np.int64)))
        dt = dt[dt > 0]
        entry = {
            "topic": name, "type": t.msgtype, "message_encoding": t.message_encoding,
            "schema_encoding": t.schema_encoding, "kind": m.kind_of(t.msgtype), "count": t.count,
            "first_ns": t.first_ns, "last_ns": t.last_ns,
            # the median interval: robust to dropped messages and to pauses between episodes
            "rate_hz": float(1e9 / np.median(dt)) if len(dt) else None,
            "max_gap_ms": float(dt.max() / 1e6) if len(dt) else None,
            "header_minus_log_ms": None, "note": t.unsupported or notes.get(name),
        }
        if offs := offsets[name]:
            d = np.asarray(offs)
            entry["header_minus_log_ms"] = {"median": float(np.median(d)), "p95": float(np.percentile(d, 95)),
                                            "max": float(d.max()), "min": float(d.min())}
        entry.update(_first_values(t, samples[name]))
        topics.append(entry)
    firsts = [t.first_ns for t in infos.values() if t.first_ns is not None]
    lasts = [t.last_ns for t in infos.values() if t.last_ns is not None]
    return {"file": str(path), "topics": topics, "messages": sum(t.count for t in infos.values()),
            "start_ns": min(firsts) if firsts else None, "end_ns": max(lasts) if lasts else None,
            "duration_s": (max(lasts) - min(firsts)) / 1e9 if firsts else 0.0}


def _first_values(t, msgs: list[Any]) -> dict:
    """What a starter profile needs from the first messages: image size, joint names, texts."""
    from wp_data.sources import messages as m
    if not msgs:
        return {}
    kind, ctype = m.kind_of(t.msgtype), m.canonical_type(t.msgtype)
    try:
        if kind == "image":
            img = m.decode_image(m.image_payload(msgs[0], t.msgtype, t.topic))
            return {"image": {"height": img.shape[0], "width": img.shape[1],
                              "encoding": m.image_payload(msgs[0], t.msgtype, t.topic).encoding}}
        if ctype == "sensor_msgs/JointState":
            pos = np.array([m.vector_from(x, t.msgtype, "position")[:1] for x in msgs if len(x.position)])
            return {"joint_names": list(msgs[0].name),
                    "first_range": [float(pos.min()), float(pos.max())] if len(pos) else None}
        if kind == "text":
            return {"texts": sorted({m.text_from(x) for x in msgs})[:10]}
    except (SourceError, ValueError, AttributeError, KeyError) as e:
        return {"note": str(e)}
    return {}


def _camera_name(topic: str, taken: set[str], guesses: list[str]) -> str:
    """The role name the recipes and the simulator use: `wrist` for a topic that says wrist or
    hand, `agentview` for the first other camera; further cameras are named after their topic."""
    parts = [p for p in topic.strip("/").split("/") if p and p.lower() not in GENERIC_PARTS]
    name = re.sub(r"\W", "_", parts[0] if parts else "camera")
    if WRIST_WORDS.search(topic) and "wrist" not in taken:
        name = "wrist"
        guesses.append(f"camera {topic} -> wrist (the topic names a wrist/hand camera)")
    elif "agentview" not in taken and not WRIST_WORDS.search(topic):
        name = "agentview"
        guesses.append(f"camera {topic} -> agentview (the first camera not on the wrist; the recipes "
                       "want agentview + wrist)")
    else:
        guesses.append(f"camera {topic} -> {name} (after its topic; not a role the recipes use)")
    base, k = name, 1
    while name in taken:
        k += 1
        name = f"{base}{k}"
    taken.add(name)
    return name


def starter_profile(report: dict, action_topic: str | None = None, gripper_topic: str | None = None,
                    guesses: list[str] | None = None) -> dict:
    """A profile dict a user edits: see the module docstring for what goes where. What was
    guessed, and why, is appended to `guesses`."""
    from wp_data.sources import messages as m
    guesses = [] if guesses is None else guesses
    by_topic = {t["topic"]: t for t in report["topics"]}
    clock = lambda t: "header" if t["header_minus_log_ms"] is not None else "log"  # noqa: E731
    usable = [t for t in report["topics"] if not t["note"] and t["count"]]
    taken: set[str] = set()
    # the wrist camera first, so "agentview" goes to the first camera that is not on the wrist
    images = sorted((t for t in usable if t["kind"] == "image"), key=lambda t: not WRIST_WORDS.search(t["topic"]))
    named = {t["topic"]: _camera_name(t["topic"], taken, guesses) for t in images}
    cameras = [{"name": named[t["topic"]], "topic": t["topic"], "clock": clock(t)}
               for t in usable if t["kind"] == "image"]
    joints = [t for t in usable if m.canonical_type(t["type"]) == "sensor_msgs/JointState"]
    grippers = [t for t in joints if GRIPPER_WORDS.search(t["topic"])]
    profile: dict[str, Any] = {"format": "auto"}
    if cameras:
        rate = by_topic[cameras[0]["topic"]]["rate_hz"]
        profile["fps"] = max(1, round(rate)) if rate else 20
    state = [{"topic": t["topic"], "field": "position", "names": t.get("joint_names") or None, "clock": clock(t)}
             for t in joints if t not in grippers]
    texts = [t for t in usable if t["kind"] == "text"]
    events = [t for t in texts if EVENT_WORDS.search(t["topic"]) and {"start", "stop"} <= set(t.get("texts", []))]
    if events:
        profile["episodes"] = {"split": "marker", "topic": events[0]["topic"]}
    tasks = [t for t in texts if t not in events]
    if tasks:
        profile["task"] = {"topic": tasks[0]["topic"]}
    profile["cameras"] = cameras
    profile["state"] = state
    if grippers:
        g = grippers[0]
        profile["gripper"] = {"topic": g["topic"], "field": "position", "index": 0, "open": 0.04,
                              "closed": 0.0, "normalize": "unit", "clock": clock(g)}
    if not action_topic:
        action_topic, gripper_topic = _command_topics(usable, guesses)
    profile["action"] = _action_section(by_topic, action_topic, gripper_topic)
    # no policy: the default (hold for observations, nearest for commands) is causal
    profile["align"] = {"reference": cameras[0]["name"] if cameras else None, "tolerance_ms": 50.0}
    from wp_data.profile import Profile
    Profile.model_validate(profile)   # what we write must load
    return profile


def _command_topics(usable: list[dict], guesses: list[str]) -> tuple[str | None, str | None]:
    """The recorded teleop command (twist, joy or pose) and a gripper command beside it, if any."""
    from wp_data.sources import messages as m
    commands = [t for t in usable if m.canonical_type(t["type"]) in COMMAND_TYPES]
    if not commands:
        guesses.append("action -> state_delta (no twist/joy/pose command topic is recorded)")
        return None, None
    c = commands[0]
    guesses.append(f"action -> command {c['topic']} ({m.canonical_type(c['type'])}, the recorded teleop command"
                   f"{'; also ' + ', '.join(t['topic'] for t in commands[1:]) if commands[1:] else ''})")
    grippers = [t for t in usable if GRIPPER_WORDS.search(t["topic"]) and m.kind_of(t["type"]) != "image"
                and m.canonical_type(t["type"]) not in ("sensor_msgs/JointState", *COMMAND_TYPES)
                and t["kind"] != "text"]
    if grippers:
        guesses.append(f"gripper command -> {grippers[0]['topic']} (named like a gripper, not a joint state)")
    return c["topic"], grippers[0]["topic"] if grippers else None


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


def _fmt_time(ns: int | None) -> str:
    return "-" if ns is None else f"{ns / 1e9:.3f}"


def print_report(report: dict, out=None) -> None:
    out = out or sys.stdout
    print(f"{report['file']}: {len(report['topics'])} topics, {report['messages']} messages, "
          f"{report['duration_s']:.3f} s ({_fmt_time(report['start_ns'])} .. {_fmt_time(report['end_ns'])})",
          file=out)
    rows = [("topic", "type", "count", "rate Hz", "first s", "last s", "hdr-log ms (median/p95)")]
    for t in report["topics"]:
        d = t["header_minus_log_ms"]
        rows.append((t["topic"], t["type"] or f"(no schema, {t['message_encoding']})", str(t["count"]),
                     f"{t['rate_hz']:.2f}" if t["rate_hz"] else "-", _fmt_time(t["first_ns"]),
                     _fmt_time(t["last_ns"]), f"{d['median']:+.2f} / {d['p95']:+.2f}" if d else "-"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip(), file=out)
    for t in report["topics"]:
        if t["note"]:
            print(f"note: {t['topic']}: {t['note']}", file=out)
    for f in report.get("findings", []):
        print(f"finding: {f['check']}: {f['topic'] or report['file']}: {f['message']}", file=out)


def write_starter_profile(report: dict, path: str | Path, action_topic: str | None = None,
                          gripper_topic: str | None = None, overwrite: bool = False) -> Path:
    """Write `starter_profile(report, ...)` as YAML to `path` (atomically), headed by what to check.
    An existing file (perhaps the profile the user edited since) is kept unless `overwrite`."""
    import yaml
    from wp_data.outputs import write_text
    if Path(path).exists() and not overwrite:
        raise UserError(f"{path}: exists (a profile you may have edited); choose another file or pass --overwrite")
    guesses: list[str] = []
    profile = starter_profile(report, action_topic, gripper_topic, guesses)
    for g in guesses:
        print(f"guessed: {g}", file=sys.stderr)
    return write_text(path, f"# starter recording profile written by wp-data inspect {report['file']}\n"
                            f"# check gripper open/closed, joint names, clocks and the action section\n"
                            + "".join(f"# guessed: {g}\n" for g in guesses)
                            + yaml.safe_dump(profile, sort_keys=False))
