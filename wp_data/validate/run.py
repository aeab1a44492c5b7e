"""Run every check over a target: a LeRobot dataset folder or raw recordings.

A dataset streams episode by episode (memory: one episode plus per-episode summaries);
recordings get the raw-stream checks first, then, with a profile that maps topics, the
aligned checks on each episode the recording source produces.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from wp_data.core.errors import UserError
from wp_data.core.executor import Executor, PerWorker
from wp_data.core.episode import AlignedEpisode, SourceError
from wp_data.core.profile import Profile
from wp_data.lerobot.fingerprints import episode_image_stats, read_fingerprints
# importing a check module registers its checks; the runner calls what is registered
from wp_data.validate import (camera_sync, chunks, consistency, container, episodes, gripper,  # noqa: F401
                              images, quality)
from wp_data.validate.camera_latency import CAMERA_LATENCY, LatencyCheck
from wp_data.lerobot.open import Verification, open_dataset, verify_dataset
from wp_data.lerobot.reader import DatasetReader, is_dataset
from wp_data.validate.evidence import Evidence
from wp_data.validate.findings import CHECKS, Config, DatasetRun, Finding, registered
from wp_data.validate.report import Report, Sample, build_report

# Raw-stream checks that also run on a dataset's timestamp column / decoded frames.
_ON_DATASETS = {camera_sync.NON_MONOTONIC, camera_sync.FRAME_DROP, camera_sync.FPS_MISMATCH,
                camera_sync.FROZEN_CAMERA, camera_sync.TIMESTAMP_FPS}
_NUMERIC = ("observation.state", "action")


@dataclass
class Validation:
    report: Report
    evidence: Evidence


@dataclass
class RunOptions:
    """How much to validate and what to compare with, beyond the profile's thresholds."""
    sample: int | None = None            # validate a seeded random subset of this many episodes
    seed: int = 0
    baseline: dict | None = None         # a previous report's `stats` (DRIFT)
    baseline_name: str | None = None
    partial: Callable[[Report], None] | None = None   # gets the report so far as episodes finish
    partial_every_s: float = 1.0          # after the first `partial_always` episodes
    partial_always: int = 10
    executor: Executor = Executor()       # where episodes (files) are checked: here, or Ray workers
    _last: float = field(default=-1e9, repr=False)
    _ticks: int = field(default=0, repr=False)

    def choose(self, labels: list) -> tuple[list, Sample | None]:
        """A seeded random subset of `labels` (dataset episode plans or recording files), in order."""
        if self.sample is None:
            return labels, None
        if self.sample < 1:
            raise UserError(f"--sample must be >= 1, got {self.sample}")
        if self.sample >= len(labels):
            return labels, None
        rng = np.random.default_rng(self.seed)
        chosen = [labels[i] for i in sorted(rng.choice(len(labels), self.sample, replace=False))]
        return chosen, Sample(episodes=len(chosen), of=len(labels), seed=self.seed,
                              chosen=[str(getattr(c, "index", getattr(c, "name", c))) for c in chosen])

    def tick(self, snapshot: Callable[[], Report], first: bool = False) -> None:
        """Hand the report so far to `partial`: after each of the first episodes, then at
        most every `partial_every_s` (a run that dies loses at most that much work)."""
        now = time.monotonic()
        self._ticks += 1
        if self.partial and (first or self._ticks <= self.partial_always + 1
                             or now - self._last >= self.partial_every_s):
            self._last = now
            self.partial(snapshot())


def validate(target: str | Path, profile: Profile | None = None, horizon: int | None = None,
             progress: bool = True, options: RunOptions | None = None) -> Validation:
    """Validate a LeRobot dataset or a recording; raises UserError when it cannot be read."""
    path = Path(target)
    opts = options or RunOptions()
    if not path.exists():
        raise UserError(f"{path}: no such file or directory")
    if is_dataset(path):
        return validate_dataset(path, profile, horizon, progress, opts)
    from wp_data.sources.rosbag_reader import is_rosbag2
    if path.is_dir() and not is_rosbag2(path):   # a folder of recordings
        from wp_data.sources import expand_sources
        return validate_recording(expand_sources([str(path)]), profile, horizon, progress, target=path,
                                  options=opts)
    return validate_recording([path], profile, horizon, progress, options=opts)


def check_episode(ep: AlignedEpisode, label: str, cfg: Config, evidence: Evidence) -> list[Finding]:
    """Every registered per-episode check on one aligned episode."""
    found: list[Finding] = []
    for c in registered("episode"):
        if c.check is None or cfg.enabled(c.check):
            found += c.run(ep, cfg, label, evidence)
    return found


