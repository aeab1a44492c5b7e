"""Robots as data: one YAML beside this module per robot (a LeRobot `robot_type`, or a
simulated robot such as `libero_panda`, named by its file).

Each file says what a robot's numbers mean: the joint names and units, which feature names
are the gripper, its open and closed values, and the dataset conventions (actions absolute
joint targets or deltas, the gripper command's convention). `inspect` proposes a starter
profile from it and `validate` reads a dataset of a known `robot_type` by it; an unknown
`robot_type` gets nothing assumed. A simulated robot adds a `sim` section: what the
simulator builds, renders and sends (its state and action names, cameras, image flip,
control rate, wait action, the WAM's and openpi's keys). Nothing outside this folder names
a robot (tests/test_structure.py). Add a robot by adding a file.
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


class WamProprio(_Model):
    """A state -> Cosmos proprio map: which state slices are the gripper, the eef position and
    the eef axis-angle (Cosmos takes gripper, position, quaternion xyzw)."""
    name: str = Field(description="What a cache recipe's `wam.proprio` calls this map")
    gripper: tuple[int, int]
    eef_pos: tuple[int, int]
    eef_axis_angle: tuple[int, int]


class Simulated(_Model):
    """How the simulator builds, renders and drives the robot (the robosuite family)."""
    robosuite_robot: str = Field(description="robosuite's robot class")
    controller: str = Field(description="robosuite's controller, e.g. OSC_POSE (delta end-effector)")
    control_hz: int = Field(gt=0, description="Control (= camera) rate the tasks' horizons are tuned at")
    state_names: list[str]
    action_names: list[str]
    cameras: dict[str, str] = Field(description="Camera name -> the MuJoCo camera it renders")
    scene_camera: str = Field(description="The camera that sees the scene: camera perturbations move it, "
                              "sensor noise falls on it")
    aliases: dict[str, str] = Field({}, description="Further names of a rendered camera (a dataset's layout)")
    image_flip: Literal["rows", "rotate_180"] = Field(description="MuJoCo's OpenGL frame -> upright")
    wait_action: list[float] = Field(description="No motion, gripper open")
    arm_joints: list[str] = Field(description="MuJoCo joint names, base to hand")
    finger_joints: list[str]
    base_frame: str
    hand_frame: str
    wam_views: dict[str, str] = Field(description="WAM view -> camera, in the WAM's view order")
    wam_proprio: WamProprio | None = None
    openpi_keys: dict[str, str] = Field({}, description="Camera name -> openpi request key")
    hdf5_cameras: dict[str, str] = Field({}, description="LIBERO HDF5 obs key -> camera name")

    def layout_name(self, camera: str) -> str:
        """The camera's name in the dataset layout its aliases give (itself when it has none)."""
        return next((name for name, cam in self.aliases.items() if cam == camera), camera)

    def model_post_init(self, _) -> None:
        unknown = sorted({self.scene_camera, *self.aliases.values(), *self.wam_views.values(),
                          *self.hdf5_cameras.values()} - set(self.cameras))
        if unknown:
            raise ValueError(f"names cameras it does not declare: {unknown} (cameras: {sorted(self.cameras)})")
        if len(self.wait_action) != len(self.action_names):
            raise ValueError(f"wait_action has {len(self.wait_action)} values for {len(self.action_names)} actions")


class Embodiment(_Model):
    robot_type: str
    description: str
    arms: int = 1
    joints: list[str]
    joint_units: str
    gripper: Gripper | None
    conventions: Conventions
    sim: Simulated | None = None
    name: str = ""     # the file's stem, set on loading

    @property
    def source(self) -> str:
        return f"wp_data/embodiments/{self.name or self.robot_type}.yaml"


@lru_cache(maxsize=1)
def table() -> dict[str, Embodiment]:
    """Every known robot (file stem) -> its embodiment."""
    out = {}
    for path in sorted(HERE.glob("*.yaml")):
        e = validated(Embodiment, {**read_mapping(path, "embodiment"), "name": path.stem}, path, "embodiment")
        out[path.stem] = e
    return out


def embodiment(robot_type: str | None) -> Embodiment | None:
    """The embodiment of a dataset's `robot_type`, None when it is not in the table."""
    return table().get(robot_type or "")


def simulated(name: str) -> Embodiment:
    """A simulated robot's embodiment (one with a `sim` section), by its file's name."""
    e = table().get(name)
    if e is None or e.sim is None:
        raise KeyError(f"no simulated robot {name!r} in wp_data/embodiments/ "
                       f"(simulated: {', '.join(k for k, v in table().items() if v.sim)})")
    return e


def sim_sections() -> list[Simulated]:
    """The `sim` section of every simulated robot, in file order (what the unions below read)."""
    return [e.sim for e in table().values() if e.sim]


def proprio_maps() -> dict[str, tuple[int, WamProprio]]:
    """Every state -> Cosmos proprio map the simulated robots declare, by name: (state dim, map)."""
    return {s.wam_proprio.name: (len(s.state_names), s.wam_proprio) for s in sim_sections() if s.wam_proprio}


def wam_cameras() -> dict[str, str]:
    """WAM view -> camera, over every simulated robot (a WAM whose cache names no dataset keys)."""
    return {view: cam for s in sim_sections() for view, cam in s.wam_views.items()}


def sim_cameras() -> tuple[str, ...]:
    """Every camera a simulated robot renders, in file order."""
    return tuple(dict.fromkeys(c for s in sim_sections() for c in s.cameras))


def view_names() -> dict[str, list[str]]:
    """WAM view -> the camera names the simulated robots give it (a camera, then its aliases)."""
    out: dict[str, list[str]] = {}
    for s in sim_sections():
        for view, cam in s.wam_views.items():
            names = [cam, *(a for a, c in s.aliases.items() if c == cam)]
            out.setdefault(view, []).extend(n for n in names if n not in out.get(view, []))
    return out


def openpi_keys() -> dict[str, str]:
    """Camera name -> openpi request key, over every simulated robot that declares them."""
    return {cam: key for s in sim_sections() for cam, key in s.openpi_keys.items()}
