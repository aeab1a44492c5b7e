"""Profiles: what a user writes to describe a data source (YAML, validated by pydantic).

One profile per real setup (a ROS 2 teleop rig, LIBERO HDF5, a LeRobot layout). Per-setup
differences live here as data, never as code branches. `schemas/profile.schema.json` is
generated from `Profile` (see `wp_data.pipeline.schemas`).
"""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from wp_data.core import shipped
from wp_data.core.errors import UserError
from wp_data.core.yaml_files import read_mapping, validated


MAX_FPS = 1000.0        # frames a second: a dataset faster than this is a typo (fps 1e9 asked for 14 GiB)
MAX_LATENCY_MS = 10_000.0
MAX_STRING = 4096       # characters in any profile string (a topic, a name, a regex, a task)
MAX_DIMS = 65536        # entries of a vector: an index past this is a typo
MAX_VALUE = 1e9         # a gripper's raw reading, a threshold: finite and of a size a sensor gives
Index = Annotated[int, Field(ge=-MAX_DIMS, lt=MAX_DIMS)]
Value = Annotated[float, Field(ge=-MAX_VALUE, le=MAX_VALUE)]


class _Model(BaseModel):
    # every number a profile holds is finite (a NaN `open` wrote NaN state; an inf fps crashed)
    # and every string bounded: one rule for every section, kept by tests/test_typed_numbers.py
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, str_max_length=MAX_STRING)

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data: Any) -> Any:
        # every section refuses a key it does not have, naming the ones it does
        if isinstance(data, dict):
            valid = {f.alias or name for name, f in cls.model_fields.items()}
            if cls.model_config.get("populate_by_name"):
                valid |= set(cls.model_fields)
            unknown = sorted(str(k) for k in data if k not in valid)
            if unknown:
                shown = sorted(f.alias or name for name, f in cls.model_fields.items())
                raise ValueError(f"unknown key(s) {', '.join(unknown)}; valid keys: {', '.join(shown)} "
                                 f"(see docs/profile.md)")
        return data


class TaskSpec(_Model):
    """Where the language instruction comes from (first that applies wins)."""
    text: str | None = Field(None, description="One instruction for every episode")
    topic: str | None = Field(None, description="A std_msgs/String topic in a recording that carries the instruction")
    from_filename: str | None = Field(None, description="A regex with one group over the file's stem; the group is the instruction")
    from_attrs: bool = Field(True, description="Take the instruction from the source's own metadata "
                             "(HDF5 problem_info, LeRobot tasks)")


class EpisodeSplit(_Model):
    """Where one episode ends and the next begins in a recording."""
    split: Literal["per_file", "marker"] = Field(
        "per_file", description="per_file: each recording file is one episode; marker: a String topic "
        "marks start/stop inside a session recording")
    topic: str | None = Field(None, description="The marker topic (std_msgs/String), with split: marker")
    start: str = Field("start", description="The marker text that starts an episode")
    stop: str = Field("stop", description="The marker text that ends an episode")


MAX_RESIZE = 4096   # pixels a side: a larger stored frame is a typo, not a camera


class CameraSpec(_Model):
    """One camera: an image topic that becomes `observation.images.<name>`."""
    name: str = Field(description="The camera's role name in the dataset (every later stage names it so)")
    topic: str = Field(description="An Image or CompressedImage topic")
    clock: Literal["header", "log"] = Field(
        "header", description="Which stamp places a frame in time: the message header (exposure) or the "
        "time the recorder logged it")
    resize: tuple[int, int] | None = Field(None, description="[height, width] stored; default the camera's own size")
    flip: bool = Field(False, description="Rotate 180 degrees to make the image upright")
    latency_ms: float = Field(
        0.0, ge=-MAX_LATENCY_MS, le=MAX_LATENCY_MS, description="ms between the scene and the stamp: the image stamped t shows the scene at "
        "t - latency_ms; ingest and validate subtract it from this camera's stamps before anything else "
        "(validate's CAMERA_LATENCY suggests it)")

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
    min: float = Field(0.1, gt=0, le=1000, description="Nearest depth stored, metres")
    max: float = Field(4.0, gt=0, le=1000, description="Farthest depth stored, metres")
    log: bool = Field(False, description="Quantise depth logarithmically (finer near the camera)")
    cameras: list[CameraSpec] = Field([], description="Depth image topics (16UC1 mm or 32FC1 m)")

    @model_validator(mode="after")
    def _range(self) -> DepthSpec:
        if self.max <= self.min:
            raise ValueError(f"depth: max ({self.max} m) must be above min ({self.min} m)")
        return self