class _Episodes:
    """Per-episode checks plus what the dataset-wide checks and plots keep."""

    def __init__(self, cfg: Config, evidence: Evidence):
        self.cfg, self.evidence = cfg, evidence
        self.wide = [(c, c.run(cfg)) for c in registered("dataset")]   # the dataset-wide checks
        self.running = {k: images.RunningStats() for k in _NUMERIC}
        self.count = self.frames = 0

    def add(self, ep: AlignedEpisode, label: str) -> list[Finding]:
        self.keep(ep, label)
        return check_episode(ep, label, self.cfg, self.evidence)

    def keep(self, ep: AlignedEpisode, label: str) -> None:
        """What the dataset-wide checks and the plots need from one episode."""
        self.count += 1
        self.frames += ep.length
        for _, check in self.wide:
            check.add(ep, label)
        for key, rs in self.running.items():
            if key in ep.features and ep.features[key].ndim == 2:
                rs.add(ep.features[key])
        self.evidence.lengths.append(ep.length)
        if "action" in ep.features and ep.features["action"].ndim == 2:
            self.evidence.add_actions(np.nan_to_num(ep.features["action"]))
            self.evidence.action_names = ep.names.get("action")

    def finish(self, stats: dict | None, opts: "RunOptions") -> list[Finding]:
        """Every dataset-wide check's findings; `stats`: the dataset's stats.json, if any."""
        run = DatasetRun(self.running, self.stats(), stats, opts.baseline, opts.baseline_name)
        found: list[Finding] = []
        for c, check in self.wide:
            if c.check is None or self.cfg.enabled(c.check):
                found += check.finish(run)
        return found

    def stats(self) -> dict:
        """report.json's `stats`: per feature over frames, episode_length over episodes."""
        out = {k: rs for k, rs in self.running.items() if rs.mean is not None}
        lengths = images.RunningStats()
        if self.evidence.lengths:
            lengths.add(np.asarray(self.evidence.lengths, float)[:, None])
            out["episode_length"] = lengths
        return {k: dict(n=rs.n, mean=rs.mean.tolist(), std=rs.std.tolist(), min=rs.min.tolist(),
                        max=rs.max.tolist()) for k, rs in out.items()}

    def not_run(self, opts: "RunOptions") -> dict[str, str]:
        """Checks that cannot run with this configuration, and why (for the report's notes)."""
        out = quality.not_run(self.cfg) | gripper.not_run(self.cfg)
        if opts.baseline is None:
            out[consistency.DRIFT] = "DRIFT: no --baseline report to compare with"
        return out


def _not_judged(evidence: Evidence, *more: dict[str, dict[str, str]]) -> dict[str, dict[str, str]]:
    """check -> {episode or stream: why it could not be judged}: what the episode checks said
    (the episodes past the evidence's cap counted under "more"), then `more`."""
    out = {c: dict(v) for c, v in evidence.not_judged.items()}
    for c, n in evidence.not_judged_more.items():
        out.setdefault(c, {})["more"] = f"{n} more episode(s) not judged (not named)"
    for m in more:
        for c, v in m.items():
            out.setdefault(c, {}).update(v)
    return out


def _ran(scopes: set[str], extra: set[str] = frozenset()) -> set[str]:
    return {c.id for c in CHECKS.values() if c.scope in scopes} | set(extra)


def episode_findings(item, reader: DatasetReader, cfg: Config, fingerprints: dict, episode_stats: dict,
                     evidence: Evidence) -> list[Finding]:
    """Every per-episode check on one dataset episode (wherever the executor runs it)."""
    label = str(item.index)
    found = images.video_problems(label, item.length, item.video_frames, item.decode_errors, cfg)
    found += camera_sync.check_timestamps(item.timestamps, reader.fps, cfg, label)
    whole = not item.decode_errors and all(n == item.length for n in item.video_frames.values())
    if cfg.enabled(images.VIDEO_MISMATCH) and whole:     # else VIDEO_LENGTH_MISMATCH / DECODE say it
        found += images.video_mismatch(item.episode, reader.video_keys, fingerprints,
                                       episode_stats.get(item.index, {}), cfg, label)
    return found + check_episode(item.episode, label, cfg, evidence)


