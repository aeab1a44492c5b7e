"""Sources: each module reads one format and is a `Source` (the three functions below).
Recording sources also offer `read_streams(path, profile) -> list[RawStream]` for raw-stream
validation.
"""
from __future__ import annotations

import glob
import importlib
from pathlib import Path
from typing import Protocol

from wp_data.core.episode import AlignedEpisode
from wp_data.core.errors import UserError
from wp_data.core.profile import Profile

RECORDING_SUFFIXES = (".hdf5", ".h5", ".mcap", ".bag")

class Source(Protocol):
    """What a source module offers (a module satisfies it by its functions)."""

    def detect(self, path: Path) -> bool:
        """Whether this source reads `path`."""
        ...

    def list_episodes(self, path: Path, profile: Profile) -> list[str]:
        """The episode ids in `path`, in source order (cheap: no frame is decoded)."""
        ...

    def read_episode(self, path: Path, episode_id: str, profile: Profile) -> AlignedEpisode:
        """One episode, aligned on the profile's fps grid."""
        ...


SOURCE_FUNCTIONS = ("detect", "list_episodes", "read_episode")

# Tried in order; the first whose detect() accepts the path reads it.
SOURCE_MODULES = {
    "hdf5": "wp_data.sources.libero_hdf5",
    "lerobot": "wp_data.sources.lerobot_source",
    "mcap": "wp_data.sources.recording",
    "rosbag1": "wp_data.sources.recording",
    "rosbag2": "wp_data.sources.recording",
}


def load_source(name: str) -> Source:
    """The source module `name`, refused by name when it lacks one of the `Source` functions
    (a source added to SOURCE_MODULES, docs/extending.md)."""
    module = importlib.import_module(name)
    if missing := [f for f in SOURCE_FUNCTIONS if not callable(getattr(module, f, None))]:
        raise UserError(f"source module {name} lacks {', '.join(missing)} (a Source offers {', '.join(SOURCE_FUNCTIONS)})")
    return module


def source_for(path: Path, fmt: str = "auto") -> Source:
    """The source module that reads `path` (by the profile's `format`, or detected)."""
    if fmt != "auto":
        return load_source(SOURCE_MODULES[fmt])
    for name in dict.fromkeys(SOURCE_MODULES.values()):
        module = load_source(name)
        if module.detect(path):
            return module
    raise UserError(f"{path}: not a recognised source (HDF5 demo file, LeRobot dataset folder, "
                    ".mcap, ROS1 .bag or ROS2 bag folder)")


def expand_sources(specs: list[str]) -> list[Path]:
    """Files, folders (a dataset / ROS 2 bag folder, or a folder to search) and globs."""
    found: list[Path] = []
    for spec in specs:
        # a path that exists is itself, even when its name looks like a glob (a folder `ds[1]`)
        pattern = glob.has_magic(spec) and not Path(spec).exists()
        matches = [Path(p) for p in sorted(glob.glob(spec))] if pattern else [Path(spec)]
        if not pattern and (cached := _hub_dataset(spec)):
            matches = [cached]                     # a Hub repo id, from the local HF cache
        if not matches or not all(m.exists() for m in matches):
            raise UserError(f"source {spec}: no such file or folder")
        for m in matches:
            found += _walk(m)
    if not found:
        raise UserError(f"no recordings, demo files or datasets found in {' '.join(specs)}")
    return list(dict.fromkeys(p.resolve() for p in found))


def _hub_dataset(spec: str) -> Path | None:
    from wp_data.sources.lerobot_source import hub_dataset
    return hub_dataset(spec)


def _walk(path: Path) -> list[Path]:
    from wp_data.sources.rosbag_reader import is_rosbag2   # a bag folder, indexed or not, is one recording
    if path.is_file() or (path / "meta" / "info.json").is_file() or is_rosbag2(path):
        return [path]
    out: list[Path] = []
    for child in sorted(path.iterdir()):
        if child.name.startswith("."):
            continue
        if child.is_dir() or child.suffix.lower() in RECORDING_SUFFIXES:
            out += _walk(child)
    return out