class VectorSpec(_Model):
    """One numeric topic read into `observation.state`."""
    topic: str = Field(description="The topic (JointState, Float32/64, a numeric array, a pose, ...)")
    field: str = Field("position", description='Field path into the message, e.g. "position", "data", '
                       '"twist.linear"; on a nav_msgs/Odometry "planar" gives base_x, base_y, base_yaw, '
                       'base_vx, base_vy, base_wz (pose.pose and twist.twist)')
    names: list[str] | None = Field(None, description="Select JointState entries by joint name, in this order")
    index: list[Index] | Index | None = Field(None, description="Select entries of the field by position")
    clock: Literal["header", "log"] = Field(
        "header", description="header: the message's stamp; log: the recorder's time (messages with no header)")


class GripperSpec(VectorSpec):
    """The gripper state: one topic, scaled from [open, closed] and appended to the state as `gripper`."""
    open: Value = Field(0.04, description="The raw value when the gripper is fully open (e.g. a finger width in metres)")
    closed: Value = Field(0.0, description="The raw value when the gripper is fully closed")
    normalize: Literal["unit", "signed", "none"] = Field(
        "unit", description="unit: 0 open .. 1 closed; signed: -1 open .. +1 closed; none: the raw value")

    @model_validator(mode="after")
    def _span(self) -> GripperSpec:
        if self.open == self.closed:
            raise ValueError(f"gripper: open ({self.open}) and closed ({self.closed}) must differ "
                             f"(they scale the gripper to 0..1)")
        return self


class CommandSpec(_Model):
    """One more command topic of the action, read like the main one and appended after it."""
    topic: str = Field(description="The command topic, e.g. a base's /cmd_vel")
    type: Literal["twist", "array", "joy", "pose"] = Field("twist", description="How the command message is read")
    field: str | None = Field(None, description="Field path into the command message; default by type")
    index: list[Index] | None = Field(None, description="Keep these entries of the command (e.g. [0, 1, 5]: a "
                                    "planar base's linear.x, linear.y, angular.z of a Twist)")
    name: str | None = Field(None, description="Prefix of its entries' names in the action (base: base_vx, ...); "
                             "default from the topic")
    clock: Literal["header", "log"] = Field("log", description="Which stamp places a command in time "
                                            "(log for a Twist, which has no header)")


class ActionSpec(_Model):
    """Where `action` comes from: recorded command topics (plus a gripper command), or the state.

    With from: command the action is `topic`, then each of `also` in order, then the gripper
    command: e.g. an arm's delta twist, a mobile base's velocity command, the gripper."""
    source: Literal["command", "state_delta", "next_state"] = Field(
        "command", alias="from", description="command: a recorded command topic; state_delta: the change "
        "of the state to the next frame; next_state: the next frame's state")
    topic: str | None = Field(None, description="The command topic, with from: command")
    type: Literal["twist", "array", "joy", "pose"] = Field("twist", description="How the command message is read")
    field: str | None = Field(None, description="Field path into the command message; default by type")
    gripper_topic: str | None = Field(None, description="A gripper command topic appended to the action as "
                                      "`gripper`, scaled from [gripper_open, gripper_closed] to the "
                                      "dataset's gripper convention")
    gripper_field: str = Field("data", description="Field of the gripper command message")
    gripper_open: Value | None = Field(None, description="The gripper command's raw value for fully open "
                                       "(e.g. 0 for a 0..1 command); default the gripper section's open "
                                       "(a command in the state's units), else 0")
    gripper_closed: Value | None = Field(None, description="The gripper command's raw value for fully "
                                         "closed; default the gripper section's closed, else 1")
    clock: Literal["header", "log"] = Field("log", description="Which stamp places a command in time")
    also: list[CommandSpec] = Field(
        [], description="More command topics appended to the action after `topic`, in order (e.g. "
        "[{topic: /cmd_vel, type: twist, index: [0, 1, 5], name: base}]); each is its own stream "
        "`action:<topic>`, aligned like the main command")
    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    @model_validator(mode="after")
    def _gripper_span(self) -> ActionSpec:
        if (self.gripper_open is None) != (self.gripper_closed is None):
            raise ValueError("action: set gripper_open and gripper_closed together (the command's own range)")
        if self.gripper_open is not None and self.gripper_open == self.gripper_closed:
            raise ValueError(f"action: gripper_open and gripper_closed ({self.gripper_open}) must differ")
        return self

    def gripper_range(self, gripper: GripperSpec | None) -> tuple[float, float]:
        """The gripper command's raw (open, closed): its own, else the gripper state's, else 0..1."""
        if self.gripper_open is not None:
            return self.gripper_open, self.gripper_closed
        return (gripper.open, gripper.closed) if gripper is not None else (0.0, 1.0)


