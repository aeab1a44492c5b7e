"""`wp-data inspect DATASET_DIR` on a LeRobot dataset (v2.x or v3.0): what it holds, and a
starter profile.

The report lists every feature (dtype, shape, per-dim names), fps, episodes, frames, tasks,
robot_type and cameras, and what the dataset's numbers mean (`wp_data.lerobot.conventions`:
its `wp_data` block, else its robot_type's embodiment, else its feature names). The starter
profile keeps format and robot_type, takes the conventions and the gripper from the
embodiment table (`wp_data/embodiments`) when the robot_type is known, else the gripper from
a feature name containing "gripper" (open/closed from meta/stats.json's range) and leaves the
rest undecided. Each guess, and what is undecided, is a comment above its section. The
dataset is read through `wp_data.lerobot.reader`, as every stage reads it.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from wp_data.embodiments import embodiment
from wp_data.core.errors import UserError
from wp_data.lerobot import conventions
from wp_data.lerobot.reader import DEFAULT_KEYS, DatasetReader, is_dataset

DOCS = "docs/profile.md"


def is_dataset_folder(path: str | Path) -> bool:
    """True for a LeRobot dataset folder. A folder that is neither that nor a ROS 2 bag is
    refused here, as a folder (the recording readers would call it a file)."""
    from wp_data.sources.rosbag_reader import is_rosbag2
    path = Path(path)
    if not path.is_dir():
        return False
    if is_dataset(path):
        return True
    if not is_rosbag2(path):
        raise UserError(f"folder {path}: not a LeRobot dataset (no meta/info.json) nor a ROS 2 bag folder "
                        "(no metadata.yaml or bag files); inspect takes a dataset folder, an .mcap file, "
                        "a ROS 1 .bag or a ROS 2 bag folder")
    return False


def inspect_dataset(path: str | Path) -> dict:
    """The dataset's features, fps, episodes, robot_type, cameras and conventions (JSON-able)."""
    path = Path(path)
    with DatasetReader(path) as reader:
        info, stats = reader.info, reader.stats or {}
        features = [{"key": k, "dtype": f.get("dtype"), "shape": list(f.get("shape") or []),
                     "names": f.get("names")} for k, f in reader.features.items() if k not in DEFAULT_KEYS]
        ranges = {k: {"min": stats[k]["min"], "max": stats[k]["max"]} for k in (conventions.STATE, conventions.ACTION)
                  if isinstance(stats.get(k), dict) and {"min", "max"} <= set(stats[k])}
        conv = conventions.resolve(info)
        e = embodiment(info.get("robot_type"))
        return {"kind": "lerobot", "file": str(path), "version": reader.version, "fps": reader.fps,
                "robot_type": info.get("robot_type"), "episodes": len(reader.episodes),
                "frames": reader.total_frames, "tasks": sorted(set(reader.tasks.values())),
                "features": features, "cameras": reader.video_keys + reader.image_keys,
                "embodiment": e.source if e else None, "declared": conventions.read(info) is not None,
                "conventions": conv.block(), "undecided": conv.undecided, "ranges": ranges, "findings": []}


def print_report(report: dict, out=None) -> None:
    out = out or sys.stdout
    print(f"{report['file']}: LeRobot {report['version']} dataset, {report['episodes']} episodes, "
          f"{report['frames']} frames at {report['fps']:g} fps, robot_type {report['robot_type'] or '-'}", file=out)
    rows = [("feature", "dtype", "shape", "names")]
    for f in report["features"]:
        names = f["names"]
        names = ", ".join(map(str, names)) if isinstance(names, list) else str(names or "-")
        rows.append((f["key"], str(f["dtype"]), "x".join(map(str, f["shape"])), names))
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r[:3], widths)) + "  " + r[3], file=out)
    print(f"cameras: {', '.join(report['cameras']) or '-'}", file=out)
    print(f"tasks: {len(report['tasks'])} ({'; '.join(report['tasks'][:3])}{' ...' if len(report['tasks']) > 3 else ''})",
          file=out)
    c = report["conventions"]
    print(f"conventions ({c['from'] if report['declared'] or report['embodiment'] else 'feature names'}): "
          + (", ".join(f"{k} {v}" for k, v in c["conventions"].items()) or "none known"), file=out)
    for role, col in c["gripper"].items():
        span = f", {col['open']:g} open .. {col['closed']:g} closed" if col.get("open") is not None else ""
        print(f"gripper {role}: {col['feature']}[{col['index']}] {col['name']}{span}", file=out)
    for what, why in report["undecided"].items():
        print(f"undecided: {what}: {why}", file=out)


