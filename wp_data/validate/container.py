"""Container checks on a recording: what its indexes declare against what was read.

Counts per topic against metadata.yaml and the MCAP summary statistics, files metadata.yaml
lists that are missing, a file cut short (see `wp_data.sources.integrity`).
"""
from __future__ import annotations

from pathlib import Path

from wp_data.sources import integrity, recording
from wp_data.validate.findings import Config, Finding, register

COUNT_MISMATCH = register(integrity.COUNT_MISMATCH, "error", "raw",
                          "Messages read differ from the count metadata.yaml or the MCAP statistics declare")
FILE_MISSING = register(integrity.FILE_MISSING, "error", "raw", "A storage file metadata.yaml lists is missing")
TRUNCATED = register(integrity.TRUNCATED, "error", "raw", "The recording file is cut short (no footer)")


def check_container(path: Path, profile, cfg: Config, episode: str | None = None,
                    t0_ns: int | None = None) -> list[Finding]:
    _, problems = recording.scan_counts(path, profile)
    out = []
    for p in problems:
        if cfg.enabled(p.check):
            t = None if p.time_ns is None or t0_ns is None else round((p.time_ns - t0_ns) / 1e9, 6)
            out.append(cfg.finding(p.check, p.message, episode=episode, stream=p.topic, t_start_s=t, t_end_s=t))
    return out