class StreamAlign(_Model):
    """Alignment settings for one stream, replacing the `align` defaults."""
    policy: Literal["hold", "nearest", "drop"] | None = Field(None, description="As align.policy, for this stream")
    tolerance_ms: float | None = Field(None, ge=0, le=MAX_LATENCY_MS, description="As align.tolerance_ms, for this stream")


class AlignSpec(_Model):
    """How every stream is sampled at each frame time of the reference camera."""
    reference: str | None = Field(None, description="The camera whose frames set the frame times; default the "
                                  "first camera")
    policy: Literal["hold", "nearest", "drop"] = Field(
        "hold", description="hold: the latest sample at or before the frame time (causal, the default for "
        "observations; commands keep nearest unless this is set, see wp_data.sources.align); nearest: the closest, "
        "which may be a later sample (ingest warns); drop: refuse a frame with no sample within the tolerance")
    tolerance_ms: float = Field(50.0, ge=0, le=MAX_LATENCY_MS, description="The farthest a sample may be from a frame's time, ms")
    overrides: dict[str, StreamAlign] = Field(
        {}, description="Per stream (a camera name, a state topic, gripper, action, action.gripper): its own "
        "policy / tolerance")


class FeatureSource(_Model):
    """One output feature taken from a source key (HDF5 path under a demo, LeRobot key)."""
    key: str | list[str] = Field(description="The source key; several keys are concatenated along the last axis")
    kind: Literal["image", "vector"] = Field("vector", description="An image feature or a numeric vector")
    flip: bool | Literal["auto"] = Field("auto", description="Rotate images 180 degrees; auto: by the file's "
                                         "image convention")
    names: list[str] | None = Field(None, description="Names of the vector's entries")


class NoopFilter(_Model):
    """LIBERO "no_noops": drop steps whose arm action is ~0 and whose gripper did not change."""
    enabled: bool = Field(False, description="Drop no-op steps")
    threshold: float = Field(1e-4, ge=0, le=MAX_VALUE, description="Largest |arm action| of a no-op")
    arm_dims: int = Field(6, ge=0, lt=MAX_DIMS, description="The first arm_dims of the action are the arm")
    gripper_dim: Index = Field(-1, description="The action dimension of the gripper")


class IdleTrim(_Model):
    """Trim head/tail frames where the state barely moves (operator not yet started)."""
    enabled: bool = Field(False, description="Trim idle frames at the start and end")
    threshold: float = Field(1e-3, ge=0, le=MAX_VALUE, description="Per-step max |delta state| that counts as idle")
    keep: int = Field(1, ge=0, le=1_000_000, description="Frames kept at each idle end")


class Selection(_Model):
    episodes: list[Annotated[int, Field(ge=0, le=10**9)]] | None = Field(None, description="Source-order episode indices to keep")
    tasks: list[str] | None = Field(None, description="Keep episodes whose task contains one of these")


class Filters(_Model):
    """Steps and episodes left out at ingest."""
    noops: NoopFilter = Field(NoopFilter(), description="Drop steps where nothing is commanded")
    idle_trim: IdleTrim = Field(IdleTrim(), description="Trim idle head and tail frames")
    select: Selection = Field(Selection(), description="Keep only some episodes")


class Conventions(_Model):
    """What the dataset's numbers mean (recorded in its metadata and used by the checks)."""
    action: Literal["delta", "absolute"] = Field("delta", description="Actions are deltas or absolute targets")
    gripper_action: Literal["signed", "unit"] = Field(
        "signed", description="The gripper command: signed -1 open, +1 close; unit 0 open .. 1 close")
    image_orientation: Literal["upright", "rotated_180"] = Field("upright", description="How images are stored")


