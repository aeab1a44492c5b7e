"""What a dataset's numbers mean, kept in its own metadata: a `wp_data` block in meta/info.json.

    "wp_data": {
      "conventions": {"action": "absolute", "gripper_action": "absolute", "image_orientation": "upright"},
      "gripper": {"state":   {"feature": "observation.state", "index": 5, "name": "gripper.pos",
                              "open": 0.0, "closed": 100.0},
                  "command": {"feature": "action", "index": 5, "name": "gripper.pos",
                              "open": 0.0, "closed": 100.0}},
      "from": "wp_data/embodiments/so100_follower.yaml"
    }

gripper_action is signed (-1 open, +1 close), unit (0 open .. 1 close) or absolute (a position
target between the command's own open and closed). lerobot 0.6.1 loads such an info.json
(`DatasetInfo.from_dict` ignores the key, logging one warning line). A dataset without the
block is read by its robot_type's embodiment, else by its feature names; what neither says
is left undecided, with the reason.
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

from wp_data.core import outputs
from wp_data.embodiments import embodiment
from wp_data.lerobot.features import gripper_dims, vector_dim, vector_names

KEY = "wp_data"
STATE, ACTION = "observation.state", "action"
COMMAND_RANGE = {"signed": (-1.0, 1.0), "unit": (0.0, 1.0)}   # (open, closed)


@dataclass
class GripperColumn:
    """One gripper entry of a vector feature; open/closed None when not known."""
    feature: str
    index: int
    name: str | None = None
    open: float | None = None
    closed: float | None = None


@dataclass
class DatasetConventions:
    action: str | None = None               # delta / absolute; None: not known
    gripper_action: str | None = None       # signed / unit / absolute
    image_orientation: str | None = None
    state: GripperColumn | None = None
    command: GripperColumn | None = None
    source: str = ""                         # who says so: the block, an embodiment, the names
    undecided: dict[str, str] = field(default_factory=dict)   # "gripper state", ... -> why

    def block(self) -> dict:
        """The `wp_data` block of meta/info.json (only what is known)."""
        conv = {k: v for k, v in (("action", self.action), ("gripper_action", self.gripper_action),
                                  ("image_orientation", self.image_orientation)) if v is not None}
        grip = {k: asdict(c) for k, c in (("state", self.state), ("command", self.command)) if c is not None}
        return {"conventions": conv, "gripper": grip, "from": self.source}


def from_block(block: dict, where: str = "meta/info.json") -> DatasetConventions:
    conv, grip = block.get("conventions") or {}, block.get("gripper") or {}
    out = DatasetConventions(conv.get("action"), conv.get("gripper_action"), conv.get("image_orientation"),
                             source=f"{where} ({block.get('from') or 'wp_data'})")
    for role in ("state", "command"):
        if isinstance(grip.get(role), dict):
            setattr(out, role, _gripper_column(grip[role], f"{where} {KEY}.gripper.{role}"))
        else:
            out.undecided[f"gripper {role}"] = f"{where} declares no gripper {role} column"
    return out


def _gripper_column(d: dict, where: str) -> GripperColumn:
    """A block's gripper entry, checked: metadata is input, and a hand-edited one must fail in a line."""
    from wp_data.core.errors import UserError
    try:
        col = GripperColumn(**d)
    except TypeError as e:
        raise UserError(f"{where}: {e}".replace("GripperColumn.__init__()", "entry")) from None
    numbers = [col.open, col.closed]
    if not isinstance(col.feature, str) or not isinstance(col.index, int) or not all(
            v is None or isinstance(v, (int, float)) and math.isfinite(v) for v in numbers):
        raise UserError(f"{where}: feature must be a string, index an integer, open/closed finite numbers")
    return col


def read(info: dict) -> DatasetConventions | None:
    """The conventions the dataset declares (its `wp_data` block), None without one."""
    block = info.get(KEY)
    return from_block(block) if isinstance(block, dict) else None