def validate_dataset(path: Path, profile: Profile | None, horizon: int | None,
                     progress: bool = True, options: RunOptions | None = None) -> Validation:
    opts = options or RunOptions()
    reader = open_dataset(path, verify=False)      # verified below, on the episodes validated: findings
    plans, sample = opts.choose([reader.meta(e) for e in reader.episodes])
    verified = verify_dataset(reader, [m.index for m in plans])
    # the dataset's own conventions where the profile is silent
    cfg = Config.for_dataset(reader.info, profile, horizon, needs=gripper.NEEDS)
    cfg.fps = cfg.fps or reader.fps
    if shape := (reader.info.get("features", {}).get("action") or {}).get("shape"):
        cfg.action_dim = int(shape[0])                  # ACTION_DIM_MISMATCH: what the dataset declares
    evidence = Evidence()
    eps = _Episodes(cfg, evidence)
    found: list[Finding] = []
    fingerprints, episode_stats = read_fingerprints(path), episode_image_stats(path, reader.info)
    notes = ["raw-stream checks (CAMERA_SKEW, CAMERA_LATENCY, CLOCK_OFFSET, FRAME_DUPLICATE, SAMPLE_AGE) "
             "need recordings: a LeRobot dataset keeps no per-stream stamps"]
    if reader.stats is None:
        notes.append("STATS_MISMATCH: the dataset has no meta/stats.json")
    skipped = eps.not_run(opts) | cfg.not_judged
    notes += cfg.notes + [f"open_dataset {line}" for line in verified.summary()]
    if sample:
        notes.append(f"--sample: {sample.episodes} of {sample.of} episodes (seed {sample.seed}); "
                     "dataset-wide checks see only those")
        skipped[images.STATS] = "STATS_MISMATCH: stats.json covers every episode, not the sample"
    notes += list(skipped.values())
    ran = _ran({"episode", "dataset"}, _ON_DATASETS) - {camera_sync.SAMPLE_AGE} - set(skipped)

    def snapshot(complete: bool = False) -> Report:
        return build_report(target=str(path), kind="lerobot", version=reader.version,
                            fps=reader.fps, episodes=eps.count, frames=eps.frames, findings=found,
                            cfg=cfg, ran=ran if eps.count else set(), notes=notes, complete=complete,
                            stats=eps.stats(), sample=sample, baseline=opts.baseline_name,
                            not_judged=_not_judged(evidence, {c: {"dataset": why}
                                                              for c, why in cfg.not_judged.items()}))

    opts.tick(snapshot, first=True)
    # per-episode checks wherever the executor runs them (here with this reader), merged here in episode order
    parts = opts.executor.map(_episode_part, [(m.index, cfg, fingerprints, episode_stats) for m in plans],
                              worker=PerWorker(_dataset_reader, (str(path),), here=reader))
    bar = tqdm(parts, total=len(plans), unit="ep", desc="validate", file=sys.stderr,
               disable=not progress)
    for ep_found, item, ep_evidence in bar:
        eps.keep(item.episode, str(item.index))
        evidence.merge(ep_evidence)
        found += ep_found
        opts.tick(snapshot)
    reader.close()
    found = with_verified(found, verified, cfg)
    # STATS_MISMATCH holds the dataset's stats.json to all its episodes, not a sample
    found += eps.finish(None if sample else reader.stats, opts)
    return Validation(snapshot(complete=True), evidence)


def with_verified(found: list[Finding], verified: Verification, cfg: Config) -> list[Finding]:
    """open_dataset's fingerprint problems (a swap names the camera whose frames a video holds)
    as VIDEO_MISMATCH, in place of the first/last-frame check's finding of that video. Its
    other checks are validate's own: shapes DECODE_ERROR, finite ACTION_NAN, STATS_MISMATCH."""
    if not cfg.enabled(images.VIDEO_MISMATCH):
        return found
    mine = [cfg.finding(images.VIDEO_MISMATCH, f"frame {p.frame}: {p.message}" if p.frame is not None else p.message,
                        episode=str(p.episode), stream=p.feature,
                        **({} if p.frame is None else dict(frame_start=p.frame, frame_end=p.frame)))
            for p in verified.problems if p.check == "fingerprints"]
    said = {(f.episode, f.stream) for f in mine}
    return [f for f in found if not (f.check == images.VIDEO_MISMATCH and (f.episode, f.stream) in said)] + mine


UNREADABLE = "cannot read recording: "     # a batch's file that could not be read at all


def _unreadable(found: list[Finding]) -> bool:
    return len(found) == 1 and found[0].check == images.DECODE and found[0].message.startswith(UNREADABLE)