def _range_guess(report: dict, col: dict, guesses: list[str], undecided: list[str]) -> tuple[float, float] | None:
    """open/closed of an unknown robot's gripper: the widest and narrowest values in meta/stats.json."""
    r = report["ranges"].get(col["feature"])
    if r is None:
        undecided.append(f"gripper: meta/stats.json has no range of {col['feature']}; set open / closed")
        return None
    lo, hi = float(r["min"][col["index"]]), float(r["max"][col["index"]])
    guesses.append(f"gripper open {hi:g}, closed {lo:g} (the largest and smallest {col['name']} in meta/stats.json)")
    undecided.append("gripper: which end is open is not known (taken: the larger value); `validate` says "
                     "GRIPPER_POLARITY if it is the other way")
    return hi, lo


def _same_units(report: dict, state: dict, command: dict) -> bool:
    """The command column spans at least half the state's gripper range, inside it (meta/stats.json)."""
    rs, rc = report["ranges"].get(state["feature"]), report["ranges"].get(command["feature"])
    if rs is None or rc is None:
        return False
    slo, shi = float(rs["min"][state["index"]]), float(rs["max"][state["index"]])
    clo, chi = float(rc["min"][command["index"]]), float(rc["max"][command["index"]])
    span = shi - slo
    return span > 0 and slo - 0.05 * span <= clo and chi <= shi + 0.05 * span and chi - clo >= 0.5 * span


def _command_guess(report: dict, col: dict, guesses: list[str], undecided: list[str]) -> str | None:
    """signed / unit from the command column's range in meta/stats.json, else None."""
    r = report["ranges"].get(col["feature"])
    if r is None:
        return None
    lo, hi = float(r["min"][col["index"]]), float(r["max"][col["index"]])
    guess = "signed" if -1.05 <= lo < -0.5 and hi <= 1.05 else "unit" if -0.05 <= lo and hi <= 1.05 else None
    if guess:
        guesses.append(f"conventions gripper_action -> {guess} ({col['name']} spans [{lo:g}, {hi:g}])")
    else:
        undecided.append(f"conventions: gripper_action: {col['name']} spans [{lo:g}, {hi:g}], neither signed nor "
                         "unit: the command checks are not judged")
    return guess


