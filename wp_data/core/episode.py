"""The shared data model: raw timestamped streams and aligned episodes.

Every stage speaks these two types. Sources yield them, validation checks them, the
dataset writer consumes aligned episodes. Nothing here imports another stage.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from wp_data.core.errors import UserError

StreamKind = Literal["image", "vector", "text", "event"]
Clock = Literal["header", "log"]


class SourceError(UserError):
    """Bad input: names the file, topic/key, episode and time that broke.

    Ingest quarantines the episode (or dataset) with this message; --strict exits 2.
    """

    def __init__(self, message: str, *, file: str = "", topic: str = "", episode: str = "",
                 time_ns: int | None = None):
        where = ", ".join(p for p in (
            f"file {file}" if file else "",
            f"topic/key {topic}" if topic else "",
            f"episode {episode}" if episode else "",
            f"t={time_ns / 1e9:.6f}s" if time_ns is not None else "",
        ) if p)
        super().__init__(f"{where}: {message}" if where else message)
        self.file, self.topic, self.episode, self.time_ns = file, topic, episode, time_ns


@dataclass
class RawStream:
    """One recorded topic (or HDF5 key) as it came off the rig.

    `timestamps` are int64 ns on the stream's chosen `clock`; `log_times` are the
    record/receive times (equal to `timestamps` when clock == "log"), kept so sync checks
    can measure header-minus-log delay. `values` is an array [N, ...] for vectors, a list of
    HxWxC uint8 arrays for images, a list of str for text/event streams.
    """

    name: str
    kind: StreamKind
    timestamps: np.ndarray
    values: Any
    clock: Clock = "log"
    log_times: np.ndarray | None = None
    msgtype: str = ""
    source: str = ""
    names: list[str] | None = None  # per-dimension names for vectors

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.int64)
        if self.log_times is None:
            self.log_times = self.timestamps
        else:
            self.log_times = np.asarray(self.log_times, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.timestamps)


@dataclass
class AlignedEpisode:
    """One episode on a fixed-fps grid, ready to write.

    `features` maps LeRobot feature keys to arrays [T, ...]: images uint8 [T, H, W, 3]
    (upright, see `provenance["image_orientation"]`), vectors float32 [T, D].
    `provenance` carries what validation needs after alignment, e.g.
    `sample_age_ms: {stream: [T] float}`, `header_minus_log_ms: {stream: float}`,
    `filters: {name: frames_dropped}`.
    """

    fps: float
    features: dict[str, np.ndarray]
    task: str
    source: str = ""
    source_episode: str = ""
    names: dict[str, list[str]] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    raw_streams: list[RawStream] | None = None  # kept for raw-stream validation when asked

    @property
    def length(self) -> int:
        return 0 if not self.features else len(next(iter(self.features.values())))

    @property
    def label(self) -> str:
        """Human name used in errors and reports: file plus source episode."""
        return f"{self.source}#{self.source_episode}" if self.source_episode else self.source

    def image_keys(self) -> list[str]:
        return [k for k, v in self.features.items() if v.ndim == 4 and v.dtype == np.uint8]
