"""Alignment: raw timestamped streams -> one episode on a fixed-fps grid.

The grid starts at the latest first sample of the required streams and ends at the
earliest last sample (the window where every required stream is valid), one frame every
1/fps s. Each stream is sampled on its own clock (header stamp or log time, chosen in the
profile) by its policy:

- `hold`: the latest sample at or before the frame time;
- `nearest`: the closest sample (ties go to the earlier one);
- `drop`: like nearest, but frames where this stream has no sample within tolerance
  are dropped from the episode instead of refusing it.

With `hold` and `nearest` a frame whose sample is older/farther than `tolerance_ms`
refuses the episode (SourceError naming the stream and time): a stalled camera must not
pass silently.

`AlignedEpisode.provenance` holds, by stream name (camera name, state topic, "gripper",
"action", "action.gripper"): `sample_age_ms` [T] (frame time minus sample time),
`sample_index` [T] (into the RawStream), `header_minus_log_ms` {median, p95, max} for
header-clock streams, `clock`, `topics`, `dropped_frames` (drop policy); and
`frame_times_ns` [T], `fps`, `image_orientation` {camera: "upright" | "rotated_180"} as
stored, `image_flipped` {camera: bool}.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from wp_data.images import resize_area_linear
from wp_data.model import AlignedEpisode, RawStream, SourceError
from wp_data.profile import Profile

NS = 1_000_000_000


@dataclass
class StreamRole:
    """One stream the profile asks for: its name in RawStream/provenance and its role."""
    name: str
    role: str          # camera | depth | state | gripper | action | action_gripper
    topic: str
    spec: Any
    clock: str


def stream_roles(profile: Profile) -> list[StreamRole]:
    """The streams a profile needs, all required, in feature order."""
    roles = [StreamRole(c.name, "camera", c.topic, c, c.clock) for c in profile.cameras]
    roles += [StreamRole(c.name, "depth", c.topic, c, c.clock) for c in profile.depth.cameras]
    topics = [s.topic for s in profile.state]
    for s in profile.state:
        name = s.topic if topics.count(s.topic) == 1 else f"{s.topic}:{s.field}"
        roles.append(StreamRole(name, "state", s.topic, s, s.clock))
    if profile.gripper is not None:
        roles.append(StreamRole("gripper", "gripper", profile.gripper.topic, profile.gripper,
                                profile.gripper.clock))
    a = profile.action
    if a is not None and a.source == "command":
        if not a.topic:
            raise SourceError("profile action: from 'command' needs a topic")
        roles.append(StreamRole("action", "action", a.topic, a, a.clock))
        if a.gripper_topic:
            roles.append(StreamRole("action.gripper", "action_gripper", a.gripper_topic, a, a.clock))
    return roles


def sample(ts: np.ndarray, grid: np.ndarray, policy: str) -> np.ndarray:
    """Index into `ts` (sorted) of the sample each grid time takes under `policy`."""
    if policy == "hold":
        return np.clip(np.searchsorted(ts, grid, side="right") - 1, 0, len(ts) - 1)
    hi = np.clip(np.searchsorted(ts, grid, side="left"), 0, len(ts) - 1)
    lo = np.clip(hi - 1, 0, len(ts) - 1)
    return np.where(np.abs(ts[hi] - grid) < np.abs(grid - ts[lo]), hi, lo)


def reference_fps(stream: RawStream) -> float:
    """The stream's own rate, rounded to an integer fps (LeRobot needs one)."""
    ts = stream.timestamps
    if len(ts) < 2 or ts[-1] == ts[0]:
        raise SourceError("cannot infer fps from fewer than two distinct samples; set fps in the profile",
                          topic=stream.source)
    return float(max(1, round((len(ts) - 1) * NS / (ts[-1] - ts[0]))))


def delay_stats(s: RawStream) -> dict[str, float] | None:
    """Header-minus-log delay of a header-clock stream, ms."""
    if s.clock != "header" or not len(s):
        return None
    d = (s.timestamps - s.log_times) / 1e6
    return {"median": float(np.median(d)), "p95": float(np.percentile(d, 95)), "max": float(d.max())}