class TimestampPolicy(_Model):
    """What ingest does with a stream whose timestamps go backwards (TIMESTAMP_NON_MONOTONIC):
    quarantine the episode, sort the messages into stamp order, or drop each message stamped
    before one already seen. The ingest report lists what was done."""
    non_monotonic: Literal["quarantine", "sort", "drop"] = Field(
        "quarantine", description="quarantine the episode, sort the messages, or drop the ones out of order")


class Profile(_Model):
    """A source description. Sections that do not apply to a format are ignored by it."""
    format: Literal["auto", "hdf5", "lerobot", "mcap", "rosbag1", "rosbag2"] = Field(
        "auto", description="The source format; auto: by the file")
    fps: float | None = Field(None, gt=0, le=MAX_FPS, description="Frames per second of the dataset; default the source's "
                              "own rate (HDF5 needs one)")
    robot_type: str | None = Field(None, description="LeRobot's robot_type in the dataset's info.json")
    task: TaskSpec = Field(TaskSpec(), description="Where the language instruction comes from")
    episodes: EpisodeSplit = Field(EpisodeSplit(), description="How recordings split into episodes")
    cameras: list[CameraSpec] = Field([], description="Image topics -> observation.images.<name>")
    depth: DepthSpec = Field(DepthSpec(), description="Depth cameras -> depth features")
    state: list[VectorSpec] = Field([], description="Topics concatenated into observation.state (the arm)")
    gripper: GripperSpec | None = Field(None, description="The gripper state topic, appended to the state; "
                                        "none: the rig has no gripper and the GRIPPER_* checks are not judged")
    action: ActionSpec | None = Field(None, description="Where the action comes from")
    align: AlignSpec = Field(AlignSpec(), description="How streams are sampled at the frame times")
    features: dict[str, FeatureSource] = Field({}, description="HDF5 / LeRobot sources: output key -> source key")
    filters: Filters = Field(Filters(), description="Steps and episodes left out at ingest")
    video: bool = Field(True, description="Store image features as video (lerobot's codec defaults)")
    conventions: Conventions = Field(Conventions(), description="What the action and gripper numbers mean")
    messages: dict[str, str] = Field({}, description="Custom ROS message definitions: type -> .msg text")
    timestamps: TimestampPolicy = Field(TimestampPolicy(), description="What to do with stamps that go backwards")
    salvage: bool = Field(False, description="A truncated recording: keep the episodes that ended before the cut")
    validate_: dict[str, dict[str, float | int | str | bool]] = Field(
        {}, alias="validate", description="Per check ID (e.g. GRIPPER_LAG): its thresholds, `enabled`, "
        "`severity` (docs/validation.md lists the checks)")
    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    def stream_names(self) -> list[str]:
        """The names `align.overrides` and the ingest report use for this profile's streams."""
        topics = [s.topic for s in self.state]
        names = [c.name for c in [*self.cameras, *self.depth.cameras]]
        names += [s.topic if topics.count(s.topic) == 1 else f"{s.topic}:{s.field}" for s in self.state]
        names += ["gripper"] if self.gripper is not None else []
        if self.action is not None and self.action.source == "command":
            names += ["action"] + [f"action:{c.topic}" for c in self.action.also]
            names += ["action.gripper"] if self.action.gripper_topic else []
        return names

    @model_validator(mode="after")
    def _unique_camera_names(self) -> Profile:
        # two cameras of one name would write one feature: one of them silently dropped
        names = [c.name for c in [*self.cameras, *self.depth.cameras]]
        if dup := sorted({n for n in names if names.count(n) > 1}):
            raise ValueError(f"cameras: the name(s) {', '.join(dup)} are given to more than one camera; "
                             "each camera needs a name of its own")
        return self

    @model_validator(mode="after")
    def _overrides_name_streams(self) -> Profile:
        # a misspelt stream under align.overrides would silently keep the defaults
        if self.cameras or self.state:
            unknown = sorted(set(self.align.overrides) - set(self.stream_names()))
            if unknown:
                raise ValueError(f"align.overrides: unknown stream(s) {', '.join(unknown)}; "
                                 f"valid: {', '.join(self.stream_names())}")
        return self


class ProfileError(UserError):
    pass


def load_profile(path: str | Path | None) -> Profile:
    """Read and validate a profile YAML; None gives the defaults (pass-through). A path
    that does not exist may name a shipped profile (`pipelines/sim_mcap.yaml`, `sim_mcap`)."""
    if path is None:
        return Profile()
    path = shipped.find(path, "pipelines")
    return validated(Profile, read_mapping(path, "profile", ProfileError), path, "profile", ProfileError)