def _column(features: dict, key: str, wanted: list[str] | None, undecided: dict, role: str) -> GripperColumn | None:
    """The first entry of `key` named one of `wanted` (else named like a gripper)."""
    if key not in features:
        undecided[f"gripper {role}"] = f"the dataset has no {key}"
        return None
    names = vector_names(features, key)
    if names is None:
        undecided[f"gripper {role}"] = f"{key} names none of its dims, so no dim says gripper"
        return None
    # a known robot's own names only: its open/closed would be wrong on another column
    dims = [i for i, n in enumerate(names) if n in wanted] if wanted else gripper_dims(features, key)
    if not dims:
        undecided[f"gripper {role}"] = (
            f"no {key} entry is named {' or '.join(wanted)} (the embodiment's gripper): has {', '.join(names)}"
            if wanted else f"no {key} entry is named like a gripper ({', '.join(names)}): "
            "the rig has none, or its name does not say so")
        return None
    if len(dims) > 1:   # bimanual: the gripper checks follow one gripper
        undecided[f"gripper {role} others"] = (f"{key} has {len(dims)} grippers "
                                               f"({', '.join(names[i] for i in dims)}); the first is judged")
    return GripperColumn(key, dims[0], names[dims[0]])


def resolve(info: dict) -> DatasetConventions:
    """What the dataset's numbers mean: its `wp_data` block, else its robot_type's embodiment,
    else its feature names (a name containing "gripper"); the rest is `undecided`."""
    if (declared := read(info)) is not None:
        return declared
    features, robot = info.get("features") or {}, info.get("robot_type")
    e = embodiment(robot)
    out = DatasetConventions(source=e.source if e else "feature names")
    if e is not None:
        out.action, out.gripper_action = e.conventions.action, e.conventions.gripper_action
        out.image_orientation = e.conventions.image_orientation
    else:
        out.undecided["conventions"] = (f"robot_type {robot!r} is not in wp_data/embodiments and meta/info.json "
                                        "declares no conventions" if robot else
                                        "meta/info.json names no robot_type and declares no conventions")
    g = e.gripper if e else None
    if e is not None and g is None:
        out.undecided["gripper state"] = out.undecided["gripper command"] = f"{e.source}: the robot has no gripper"
        return out
    out.state = _column(features, STATE, g.names if g else None, out.undecided, "state")
    out.command = _column(features, ACTION, (g.command_names or g.names) if g else None, out.undecided, "command")
    if g is not None:
        for col in (out.state, out.command):
            if col is not None:
                col.open, col.closed = g.open, g.closed
        if out.command is not None and out.gripper_action in COMMAND_RANGE:
            out.command.open, out.command.closed = COMMAND_RANGE[out.gripper_action]
    return out


PLACEHOLDER = re.compile(r"^(state|action)_\d+$")


def names_dims(info: dict, key: str) -> bool:
    """True when `key` names its dims (not None, not our writer's placeholders `state_0` ...)."""
    names = vector_names(info.get("features") or {}, key)
    return bool(names) and not all(PLACEHOLDER.match(n) for n in names)


def _rebase(col: GripperColumn | None, features: dict) -> GripperColumn | None:
    """`col` found by its name in `features` (a remapped feature moves it), None when gone."""
    if col is None or col.feature not in features:
        return None
    names = vector_names(features, col.feature)
    if names is not None and col.name in names:
        return GripperColumn(col.feature, names.index(col.name), col.name, col.open, col.closed)
    return col if names is None and col.index < vector_dim(features, col.feature) else None


def for_written(info: dict, given: dict | None = None, source: dict | None = None) -> DatasetConventions | None:
    """What a dataset just written (`info`: its meta/info.json) declares: `given` (a profile's
    block, partial) over the source dataset's block, over what its robot_type and names say;
    None when nothing is known."""
    if not given and not isinstance(source, dict) and embodiment(info.get("robot_type")) is None:
        return None     # guesses from names are not a declaration: validate makes them again
    out = from_block(source, "the source's meta/info.json") if isinstance(source, dict) else resolve(info)
    for k, v in ((given or {}).get("conventions") or {}).items():
        setattr(out, k, v)
    if given and "gripper" in given:
        out.state, out.command = (GripperColumn(**given["gripper"][r]) if r in given["gripper"] else None
                                  for r in ("state", "command"))
    if given and given.get("from"):
        out.source = given["from"]
    features = info.get("features") or {}
    out.state, out.command = _rebase(out.state, features), _rebase(out.command, features)
    known = out.block()
    return out if known["conventions"] or known["gripper"] else None


def write(root: str | Path, conventions: DatasetConventions) -> None:
    """Put the `wp_data` block into root/meta/info.json (written as lerobot writes it)."""
    path = Path(root) / "meta" / "info.json"
    info = json.loads(path.read_text())
    info[KEY] = conventions.block()
    outputs.write_text(path, json.dumps(info, indent=4, ensure_ascii=False))