def _grid(streams: dict[str, RawStream], roles: list[StreamRole], fps: float, label: str) -> np.ndarray:
    starts = {r.name: int(streams[r.name].timestamps[0]) for r in roles}
    ends = {r.name: int(streams[r.name].timestamps[-1]) for r in roles}
    t0, t1 = max(starts.values()), min(ends.values())
    if t1 < t0:
        late, early = max(starts, key=starts.get), min(ends, key=ends.get)
        raise SourceError(f"streams do not overlap: {late} starts after {early} ends", file=label,
                          time_ns=t0)
    n = int((t1 - t0) * fps // NS) + 1
    return t0 + np.round(np.arange(n) * (NS / fps)).astype(np.int64)


def align_episode(streams: dict[str, RawStream], profile: Profile, *, task: str, source: str = "",
                  episode: str = "") -> AlignedEpisode:
    """Sample every profile stream onto the fps grid and build the episode's features."""
    roles = stream_roles(profile)
    if not profile.cameras and not profile.state:
        raise SourceError("profile names no cameras and no state: nothing to align", file=source)
    ref_name = profile.align.reference or (profile.cameras[0].name if profile.cameras else roles[0].name)
    if ref_name not in streams:
        raise SourceError(f"align reference {ref_name!r} is not a camera or stream of the profile", file=source)
    fps = float(profile.fps or reference_fps(streams[ref_name]))
    grid = _grid(streams, roles, fps, source)
    picks, keep, dropped = _pick(streams, roles, profile, grid, source, episode)
    grid = grid[keep]
    picks = {k: v[keep] for k, v in picks.items()}
    features, names = {}, {}
    for r in roles:
        if r.role == "camera":
            features[f"observation.images.{r.name}"] = _camera(streams[r.name], picks[r.name], r, source, episode)
        elif r.role == "depth":
            features[f"observation.images.{r.name}"] = _depth(streams[r.name], picks[r.name], r, source, episode)
    state, state_names, grip = _state(streams, picks, roles, profile)
    features["observation.state"], names["observation.state"] = state, state_names
    action, action_names, trim = _action(streams, picks, roles, profile, state, grip, state_names)
    if action is not None:
        features["action"], names["action"] = action, action_names
    if trim:  # actions from the next frame leave the last frame without one
        features = {k: v[:-1] for k, v in features.items()}
        grid = grid[:-1]
        picks = {k: v[:-1] for k, v in picks.items()}
    if len(grid) < 1:
        raise SourceError("episode has no frames after alignment", file=source, episode=episode)
    provenance = _provenance(streams, roles, profile, fps, grid, picks, dropped)
    return AlignedEpisode(fps=fps, features=features, task=task, source=source, source_episode=episode,
                          names=names, provenance=provenance, raw_streams=list(streams.values()))


def _pick(streams, roles, profile, grid, source, episode):
    """Per stream the sample index of each frame; frames kept (drop policy); drops per stream."""
    picks, keep, dropped = {}, np.ones(len(grid), bool), {}
    for r in roles:
        s = streams[r.name]
        over = profile.align.overrides.get(r.name)
        policy = (over and over.policy) or profile.align.policy
        tol_ms = over.tolerance_ms if over and over.tolerance_ms is not None else profile.align.tolerance_ms
        idx = sample(s.timestamps, grid, policy)
        age = (grid - s.timestamps[idx]) / 1e6
        ok = np.abs(age) <= tol_ms
        if policy == "drop":
            dropped[r.name] = int((~ok & keep).sum())
            keep &= ok
        elif not ok.all():
            k = int(np.argmin(ok))
            raise SourceError(f"stream {r.name}: no sample within {tol_ms:g} ms of frame {k} "
                              f"(nearest is {age[k]:+.1f} ms away, policy {policy}); a gap in the "
                              f"recording - raise tolerance_ms or use policy drop",
                              file=source, topic=r.topic, episode=episode, time_ns=int(grid[k]))
        picks[r.name] = idx
    if not keep.any():
        raise SourceError("no frame has every stream within tolerance", file=source, episode=episode)
    return picks, keep, dropped


def _provenance(streams, roles, profile, fps, grid, picks, dropped) -> dict:
    """What validation needs after alignment (see the module docstring)."""
    flipped = {c.name: c.flip for c in profile.cameras}
    orientation = profile.conventions.image_orientation
    return {
        "fps": fps,
        "frame_times_ns": grid,
        "sample_age_ms": {k: (grid - streams[k].timestamps[v]) / 1e6 for k, v in picks.items()},
        "sample_index": picks,
        "header_minus_log_ms": {k: d for k, s in streams.items() if (d := delay_stats(s))},
        "clock": {r.name: streams[r.name].clock for r in roles},
        "image_orientation": {c: _stored_orientation(orientation, f) for c, f in flipped.items()},
        "image_flipped": flipped,
        "dropped_frames": dropped,
        "topics": {r.name: r.topic for r in roles},
        # how the writer quantises each depth feature (lerobot's DepthEncoderConfig)
        "depth": {f"observation.images.{c.name}": {"min_m": profile.depth.min, "max_m": profile.depth.max,
                                                   "log": profile.depth.log} for c in profile.depth.cameras},
    }


def _stored_orientation(source: str, flipped: bool) -> str:
    if not flipped:
        return source
    return "upright" if source == "rotated_180" else "rotated_180"


def _decoded(s: RawStream, idx: np.ndarray, r: StreamRole, source: str, episode: str) -> np.ndarray:
    """Decode each needed frame once, resized and flipped per the profile: [T, ...] in grid order."""
    uniq, inverse = np.unique(idx, return_inverse=True)
    resize, flip = r.spec.resize, r.spec.flip
    try:
        if hasattr(s.values, "decode_many"):
            frames, decoded = s.values.decode_many(list(uniq), resize=resize, flip=flip)
        else:
            raw = [np.asarray(s.values[i]) for i in uniq]
            decoded = np.array([f.shape[:2] for f in raw])
            frames = [_resize_flip(f, resize, flip) for f in raw]
            frames = np.stack(frames) if len({f.shape for f in frames}) == 1 else frames
    except ValueError as e:
        i = uniq[getattr(e, "index", 0)]
        raise SourceError(f"{r.role} {r.name}: corrupt image: {e}", file=source, topic=r.topic,
                          episode=episode, time_ns=int(s.log_times[i])) from None
    changed = np.flatnonzero((decoded != decoded[0]).any(axis=1))
    if changed.size:
        j = int(changed[0])
        sizes = [_source_size(s, uniq[k], decoded[k]) for k in (0, j)]
        raise SourceError(f"{r.role} {r.name}: image size changes from {sizes[0][1]}x{sizes[0][0]} to "
                          f"{sizes[1][1]}x{sizes[1][0]} mid-episode", file=source, topic=r.topic,
                          episode=episode, time_ns=int(s.log_times[uniq[j]]))
    # hold/nearest repeat a frame when the camera is slower than the grid
    return frames if len(uniq) == len(idx) else frames[inverse]


def _camera(s: RawStream, idx: np.ndarray, r: StreamRole, source: str, episode: str) -> np.ndarray:
    """uint8 [T, H, W, 3]."""
    frames = _decoded(s, idx, r, source, episode)
    if frames.ndim != 4 or frames.dtype != np.uint8:
        raise SourceError(f"camera {r.name}: {frames.dtype} images of shape {frames.shape[1:]} (e.g. 16UC1 "
                          f"depth) cannot be written as a LeRobot camera feature; declare it under depth",
                          file=source, topic=r.topic)
    return frames


def _depth(s: RawStream, idx: np.ndarray, r: StreamRole, source: str, episode: str) -> np.ndarray:
    """[T, H, W, 1]: uint16 mm (16UC1) or float32 m (32FC1, where NaN/inf, no reading, become
    0 as in 16UC1)."""
    frames = _decoded(s, idx, r, source, episode)
    if frames.ndim != 3 or frames.dtype not in (np.uint16, np.float32):
        raise SourceError(f"depth {r.name}: {frames.dtype} images of shape {frames.shape[1:]} are not depth "
                          f"(sensor_msgs/Image 16UC1 or 32FC1)", file=source, topic=r.topic)
    if frames.dtype == np.float32:
        frames = np.where(np.isfinite(frames), frames, np.float32(0))
    return frames[..., None]


def _source_size(s: RawStream, i: int, decoded) -> tuple[int, int]:
    if hasattr(s.values, "source_size"):   # decoded sizes may be of a reduced-scale decode
        return s.values.source_size(i)
    return tuple(int(x) for x in decoded)


def _resize_flip(img: np.ndarray, resize, flip: bool) -> np.ndarray:
    if resize is not None and img.shape[:2] != tuple(resize):
        img = resize_area_linear(img, resize, nearest=img.dtype != np.uint8)
    return np.ascontiguousarray(img[::-1, ::-1]) if flip else img


def gripper_unit(raw: np.ndarray, open_: float, closed: float) -> np.ndarray:
    """0 fully open .. 1 fully closed."""
    return np.clip((raw - open_) / (closed - open_), 0.0, 1.0)


def _state(streams, picks, roles, profile):
    parts, names = [], []
    for r in roles:
        if r.role == "state":
            v = streams[r.name].values[picks[r.name]]
            parts.append(v)
            names += list(r.spec.names or streams[r.name].names or [f"{r.name}_{i}" for i in range(v.shape[1])])
    grip = None
    g = profile.gripper
    if g is not None:
        raw = streams["gripper"].values[picks["gripper"]]
        unit = gripper_unit(raw, g.open, g.closed)
        grip = unit.mean(axis=1)
        parts.append({"unit": unit, "signed": 2 * unit - 1, "none": raw}[g.normalize])
        names += ["gripper"] if raw.shape[1] == 1 else [f"gripper_{i}" for i in range(raw.shape[1])]
    if not parts:
        raise SourceError("profile has no state streams")
    return np.concatenate(parts, axis=1).astype(np.float32), names, grip


def gripper_action(unit: np.ndarray, convention: str) -> np.ndarray:
    """Gripper command in the dataset convention: signed {-1 open, +1 close} or unit [0, 1]."""
    return np.where(unit > 0.5, 1.0, -1.0) if convention == "signed" else unit


def _action(streams, picks, roles, profile, state, grip, state_names):
    """(action [T, D] float32, names, trim_last_frame) per the profile's action section."""
    a = profile.action
    if a is None:
        return None, [], False
    conv = profile.conventions.gripper_action
    if a.source == "command":
        cmd = streams["action"].values[picks["action"]]
        names = (["vx", "vy", "vz", "wx", "wy", "wz"] if a.type == "twist" and cmd.shape[1] == 6
                 else [f"action_{i}" for i in range(cmd.shape[1])])
        parts = [cmd]
        if a.gripper_topic:
            g = profile.gripper
            raw = streams["action.gripper"].values[picks["action.gripper"]][:, :1]
            unit = gripper_unit(raw, g.open, g.closed) if g else np.clip(raw, 0, 1)
            parts.append(gripper_action(unit, conv))
            names.append("gripper")
        return np.concatenate(parts, axis=1).astype(np.float32), names, False
    n_arm = sum(streams[r.name].values.shape[1] for r in roles if r.role == "state")
    arm, arm_names = state[:, :n_arm], state_names[:n_arm]
    if a.source == "state_delta":
        body, names = arm[1:] - arm[:-1], [f"d_{n}" for n in arm_names]
    else:
        body, names = arm[1:], list(arm_names)
    parts = [body]
    if grip is not None:
        parts.append(gripper_action(grip[1:, None], conv))
        names.append("gripper")
    action = np.concatenate(parts, axis=1).astype(np.float32)
    return np.concatenate([action, action[-1:]], axis=0), names, True

