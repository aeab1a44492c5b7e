"""Whole episodes for the WAM stages (training, precompute): the dataset reader, plus the
mapping from WAM views to the dataset's cameras.

The WAM stages visit every frame of an episode in order; `DatasetReader.frames` decodes
each episode's video range front to back (one seek per episode and camera at most).
"""
from __future__ import annotations

from wp_data.lerobot.reader import DatasetReader
from wp_data.errors import UserError

# Dataset keys tried for each WAM view when none is given (LIBERO sim / IPEC LeRobot names).
VIEW_KEYS = {
    "primary": ["observation.images.agentview", "observation.images.image", "observation.images.primary",
                "observation.images.front"],
    "wrist": ["observation.images.wrist", "observation.images.wrist_image", "observation.images.eye_in_hand"],
}


class EpisodeReader(DatasetReader):
    """A `DatasetReader` that also knows which camera feeds which WAM view."""

    def view_keys(self, mapping: dict[str, str] | None, views: list[str]) -> dict[str, str]:
        """WAM view -> dataset image key, from `mapping` or the usual names."""
        images = self.video_keys + self.image_keys
        out = {}
        for view in views:
            key = (mapping or {}).get(view) or next((k for k in VIEW_KEYS.get(view, []) if k in images), None)
            if key not in images:
                raise UserError(f"{self.root}: no image feature for WAM view {view!r} (have {images}); "
                                f"pass --view {view}=KEY")
            out[view] = key
        return out
