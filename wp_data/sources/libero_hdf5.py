"""LIBERO / robomimic HDF5 demo files: `data/demo_N/{actions, obs/<key>, states, rewards, dones}`.

The instruction comes from the profile, else `data.attrs["problem_info"]`
(`language_instruction`), else the file name as LIBERO names it
(`KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5` -> "turn on the stove").
Images follow the file's `macros_image_convention`: "opengl" (robosuite's default) is
upside down and is turned upright unless the profile says otherwise.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from wp_data.embodiments import simulated
from wp_data.core.episode import AlignedEpisode, SourceError
from wp_data.core.profile import FeatureSource, Profile

DEFAULT_FPS = 20.0  # LIBERO's control rate; HDF5 files do not store it

# The IPEC / OpenVLA LIBERO layout: state = eef pos + axis-angle (ee_states) + gripper qpos; the
# cameras are LIBERO's Panda's (wp_data/embodiments/libero_panda.yaml), under the layout's names.
_LIBERO = simulated("libero_panda").sim
DEFAULT_FEATURES = {
    **{f"observation.images.{_LIBERO.layout_name(cam)}": FeatureSource(key=f"obs/{key}", kind="image")
       for key, cam in _LIBERO.hdf5_cameras.items()},
    "observation.state": FeatureSource(key=["obs/ee_states", "obs/gripper_states"],
                                       names=["x", "y", "z", "axis_angle1", "axis_angle2", "axis_angle3",
                                              "gripper_left", "gripper_right"]),
    "action": FeatureSource(key="actions", names=["x", "y", "z", "roll", "pitch", "yaw", "gripper"]),
}


def detect(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in (".hdf5", ".h5")


def _open(path: Path):
    import h5py
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise SourceError(f"cannot open as HDF5: {e}", file=str(path)) from None


def _demo_number(name: str) -> int:
    m = re.fullmatch(r"demo_(\d+)", name)
    return int(m.group(1)) if m else -1


def list_episodes(path: Path, profile: Profile) -> list[str]:
    with _open(path) as f:
        if "data" not in f:
            raise SourceError("no 'data' group (expected data/demo_N)", file=str(path), topic="data")
        demos = [k for k in f["data"].keys() if _demo_number(k) >= 0]
    return sorted(demos, key=_demo_number)


def task_from_filename(path: Path, pattern: str | None = None) -> str:
    stem = path.stem
    if pattern:
        m = re.search(pattern, stem)
        if not m:
            raise SourceError(f"file name does not match task pattern {pattern!r}", file=str(path))
        stem = m.group(1)
    else:
        stem = re.sub(r"_demo$", "", stem)
        stem = re.sub(r"^([A-Z0-9]+_)*SCENE\d+_", "", stem)  # LIVING_ROOM_SCENE2_... -> ...
    return stem.replace("_", " ").strip()


def _task(f, path: Path, profile: Profile) -> str:
    spec = profile.task
    if spec.text:
        return spec.text
    if spec.from_attrs and not spec.from_filename:
        info = f["data"].attrs.get("problem_info")
        if info is not None:
            try:
                text = json.loads(info).get("language_instruction", "")
            except (json.JSONDecodeError, AttributeError, TypeError):
                text = ""
            if isinstance(text, list):
                text = " ".join(text)
            if text:
                return str(text).strip()
    return task_from_filename(path, spec.from_filename)


def _read_key(demo, key: str, path: Path, episode: str):
    if key not in demo:
        have = sorted(demo.keys()) + [f"obs/{k}" for k in demo.get("obs", {}).keys()]
        raise SourceError(f"missing key; this demo has {have}", file=str(path), topic=key, episode=episode)
    return demo[key][()]


def _feature(demo, out_key: str, spec: FeatureSource, flip_default: bool, path: Path, episode: str) -> np.ndarray:
    keys = [spec.key] if isinstance(spec.key, str) else spec.key
    parts = [_read_key(demo, k, path, episode) for k in keys]
    if spec.kind == "image":
        img = parts[0]
        if img.dtype != np.uint8 or img.ndim != 4 or img.shape[-1] != 3:
            raise SourceError(f"expected uint8 images [T, H, W, 3], got {img.dtype} {img.shape}",
                              file=str(path), topic=keys[0], episode=episode)
        flip = flip_default if spec.flip == "auto" else spec.flip
        return np.ascontiguousarray(img[:, ::-1, ::-1]) if flip else img
    cols = []
    for k, a in zip(keys, parts):
        if a.ndim not in (1, 2) or not np.issubdtype(a.dtype, np.number):
            raise SourceError(f"expected a numeric [T] or [T, D] array, got {a.dtype} {a.shape}",
                              file=str(path), topic=k, episode=episode)
        a = a.reshape(len(a), -1).astype(np.float32)
        if not np.isfinite(a).all():
            t = int(np.argwhere(~np.isfinite(a))[0][0])
            raise SourceError(f"non-finite value at step {t}", file=str(path), topic=k, episode=episode)
        cols.append(a)
    lengths = {len(c) for c in cols}
    if len(lengths) > 1:
        raise SourceError(f"keys {keys} have different lengths {sorted(lengths)}", file=str(path),
                          topic=out_key, episode=episode)
    return np.concatenate(cols, axis=1)


def read_episode(path: Path, episode: str, profile: Profile) -> AlignedEpisode:
    fps = profile.fps or DEFAULT_FPS
    specs = profile.features or DEFAULT_FEATURES
    with _open(path) as f:
        if episode not in f.get("data", {}):
            raise SourceError("no such demo", file=str(path), episode=episode)
        demo = f["data"][episode]
        flip_default = str(f["data"].attrs.get("macros_image_convention", "opengl")) == "opengl"
        features = {k: _feature(demo, k, s, flip_default, path, episode) for k, s in specs.items()}
        task = _task(f, path, profile)
    lengths = {k: len(v) for k, v in features.items()}
    if len(set(lengths.values())) > 1:
        raise SourceError(f"features disagree on the number of steps: {lengths}", file=str(path), episode=episode)
    if not lengths or next(iter(lengths.values())) == 0:
        raise SourceError("empty demo (0 steps)", file=str(path), episode=episode)
    names = {k: s.names for k, s in specs.items() if s.names}
    return AlignedEpisode(fps=fps, features=features, task=task, source=str(path), source_episode=episode,
                          names=names, provenance={"image_orientation": "upright"})