def recording_findings(path: Path, profile: Profile | None, cfg: Config, evidence: Evidence, many: bool,
                       keep, latency: LatencyCheck | None) -> list[Finding]:
    """Raw-stream checks on one recording file, then the per-episode checks on each of its
    episodes; `keep(ep, label)` takes each episode for the dataset-wide checks, `latency`
    pools the file's camera motion for CAMERA_LATENCY (judged over all files)."""
    from wp_data.sources import recording
    aligned = profile is not None and bool(profile.cameras or profile.state)
    try:
        streams = recording.read_streams(path, profile)
        if not streams:
            raise UserError(f"{path}: no readable streams")
        ids = recording.list_episodes(path, profile) if aligned else []
    except UserError as e:
        if not many:
            raise
        # in a batch, one unreadable file is a finding; the others are still checked
        return [cfg.finding(images.DECODE, f"{UNREADABLE}{e}", episode=path.name)]
    found = camera_sync.check_streams(streams, cfg, evidence, episode=path.name if many else None)
    t0 = min((int(s.timestamps[0]) for s in streams if len(s)), default=None)
    found += container.check_container(path, profile, cfg, episode=path.name if many else None, t0_ns=t0)
    if latency:
        latency.add(streams, path.name if many else None)
    for eid in ids:
        label = (f"{path.name}#{eid}" if eid != "0" else path.name) if many else eid
        try:
            ep = recording.read_episode(path, eid, profile)
        except SourceError as e:
            found.append(cfg.finding(images.DECODE, f"cannot read episode: {e}", episode=label))
            continue
        keep(ep, label)
        found += check_episode(ep, label, cfg, evidence)
    return found


def validate_recording(paths: list[Path], profile: Profile | None, horizon: int | None,
                       progress: bool = True, target: Path | None = None,
                       options: RunOptions | None = None) -> Validation:
    """Raw-stream checks per recording file, then (with a profile) the aligned checks on
    every episode; dataset-wide checks span all files. Episodes are labelled by file."""
    opts = options or RunOptions()
    cfg = Config.from_profile(profile or Profile(), horizon)
    evidence = Evidence()
    eps = _Episodes(cfg, evidence)
    aligned = profile is not None and bool(profile.cameras or profile.state)
    found: list[Finding] = []
    many = len(paths) > 1
    first = paths[0]
    paths, sample = opts.choose(list(paths))
    notes, ran = [], _ran({"raw"}) - {camera_sync.SAMPLE_AGE, camera_sync.TIMESTAMP_FPS}
    not_judged: dict[str, dict[str, str]] = {}
    if sample:
        notes.append(f"--sample: {sample.episodes} of {sample.of} recording files (seed {sample.seed})")
    if aligned:
        skipped = eps.not_run(opts)
        ran |= _ran({"episode", "dataset"}) - {images.STATS, images.VIDEO_MISMATCH} - set(skipped)
        notes += ["STATS_MISMATCH: recordings have no stats.json"] + list(skipped.values())
    else:
        notes.append("aligned checks (gripper, chunks, episodes, images) need a profile that "
                     "maps topics to features; only the raw-stream checks ran")

    def snapshot(complete: bool = False) -> Report:
        return build_report(target=str(target or first), kind="recording",
                            version=first.suffix or "ros2 bag", fps=cfg.fps, episodes=eps.count,
                            frames=eps.frames, findings=found, cfg=cfg, ran=ran, notes=notes,
                            complete=complete, stats=eps.stats(), sample=sample,
                            baseline=opts.baseline_name, not_judged=_not_judged(evidence, not_judged))

    opts.tick(snapshot, first=True)
    latency = LatencyCheck(cfg, evidence) if cfg.enabled(CAMERA_LATENCY) else None
    # one file per item wherever the executor runs it, merged here in file order
    parts = opts.executor.map(_file_part, [(p, profile, cfg, many) for p in paths])
    bar = tqdm(parts, total=len(paths), unit="file", desc="validate", file=sys.stderr,
               disable=not progress or not many)
    unreadable = []
    for file_found, kept, file_evidence, file_latency in bar:
        if _unreadable(file_found):
            unreadable.append(file_found[0])
        for ep, label in kept:
            eps.keep(ep, label)
        evidence.merge(file_evidence)
        if latency and file_latency:
            latency.merge(file_latency)
        found += file_found
        opts.tick(snapshot)
    if paths and len(unreadable) == len(paths):   # bad input (exit 2), not a finding (exit 1)
        raise UserError(f"{target or first}: no recording could be read: " + "; ".join(
            f"{f.episode}: {f.message[len(UNREADABLE):]}" for f in unreadable[:3])
            + (f"; and {len(unreadable) - 3} more" if len(unreadable) > 3 else ""))
    if latency:
        found += latency.finish()
        notes += [f"CAMERA_LATENCY {cam}: {why}" for cam, why in latency.not_judged.items()]
        if latency.not_judged:
            not_judged[CAMERA_LATENCY] = dict(latency.not_judged)
    if aligned:
        found += eps.finish(None, opts)
    return Validation(snapshot(complete=True), evidence)


