"""Profiles: what a user writes to describe a data source (YAML, validated by pydantic).

One profile per real setup (a ROS 2 teleop rig, LIBERO HDF5, a LeRobot layout). Per-setup
differences live here as data, never as code branches. `schemas/profile.schema.json` is
generated from `Profile` (see `wp_data.schemas`).
"""
from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from wp_data import shipped
from wp_data.errors import UserError
from wp_data.yaml_files import read_mapping, validated


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class TaskSpec(_Model):
    """Where the language instruction comes from (first that applies wins)."""
    text: str | None = None
    topic: str | None = None            # a std_msgs/String topic in a recording
    from_filename: str | None = None    # regex with one group over the file's stem
    from_attrs: bool = True             # HDF5 problem_info / LeRobot tasks


class EpisodeSplit(_Model):
    split: Literal["per_file", "marker"] = "per_file"
    topic: str | None = None            # marker topic (std_msgs/String "start"/"stop")
    start: str = "start"
    stop: str = "stop"


MAX_RESIZE = 4096   # pixels a side: a larger stored frame is a typo, not a camera


class CameraSpec(_Model):
    name: str
    topic: str
    clock: Literal["header", "log"] = "header"
    resize: tuple[int, int] | None = None   # (height, width)
    flip: bool = False                      # rotate 180 degrees to make the image upright
    # ms between the scene and the stamp: the image stamped t shows the scene at t - latency_ms;
    # ingest and validate subtract it from this camera's stamps before anything else
    latency_ms: float = 0.0

    @model_validator(mode="after")
    def _resize_range(self) -> CameraSpec:
        if self.resize is not None and not all(0 < n <= MAX_RESIZE for n in self.resize):
            raise ValueError(f"camera {self.name}: resize {list(self.resize)} must be [height, width], "
                             f"each in 1..{MAX_RESIZE}")
        return self


class DepthSpec(_Model):
    """Depth cameras (sensor_msgs/Image 16UC1 in mm or 32FC1 in m) -> LeRobot depth features.

    lerobot's DepthEncoderConfig stores them as 12-bit codes between `min` and `max`
    (metres; linear, or logarithmic with `log`) in lossless HEVC Main 12: depth outside the
    range is clipped, and the round trip is good to (max - min) / 4095 when linear. One
    range for every depth camera of a dataset (lerobot has one depth encoder)."""
    min: float = Field(0.1, gt=0)
    max: float = 4.0
    log: bool = False
    cameras: list[CameraSpec] = []

    @model_validator(mode="after")
    def _range(self) -> DepthSpec:
        if self.max <= self.min:
            raise ValueError(f"depth: max ({self.max} m) must be above min ({self.min} m)")
        return self


class VectorSpec(_Model):
    topic: str
    field: str = "position"             # field path into the message, e.g. "twist.linear"
    names: list[str] | None = None      # select JointState entries by name
    index: list[int] | int | None = None
    clock: Literal["header", "log"] = "header"


class GripperSpec(VectorSpec):
    open: float = 0.04
    closed: float = 0.0
    normalize: Literal["unit", "signed", "none"] = "unit"   # unit: 0 open .. 1 closed

    @model_validator(mode="after")
    def _span(self) -> GripperSpec:
        if self.open == self.closed:
            raise ValueError(f"gripper: open ({self.open}) and closed ({self.closed}) must differ "
                             f"(they scale the gripper to 0..1)")
        return self


class ActionSpec(_Model):
    source: Literal["command", "state_delta", "next_state"] = Field("command", alias="from")
    topic: str | None = None
    type: Literal["twist", "array", "joy", "pose"] = "twist"
    field: str | None = None
    gripper_topic: str | None = None
    gripper_field: str = "data"
    clock: Literal["header", "log"] = "log"
    model_config = ConfigDict(extra="forbid", populate_by_name=True)


class StreamAlign(_Model):
    policy: Literal["hold", "nearest", "drop"] | None = None
    tolerance_ms: float | None = Field(None, ge=0)


