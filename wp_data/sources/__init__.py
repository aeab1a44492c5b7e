"""Sources: each module reads one format and offers the same three functions.

`detect(path) -> bool`, `list_episodes(path, profile) -> list[str]` (cheap; ids in source
order) and `read_episode(path, episode_id, profile) -> AlignedEpisode`. Recording sources
also offer `read_streams(path, profile) -> list[RawStream]` for raw-stream validation.
"""
from __future__ import annotations

import importlib
from pathlib import Path
from types import ModuleType

from wp_data.errors import UserError

# Tried in order; the first whose detect() accepts the path reads it.
SOURCE_MODULES = {
    "hdf5": "wp_data.sources.libero_hdf5",
    "lerobot": "wp_data.sources.lerobot_source",
    "mcap": "wp_data.sources.recording",
    "rosbag1": "wp_data.sources.recording",
    "rosbag2": "wp_data.sources.recording",
}


def source_for(path: Path, fmt: str = "auto") -> ModuleType:
    """The source module that reads `path` (by the profile's `format`, or detected)."""
    if fmt != "auto":
        return importlib.import_module(SOURCE_MODULES[fmt])
    for name in dict.fromkeys(SOURCE_MODULES.values()):
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError:
            continue
        if module.detect(path):
            return module
    raise UserError(f"{path}: not a recognised source (HDF5 demo file, LeRobot dataset folder, "
                    ".mcap, ROS1 .bag or ROS2 bag folder)")