# about what a report needs on disk (report.html embeds plots and thumbnails)
REPORT_BYTES = {"json": 2 << 20, "html": 16 << 20}
# what our own earlier reports start with: a rerun replaces those, never a user's file
REPORT_MARKS = {"json": b'"format": "wp_data.validate.report/1"', "html": b"<title>wp-data validate: "}


def validate_to_files(target: str | Path, profile: str | Path | None = None, json: str | Path | None = None,
                      html: str | Path | None = None, horizon: int | None = None, progress: bool = True,
                      fail_on: str | None = None, sample: int | None = None, seed: int = 0,
                      baseline: str | Path | None = None, executor: Executor = Executor()) -> Validation:
    """What `wp-data validate` does: `validate` with the profile read from its YAML file,
    then report.json and the self-contained report.html written where asked. report.json
    is rewritten (atomically) as episodes finish, with `complete: false`, so a run that
    dies halfway leaves valid JSON with the findings so far. With
    `fail_on` (error / warning), a finding at that severity raises UserError (exit 1)
    after the reports are written: a pipeline's gate."""
    from wp_data.core.profile import load_profile
    from wp_data.validate.findings import SEVERITY_RANK
    from wp_data.validate.report import reaches, write_json
    from wp_data.core.outputs import check_file_output
    if horizon is not None and horizon < 1:
        raise UserError(f"--horizon must be >= 1, got {horizon}")
    inputs = [p for p in (target, profile, baseline) if p]
    if json and html and Path(json).resolve() == Path(html).resolve():
        raise UserError(f"{json}: named by both --json and --html; give each report its own file")
    for path, need, mark in ((json, REPORT_BYTES["json"], REPORT_MARKS["json"]),
                             (html, REPORT_BYTES["html"], REPORT_MARKS["html"])):
        if path:   # never an input or a user's file; a read-only or full disk fails now, not after the work
            check_file_output(path, "validate", inputs, need_bytes=need, mark=mark, can_overwrite=False)
    fresh = bool(json) and not Path(json).exists()
    written = []

    def partial(report: Report) -> None:
        if report.episodes or fresh:   # an earlier report is replaced once there is something to say
            write_json(report, json)
            written.append(report.episodes)

    opts = RunOptions(sample=sample, seed=seed,
                      baseline=consistency.read_baseline(baseline) if baseline else None,
                      baseline_name=str(baseline) if baseline else None, partial=partial if json else None,
                      executor=executor)
    try:
        result = validate(target, load_profile(profile) if profile else None, horizon, progress=progress,
                          options=opts)
    except UserError:
        if fresh and written and not any(written):   # refused before any episode: no report, the error says it
            Path(json).unlink(missing_ok=True)       # (only the file this run made)
        raise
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


# Per-episode (per-file) checks wherever the executor runs them, the dataset-wide ones on the
# driver, which gets each episode without its frames and the plots' evidence to merge in order

class _AllTraces(Evidence):
    """A worker's evidence keeps every gripper trace: the driver's merge applies the cap, in order."""

    def add_gripper(self, episode, fps, command, state, flagged):
        self.gripper.append((episode, fps, command.astype(np.float32), state.astype(np.float32), flagged))


def _without_frames(ep):
    """The dataset-wide checks read vectors, lengths and tasks: frames become [T, 0]."""
    kept = {k: (np.empty((len(v), 0), np.uint8) if k in ep.image_keys() else v) for k, v in ep.features.items()}
    return AlignedEpisode(ep.fps, kept, ep.task, ep.source, ep.source_episode, ep.names, ep.provenance)


def _dataset_reader(root: str) -> DatasetReader:
    return open_dataset(root, verify=False)      # the driver verified it


def _episode_part(reader: DatasetReader, index: int, cfg, fingerprints: dict, episode_stats: dict):
    """One dataset episode: its findings, itself without frames, the evidence it added."""
    item, evidence = reader.episode(index), _AllTraces()
    found = episode_findings(item, reader, cfg, fingerprints, episode_stats, evidence)
    item.episode = _without_frames(item.episode)
    return found, item, evidence


def _file_part(path, profile, cfg, many: bool):
    """One recording file: its findings, its episodes without frames, the evidence it added,
    its camera-latency fits (pooled by the driver)."""
    kept, evidence = [], _AllTraces()
    latency = LatencyCheck(cfg, evidence) if cfg.enabled(CAMERA_LATENCY) else None
    found = recording_findings(path, profile, cfg, evidence, many, lambda ep, label: kept.append(
        (_without_frames(ep), label)), latency)
    return found, kept, evidence, latency