class AlignSpec(_Model):
    reference: str | None = None        # a camera name; default the first camera
    policy: Literal["hold", "nearest", "drop"] = "hold"   # causal; commands: see wp_data.align
    tolerance_ms: float = Field(50.0, ge=0)
    overrides: dict[str, StreamAlign] = {}


class FeatureSource(_Model):
    """One output feature taken from a source key (HDF5 path under a demo, LeRobot key)."""
    key: str | list[str]                # several keys are concatenated along the last axis
    kind: Literal["image", "vector"] = "vector"
    flip: bool | Literal["auto"] = "auto"   # rotate 180 deg; auto: by the file's image convention
    names: list[str] | None = None


class NoopFilter(_Model):
    """LIBERO "no_noops": drop steps whose arm action is ~0 and whose gripper did not change."""
    enabled: bool = False
    threshold: float = 1e-4
    arm_dims: int = 6                   # the first arm_dims of the action are the arm
    gripper_dim: int = -1


class IdleTrim(_Model):
    """Trim head/tail frames where the state barely moves (operator not yet started)."""
    enabled: bool = False
    threshold: float = 1e-3             # per-step max |delta state|
    keep: int = 1                       # frames kept at each idle end


class Selection(_Model):
    episodes: list[int] | None = None   # source-order episode indices to keep
    tasks: list[str] | None = None      # keep episodes whose task matches one (substring)


class Filters(_Model):
    noops: NoopFilter = NoopFilter()
    idle_trim: IdleTrim = IdleTrim()
    select: Selection = Selection()


class Conventions(_Model):
    action: Literal["delta", "absolute"] = "delta"
    gripper_action: Literal["signed", "unit"] = "signed"   # signed: -1 open, +1 close
    image_orientation: Literal["upright", "rotated_180"] = "upright"


class TimestampPolicy(_Model):
    """What ingest does with a stream whose timestamps go backwards (TIMESTAMP_NON_MONOTONIC):
    quarantine the episode, sort the messages into stamp order, or drop each message stamped
    before one already seen. The ingest report lists what was done."""
    non_monotonic: Literal["quarantine", "sort", "drop"] = "quarantine"


class Profile(_Model):
    """A source description. Sections that do not apply to a format are ignored by it."""
    format: Literal["auto", "hdf5", "lerobot", "mcap", "rosbag1", "rosbag2"] = "auto"
    fps: float | None = Field(None, gt=0)   # None: the source's own rate (HDF5 needs one)
    robot_type: str | None = None
    task: TaskSpec = TaskSpec()
    episodes: EpisodeSplit = EpisodeSplit()
    cameras: list[CameraSpec] = []
    depth: DepthSpec = DepthSpec()
    state: list[VectorSpec] = []
    gripper: GripperSpec | None = None
    action: ActionSpec | None = None
    align: AlignSpec = AlignSpec()
    features: dict[str, FeatureSource] = {}   # HDF5 / LeRobot: output key -> source
    filters: Filters = Filters()
    video: bool = True                  # image features as video (lerobot's codec defaults)
    conventions: Conventions = Conventions()
    messages: dict[str, str] = {}       # custom ROS message definitions: type -> .msg text
    timestamps: TimestampPolicy = TimestampPolicy()
    salvage: bool = False               # a truncated recording: keep the episodes that ended before the cut
    validate_: dict[str, dict[str, float | int | str | bool]] = Field({}, alias="validate")
    model_config = ConfigDict(extra="forbid", populate_by_name=True)


class ProfileError(UserError):
    pass


def load_profile(path: str | Path | None) -> Profile:
    """Read and validate a profile YAML; None gives the defaults (pass-through). A path
    that does not exist may name a shipped profile (`pipelines/sim_mcap.yaml`, `sim_mcap`)."""
    if path is None:
        return Profile()
    path = shipped.find(path, "pipelines")
    return validated(Profile, read_mapping(path, "profile", ProfileError), path, "profile", ProfileError)