def starter_profile(report: dict, guesses: list[str] | None = None, undecided: list[str] | None = None) -> dict:
    """A LeRobot profile a user edits (see the module docstring); guesses and what is left to
    decide go to `guesses` / `undecided`, each starting with the section it is about."""
    from wp_data.core.profile import Profile
    from wp_data.validate.findings import CHECKS
    from wp_data.validate.gripper import NEEDS
    guesses = [] if guesses is None else guesses
    undecided = [] if undecided is None else undecided
    robot, e = report["robot_type"], embodiment(report["robot_type"])
    block = report["conventions"]
    profile: dict[str, Any] = {"format": "lerobot"}
    if robot:
        profile["robot_type"] = robot
        guesses.append(f"robot_type -> {robot} (meta/info.json)"
                       + (f"; the embodiment table knows it: {e.source}" if e else ""))
    else:
        undecided.append("robot_type: meta/info.json names none")
    conv = dict(block["conventions"])
    said = f"meta/info.json's wp_data block" if report["declared"] else e.source if e else None
    if said:
        guesses.append(f"conventions -> {', '.join(f'{k} {v}' for k, v in conv.items())} (from {said})")
    else:
        undecided.append(f"conventions: {report['undecided'].get('conventions', 'not known')}; set action "
                         "(delta or absolute) and gripper_action (signed or unit)")
    grip = block["gripper"]
    state, command = grip.get("state"), grip.get("command")
    for role, col in (("state", state), ("command", command)):
        if col is not None:
            guesses.append(f"gripper {role} -> {col['feature']}[{col['index']}] {col['name']} "
                           + (f"(the embodiment's gripper, {col['open']:g} open .. {col['closed']:g} closed)"
                              if said and col.get("open") is not None else "(its name says gripper)"))
        else:
            undecided.append(f"gripper {role}: {report['undecided'].get(f'gripper {role}', 'not found')}")
    for what, why in report["undecided"].items():
        if what.endswith("others"):
            undecided.append(f"gripper: {why}")
    if state is not None and state.get("open") is None:
        span = _range_guess(report, state, guesses, undecided)
        state = dict(state, open=span[0], closed=span[1]) if span else None
    roles = {"state"} if state is not None else set()
    if command is not None and state is not None and not said and "gripper_action" not in conv \
            and _same_units(report, state, command):
        # a leader arm's gripper target beside the follower's reading: one scale for both, or a
        # 0..1 state would be read open-high while its 0..1 command is read close-high
        conv["gripper_action"] = "absolute"
        command = dict(command, open=state["open"], closed=state["closed"])
        guesses.append(f"gripper command -> {command['name']} is a position target in the state's units (its "
                       f"range lies within {state['name']}'s): read with the state's open / closed")
    elif command is not None and not said and "gripper_action" not in conv:
        if guess := _command_guess(report, command, guesses, undecided):
            conv["gripper_action"] = guess
    # a command in its own range (a 0..100 target): the checks take it as command_open / _closed
    ranged = "command_open" in CHECKS["GRIPPER_POLARITY"].defaults
    absolute = command is not None and conv.get("gripper_action") == "absolute"
    if command is not None and (conv.get("gripper_action") in ("signed", "unit") or absolute and ranged):
        roles.add("command")
    elif absolute:
        undecided.append(f"conventions: gripper_action: {command['name']} is a position target in "
                         f"{command['open']:g}..{command['closed']:g}, neither signed nor unit (kept out of the "
                         "profile, which takes those two); the checks that read the command are not judged")
    if absolute and "command" in roles:
        guesses.append(f"conventions: gripper_action absolute is left out (the profile takes signed or unit): "
                       f"validate reads {command['name']} in its own {command['open']:g}..{command['closed']:g} "
                       "(command_open / command_closed below)")
    # only what the profile takes: gripper_action signed / unit
    profile["conventions"] = {k: v for k, v in conv.items() if k != "gripper_action" or v in ("signed", "unit")}
    checks = {}
    for check in (c for c, spec in CHECKS.items() if "open" in spec.defaults):
        if NEEDS.get(check, set()) <= roles:
            o = {"state_dim": state["index"], "open": state["open"], "closed": state["closed"]} if state else {}
            if "command" in roles:
                o["action_dim"] = command["index"]
                if absolute:
                    o.update(command_open=command["open"], command_closed=command["closed"])
            checks[check] = o
    if checks:
        profile["validate"] = checks
    skipped = sorted(c for c, spec in CHECKS.items() if "open" in spec.defaults and c not in checks)
    if skipped:
        undecided.append(f"validate: not judged without a gripper {' and '.join(sorted({'state', 'command'} - roles))}: "
                         f"{', '.join(skipped)}")
    Profile.model_validate(profile)   # what we write must load
    return profile


SECTIONS = {"robot_type": "robot_type", "conventions": "conventions", "gripper": "validate", "validate": "validate"}


def starter_yaml(report: dict, profile: dict, guesses: list[str], undecided: list[str]) -> str:
    """The starter profile as YAML, each section headed by its guesses and open questions."""
    import yaml
    notes: dict[str, list[str]] = {}
    for kind, items in (("guessed", guesses), ("undecided", undecided)):
        for g in items:
            notes.setdefault(SECTIONS.get(g.split()[0].rstrip(":"), "format"), []).append(f"# {kind}: {g}")
    lines = [f"# starter LeRobot profile written by wp-data inspect {report['file']}",
             f"# every field, its type, default and an example: {DOCS}",
             "# check the lines marked undecided; then: wp-data validate DATASET --profile THIS_FILE"]
    for key in dict.fromkeys([*profile, *notes]):
        lines += notes.get(key, [])
        if key in profile:
            # leaf mappings on one line each (the gripper checks' settings), the top level as blocks
            flow = None if isinstance(profile[key], dict) else False
            lines.append(yaml.safe_dump({key: profile[key]}, sort_keys=False, width=120,
                                        default_flow_style=flow).rstrip("\n"))
    return "\n".join(lines) + "\n"
