"""Robots as data: one YAML beside this module per LeRobot `robot_type`.

Each file says what a robot's numbers mean: the joint names and units, which feature names
are the gripper, its open and closed values, and the dataset conventions (actions absolute
joint targets or deltas, the gripper command's convention). `inspect` proposes a starter
profile from it and `validate` reads a dataset of a known `robot_type` by it; an unknown
`robot_type` gets nothing assumed. Add a robot by adding a file.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from wp_data.core.yaml_files import read_mapping, validated

HERE = Path(__file__).parent


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Gripper(_Model):
    names: list[str] = Field(description="Feature entry names that are the gripper (one per arm), state and action")
    command_names: list[str] | None = Field(None, description="The action's gripper names, where they differ")
    units: str
    open: float
    closed: float


class Conventions(_Model):
    action: Literal["delta", "absolute"]
    # absolute: a position target in the state's open..closed (not signed -1/+1, not unit 0..1)
    gripper_action: Literal["signed", "unit", "absolute"]
    image_orientation: Literal["upright", "rotated_180"] = "upright"


class Embodiment(_Model):
    robot_type: str
    description: str
    arms: int = 1
    joints: list[str]
    joint_units: str
    gripper: Gripper | None
    conventions: Conventions

    @property
    def source(self) -> str:
        return f"wp_data/embodiments/{self.robot_type}.yaml"


@lru_cache(maxsize=1)
def table() -> dict[str, Embodiment]:
    """Every known robot_type -> its embodiment."""
    out = {}
    for path in sorted(HERE.glob("*.yaml")):
        e = validated(Embodiment, read_mapping(path, "embodiment"), path, "embodiment")
        out[e.robot_type] = e
    return out


def embodiment(robot_type: str | None) -> Embodiment | None:
    """The embodiment of `robot_type`, None when it is not in the table."""
    return table().get(robot_type or "")
