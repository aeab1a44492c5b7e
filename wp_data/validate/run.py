"""Run every check over a target: a LeRobot dataset folder or raw recordings.

A dataset streams episode by episode (memory: one episode plus per-episode summaries);
recordings get the raw-stream checks first, then, with a profile that maps topics, the
aligned checks on each episode the recording source produces.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from wp_data.errors import UserError
from wp_data.model import AlignedEpisode, SourceError
from wp_data.profile import Profile
from wp_data.sources.lerobot_truth import episode_image_stats, read_fingerprints
from wp_data.validate import camera_sync, chunks, container, episodes, gripper, images
from wp_data.validate.dataset_reader import LeRobotReader, is_lerobot_dataset
from wp_data.validate.evidence import Evidence
from wp_data.validate.findings import CHECKS, Config, Finding
from wp_data.validate.report import Report, build_report

# Raw-stream checks that also run on a dataset's timestamp column / decoded frames.
_ON_DATASETS = {camera_sync.NON_MONOTONIC, camera_sync.FRAME_DROP, camera_sync.FPS_MISMATCH,
                camera_sync.FROZEN_CAMERA, camera_sync.TIMESTAMP_FPS}
_NUMERIC = ("observation.state", "action")


@dataclass
class Validation:
    report: Report
    evidence: Evidence


def validate(target: str | Path, profile: Profile | None = None, horizon: int | None = None,
             progress: bool = True) -> Validation:
    """Validate a LeRobot dataset or a recording; raises UserError when it cannot be read."""
    path = Path(target)
    if not path.exists():
        raise UserError(f"{path}: no such file or directory")
    if is_lerobot_dataset(path):
        return validate_dataset(path, profile, horizon, progress)
    from wp_data.sources.rosbag_reader import is_rosbag2
    if path.is_dir() and not is_rosbag2(path):   # a folder of recordings
        from wp_data.sources import expand_sources
        return validate_recording(expand_sources([str(path)]), profile, horizon, progress, target=path)
    return validate_recording([path], profile, horizon, progress)


def check_episode(ep: AlignedEpisode, label: str, cfg: Config, evidence: Evidence) -> list[Finding]:
    """Every per-episode check on one aligned episode."""
    found = episodes.check_episode_labels(ep, cfg, label)
    found += chunks.check_chunks(ep, cfg, label)
    found += gripper.check_gripper(ep, cfg, label, evidence)
    found += images.check_images(ep, cfg, label, evidence)
    if cfg.enabled(camera_sync.SAMPLE_AGE):
        found += camera_sync.sample_age(ep, cfg, label)
    return found


class _Episodes:
    """Per-episode checks plus what the dataset-wide checks and plots keep."""

    def __init__(self, cfg: Config, evidence: Evidence):
        self.cfg, self.evidence = cfg, evidence
        self.dataset = episodes.DatasetChecks(cfg)
        self.running = {k: images.RunningStats() for k in _NUMERIC}
        self.count = self.frames = 0

    def add(self, ep: AlignedEpisode, label: str) -> list[Finding]:
        self.count += 1
        self.frames += ep.length
        self.dataset.add(ep, label)
        for key, rs in self.running.items():
            if key in ep.features and ep.features[key].ndim == 2:
                rs.add(ep.features[key])
        self.evidence.lengths.append(ep.length)
        if "action" in ep.features and ep.features["action"].ndim == 2:
            self.evidence.add_actions(np.nan_to_num(ep.features["action"]))
            self.evidence.action_names = ep.names.get("action")
        return check_episode(ep, label, self.cfg, self.evidence)

    def finish(self, stats: dict | None) -> list[Finding]:
        found = self.dataset.finish()
        if self.cfg.enabled(images.CONSTANT):
            found += images.constant_dims(self.running, self.cfg)
        if self.cfg.enabled(images.STATS):
            found += images.stats_mismatch(self.running, stats, self.cfg)
        return found


def _ran(scopes: set[str], extra: set[str] = frozenset()) -> set[str]:
    return {c.id for c in CHECKS.values() if c.scope in scopes} | set(extra)


def validate_dataset(path: Path, profile: Profile | None, horizon: int | None,
                     progress: bool = True) -> Validation:
    reader = LeRobotReader(path)
    cfg = Config.from_profile(profile or Profile(), horizon)
    cfg.fps = cfg.fps or reader.fps
    evidence = Evidence()
    eps = _Episodes(cfg, evidence)
    found: list[Finding] = []
    fingerprints, episode_stats = read_fingerprints(path), episode_image_stats(path, reader.info)
    bar = tqdm(reader.episodes(), total=len(reader.plans), unit="ep", desc="validate",
               file=sys.stderr, disable=not progress)
    for item in bar:
        label = str(item.index)
        found += images.video_problems(label, item.length, item.video_frames,
                                       item.decode_errors, cfg)
        found += camera_sync.check_timestamps(item.timestamps, reader.fps, cfg, label)
        whole = not item.decode_errors and all(n == item.length for n in item.video_frames.values())
        if cfg.enabled(images.VIDEO_MISMATCH) and whole:     # else VIDEO_LENGTH_MISMATCH / DECODE say it
            found += images.video_mismatch(item.episode, reader.video_keys, fingerprints,
                                           episode_stats.get(item.index, {}), cfg, label)
        found += eps.add(item.episode, label)
    found += eps.finish(reader.stats)
    notes = ["raw-stream checks (CAMERA_SKEW, CLOCK_OFFSET, FRAME_DUPLICATE, SAMPLE_AGE) "
             "need recordings: a LeRobot dataset keeps no per-stream stamps"]
    if reader.stats is None:
        notes.append("STATS_MISMATCH: the dataset has no meta/stats.json")
    ran = _ran({"episode", "dataset"}, _ON_DATASETS) - {camera_sync.SAMPLE_AGE}
    report = build_report(target=str(path), kind="lerobot", version=reader.version,
                          fps=reader.fps, episodes=eps.count, frames=eps.frames, findings=found,
                          cfg=cfg, ran=ran if eps.count else set(), notes=notes)
    return Validation(report, evidence)


def validate_recording(paths: list[Path], profile: Profile | None, horizon: int | None,
                       progress: bool = True, target: Path | None = None) -> Validation:
    """Raw-stream checks per recording file, then (with a profile) the aligned checks on
    every episode; dataset-wide checks span all files. Episodes are labelled by file."""
    try:
        from wp_data.sources import recording
    except ModuleNotFoundError as e:
        raise UserError(f"{paths[0]}: not a LeRobot dataset (no meta/info.json), and the "
                        f"recording reader is not available ({e.name})") from None
    cfg = Config.from_profile(profile or Profile(), horizon)
    evidence = Evidence()
    eps = _Episodes(cfg, evidence)
    aligned = profile is not None and bool(profile.cameras or profile.state)
    found: list[Finding] = []
    many = len(paths) > 1
    bar = tqdm(paths, unit="file", desc="validate", file=sys.stderr, disable=not progress or not many)
    for path in bar:
        try:
            streams = recording.read_streams(path, profile)
            if not streams:
                raise UserError(f"{path}: no readable streams")
            ids = recording.list_episodes(path, profile) if aligned else []
        except UserError as e:
            if not many:
                raise
            # in a batch, one unreadable file is a finding; the others are still checked
            found.append(cfg.finding(images.DECODE, f"cannot read recording: {e}", episode=path.name))
            continue
        found += camera_sync.check_streams(streams, cfg, evidence, episode=path.name if many else None)
        t0 = min((int(s.timestamps[0]) for s in streams if len(s)), default=None)
        found += container.check_container(path, profile, cfg, episode=path.name if many else None, t0_ns=t0)
        for eid in ids:
            label = (f"{path.name}#{eid}" if eid != "0" else path.name) if many else eid
            try:
                ep = recording.read_episode(path, eid, profile)
            except SourceError as e:
                found.append(cfg.finding(images.DECODE, f"cannot read episode: {e}", episode=label))
                continue
            found += eps.add(ep, label)
    notes, ran = [], _ran({"raw"}) - {camera_sync.SAMPLE_AGE, camera_sync.TIMESTAMP_FPS}
    if aligned:
        found += eps.finish(None)
        ran |= _ran({"episode", "dataset"}) - {images.STATS, images.VIDEO_MISMATCH}
        notes.append("STATS_MISMATCH: recordings have no stats.json")
    else:
        notes.append("aligned checks (gripper, chunks, episodes, images) need a profile that "
                     "maps topics to features; only the raw-stream checks ran")
    first = paths[0]
    report = build_report(target=str(target or first), kind="recording",
                          version=first.suffix or "ros2 bag", fps=cfg.fps, episodes=eps.count,
                          frames=eps.frames, findings=found, cfg=cfg, ran=ran, notes=notes)
    return Validation(report, evidence)


# about what a report needs on disk (report.html embeds plots and thumbnails)
REPORT_BYTES = {"json": 2 << 20, "html": 16 << 20}


def validate_to_files(target: str | Path, profile: str | Path | None = None, json: str | Path | None = None,
                      html: str | Path | None = None, horizon: int | None = None, progress: bool = True,
                      fail_on: str | None = None) -> Validation:
    """What `wp-data validate` does: `validate` with the profile read from its YAML file,
    then report.json and the self-contained report.html written where asked. With
    `fail_on` (error / warning), a finding at that severity raises UserError (exit 1)
    after the reports are written: a pipeline's gate."""
    from wp_data.profile import load_profile
    from wp_data.validate.findings import SEVERITY_RANK
    from wp_data.validate.report import reaches, write_json
    from wp_data.outputs import check_writable
    if horizon is not None and horizon < 1:
        raise UserError(f"--horizon must be >= 1, got {horizon}")
    for path, need in ((json, REPORT_BYTES["json"]), (html, REPORT_BYTES["html"])):
        if path:   # a read-only or full disk fails now, not after the work
            check_writable(Path(path).resolve().parent, need)
    result = validate(target, load_profile(profile) if profile else None, horizon, progress=progress)
    if json:
        write_json(result.report, json)
    if html:
        from wp_data.validate.html import write_html
        write_html(result, html)
    if fail_on and reaches(result.report, fail_on):
        failed = sorted({f.check for f in result.report.findings
                         if SEVERITY_RANK[f.severity] >= SEVERITY_RANK[fail_on]})
        raise UserError(f"{target}: findings at {fail_on} or above: {', '.join(failed)}", exit_code=1)
    return result
