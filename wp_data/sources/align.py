"""Alignment: raw timestamped streams -> one episode on a fixed-fps grid.

The grid starts at the latest first sample of the required streams and ends at the
earliest last sample (the window where every required stream is valid), one frame every
1/fps s. Each stream is sampled on its own clock (header stamp or log time, chosen in the
profile) by its policy:

- `hold` (the default): the latest sample at or before the frame time;
- `nearest`: the closest sample (ties go to the earlier one);
- `drop`: like nearest, but frames where this stream has no sample within tolerance
  are dropped from the episode instead of refusing it.

Observations are causal by default. Cameras, depth, state and gripper take `hold`, so a
frame never shows a sample stamped after its time: a policy trained on it sees only what
it could see at deployment. `nearest` looks up to half a sample interval ahead; it stays
available, and ingest warns (report and stderr) for each observation stream where it did.
A camera's `latency_ms` (profile) is subtracted from its stamps when it is read
(`corrected_for_latency`): the image stamped t shows the scene at t - latency.

Actions (a recorded command topic) take `nearest` unless the profile sets `align.policy`
or a per-stream override. An action is the label, not an input, so a command stamped just
after the frame leaks nothing: LeRobot's convention is that action[t] is what was commanded
at step t, after observation t was taken (its record loop observes, then commands). Such a
command is stamped at or a little after the frame time, or a little before when clocks
jitter; nearest takes it either way, where hold would take the previous step's command
whenever it is stamped even 1 ns late. A slow or on-change command (a gripper width at 10
Hz) is the command in effect: give it `hold` in `align.overrides`. Actions derived from the
state (`state_delta`, `next_state`) use the held state of the next frame. Sources already
on a grid (LIBERO HDF5, LeRobot) are not aligned here.

Tolerance: with `nearest` and `drop`, a frame whose sample is more than `tolerance_ms` away
has none. With `hold` a sample is by design up to one of its stream's intervals old (66.7 ms
for a 15 Hz camera), so the tolerance counts beyond the stream's median interval. With
`hold` and `nearest` a frame without a sample refuses the episode (SourceError naming the
stream and time): a stalled camera must not pass silently.

`AlignedEpisode.provenance` holds, by stream name (camera name, state topic, "gripper",
"action", "action:<topic>" for each of action.also, "action.gripper"): `sample_age_ms` [T] (frame time minus sample time, negative
for a sample from the future), `sample_index` [T] (into the RawStream), `role`, `policy`,
`tolerance_ms` (the age allowed, interval included), `header_minus_log_ms` {median, p95,
max} for header-clock streams, `clock`, `topics`, `dropped_frames` (drop policy),
`latency_ms` {camera: ms subtracted}; and `frame_times_ns` [T], `fps`,
`image_orientation` {camera: "upright" | "rotated_180"} as stored, `image_flipped`
{camera: bool}. `alignment_report` summarises it for the ingest report.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from wp_data.core.images import resize_area_linear
from wp_data.core.episode import AlignedEpisode, RawStream, SourceError
from wp_data.core.profile import Profile

NS = 1_000_000_000
OBSERVATION_ROLES = ("camera", "depth", "state", "gripper")
ACTION_ROLES = ("action", "action_extra", "action_gripper")
TWIST_NAMES = ["vx", "vy", "vz", "wx", "wy", "wz"]


@dataclass
class StreamRole:
    """One stream the profile asks for: its name in RawStream/provenance and its role."""
    name: str
    role: str          # camera | depth | state | gripper | action | action_extra | action_gripper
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
        roles += [StreamRole(f"action:{c.topic}", "action_extra", c.topic, c, c.clock) for c in a.also]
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


def corrected_for_latency(s: RawStream, latency_ms: float) -> RawStream:
    """The stream with `latency_ms` taken off its stamps (both clocks: the delay between
    them is the transport's and stays as measured)."""
    if not latency_ms:
        return s
    shift = int(round(latency_ms * 1e6))
    return RawStream(name=s.name, kind=s.kind, timestamps=s.timestamps - shift, values=s.values, clock=s.clock,
                     log_times=s.log_times - shift, msgtype=s.msgtype, source=s.source, names=s.names)


def stream_policy(profile: Profile, r: StreamRole) -> tuple[str, float]:
    """(policy, tolerance_ms as written) for one stream: its override, else the profile's,
    else hold for observations and nearest for commands (see the module docstring)."""
    over = profile.align.overrides.get(r.name)
    policy = over.policy if over and over.policy else profile.align.policy
    if (r.role in ACTION_ROLES and not (over and over.policy)
            and "policy" not in profile.align.model_fields_set):
        policy = "nearest"
    tol_ms = over.tolerance_ms if over and over.tolerance_ms is not None else profile.align.tolerance_ms
    return policy, tol_ms


def median_interval_ms(ts: np.ndarray) -> float:
    return float(np.median(np.diff(ts))) / 1e6 if len(ts) > 1 else 0.0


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
    picks, keep, dropped, used = _pick(streams, roles, profile, grid, source, episode)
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
    provenance = _provenance(streams, roles, profile, fps, grid, picks, dropped, used)
    return AlignedEpisode(fps=fps, features=features, task=task, source=source, source_episode=episode,
                          names=names, provenance=provenance, raw_streams=list(streams.values()))


def _pick(streams, roles, profile, grid, source, episode):
    """Per stream the sample index of each frame; frames kept (drop policy); drops per stream;
    the policy and tolerance each stream was sampled with."""
    picks, keep, dropped, used = {}, np.ones(len(grid), bool), {}, {}
    for r in roles:
        s = streams[r.name]
        policy, tol_ms = stream_policy(profile, r)
        if policy == "hold":   # a held sample is up to one interval old by design
            tol_ms += median_interval_ms(s.timestamps)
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
        used[r.name] = (r.role, policy, round(tol_ms, 3))
    if not keep.any():
        raise SourceError("no frame has every stream within tolerance", file=source, episode=episode)
    return picks, keep, dropped, used


def _provenance(streams, roles, profile, fps, grid, picks, dropped, used) -> dict:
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
        "role": {k: u[0] for k, u in used.items()},
        "policy": {k: u[1] for k, u in used.items()},
        "tolerance_ms": {k: u[2] for k, u in used.items()},
        "latency_ms": {c.name: c.latency_ms for c in [*profile.cameras, *profile.depth.cameras] if c.latency_ms},
        # how the writer quantises each depth feature (lerobot's DepthEncoderConfig)
        "depth": {f"observation.images.{c.name}": {"min_m": profile.depth.min, "max_m": profile.depth.max,
                                                   "log": profile.depth.log} for c in profile.depth.cameras},
    }


def alignment_report(ep: AlignedEpisode) -> dict[str, dict]:
    """Per stream: role, policy, the sample age in ms {min, median, max} (negative: a sample
    stamped after its frame), `future_frames` (how many), `repeated_frames` (frames that
    reuse the previous frame's sample: a slower stream or a gap held over) and the camera's
    `latency_ms` where one was subtracted."""
    p = ep.provenance
    out = {}
    for name, age in (p.get("sample_age_ms") or {}).items():
        age = np.asarray(age, dtype=float)
        if not len(age):
            continue
        idx = np.asarray(p["sample_index"][name])
        rec = {"role": p.get("role", {}).get(name), "policy": p.get("policy", {}).get(name),
               "age_ms": {"min": round(float(age.min()), 3), "median": round(float(np.median(age)), 3),
                          "max": round(float(age.max()), 3)},
               "future_frames": int((age < 0).sum()),
               "repeated_frames": int((idx[1:] == idx[:-1]).sum())}
        if lat := p.get("latency_ms", {}).get(name):
            rec["latency_ms"] = lat
        out[name] = rec
    return out


def lookahead_warnings(episodes: list[dict]) -> list[str]:
    """One line per observation stream that used samples stamped after their frame, over
    the ingest report's episode records (their `alignment`)."""
    seen: dict[str, dict] = {}
    for e in episodes:
        for name, a in (e.get("alignment") or {}).items():
            if a["role"] in OBSERVATION_ROLES and a["future_frames"]:
                w = seen.setdefault(name, {"frames": 0, "episodes": 0, "ahead": 0.0, "policy": a["policy"]})
                w["frames"] += a["future_frames"]
                w["episodes"] += 1
                w["ahead"] = max(w["ahead"], -a["age_ms"]["min"])
    return [f"align: {name} (policy {w['policy']}) uses a sample stamped after the frame time in "
            f"{w['frames']} frame(s) of {w['episodes']} episode(s), up to {w['ahead']:.1f} ms ahead: "
            f"the observation shows the future; policy hold (the default) never does"
            for name, w in seen.items()]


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


def command_names(c, width: int) -> list[str]:
    """Names of one `action.also` command's entries: its `name` (else its topic's last part)
    as prefix, then the twist component (vx .. wz, after `index`) or the entry's number."""
    prefix = c.name or re.sub(r"\W", "_", c.topic.strip("/").split("/")[-1] or "command")
    full = TWIST_NAMES if c.type == "twist" else None
    picked = c.index if c.index is not None else range(width)
    if full is not None and all(i < len(full) for i in picked) and len(picked) == width:
        return [f"{prefix}_{full[i]}" for i in picked]
    return [f"{prefix}_{i}" for i in range(width)]


def _action(streams, picks, roles, profile, state, grip, state_names):
    """(action [T, D] float32, names, trim_last_frame) per the profile's action section."""
    a = profile.action
    if a is None:
        return None, [], False
    conv = profile.conventions.gripper_action
    if a.source == "command":
        cmd = streams["action"].values[picks["action"]]
        names = (list(TWIST_NAMES) if a.type == "twist" and cmd.shape[1] == 6
                 else [f"action_{i}" for i in range(cmd.shape[1])])
        parts = [cmd]
        for c in a.also:   # more command topics (a mobile base's velocity), in the profile's order
            extra = streams[f"action:{c.topic}"].values[picks[f"action:{c.topic}"]]
            parts.append(extra)
            names += command_names(c, extra.shape[1])
        if a.gripper_topic:
            raw = streams["action.gripper"].values[picks["action.gripper"]][:, :1]
            # the command's own range (a 0..1 command beside a state in metres), else the state's
            unit = gripper_unit(raw, *a.gripper_range(profile.gripper))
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

