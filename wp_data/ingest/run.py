"""Ingest: sources -> filters -> LeRobot v3.0 dataset, per-episode parallel and resumable.

Each (source, episode) is a job; runs of consecutive jobs form segments. A worker reads
a segment's episodes, runs the filters and writes them as one staged dataset (see
`dataset_writer`) plus a JSON record; a rerun with the same arguments skips segments whose
record exists, so an interrupted ingest finishes where it stopped and gives the same
dataset. Bad input quarantines that episode (or that whole
source) with a message naming file, key/topic, episode and time; timestamps going backwards
and truncated recordings follow the profile's `timestamps.non_monotonic` and `salvage`
(what was repaired is in each episode's `repairs`); `--strict` turns any
quarantine into exit 2 without touching the output. The output appears only at the end,
by rename, with `ingest_report.json` inside: per episode and stream the alignment's sample
ages (`alignment`, see `wp_data.sources.align.alignment_report`), and a warning for each observation
stream that used a sample stamped after its frame.
"""
from __future__ import annotations

import hashlib
import json
import math
import re
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

from wp_data.core import outputs
from wp_data.sources.align import alignment_report, lookahead_warnings
from wp_data.lerobot import writer as dataset_writer
from wp_data.core.errors import UserError, check_range
from wp_data.core.executor import Executor, prefetch
from wp_data.ingest.filters import apply_filters, task_selected
from wp_data.core.profile import Profile, load_profile
from wp_data.sources import expand_sources, source_for

REPORT_VERSION = 1
COMMAND = "ingest"


@dataclass(frozen=True)
class Job:
    index: int
    source: str
    episode: str


def _fingerprint(sources: list[Path], profile: Profile, options: dict) -> str:
    h = hashlib.sha256()
    for s in sources:
        st = s.stat()
        h.update(f"{s}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    h.update(profile.model_dump_json(by_alias=True).encode())
    h.update(json.dumps(options, sort_keys=True).encode())
    return h.hexdigest()


def read_job(job: Job, profile: Profile):
    """Read and filter one episode: (episode or None, its report record)."""
    record = {"source": job.source, "source_episode": job.episode}
    try:
        ep = source_for(Path(job.source), profile.format).read_episode(Path(job.source), job.episode, profile)
        record.update(task=ep.task, frames_in=ep.length)
        if alignment := alignment_report(ep):   # per stream: policy, sample age, repeated frames
            record["alignment"] = alignment
        if repairs := ep.provenance.get("repairs"):   # the profile's timestamps policy acted
            record["repairs"] = repairs
        if not task_selected(ep.task, profile.filters):
            record.update(status="filtered", reason=f"task {ep.task!r} not selected")
            return None, record
        ep, dropped = apply_filters(ep, profile.filters)
        record.update(frames_kept=ep.length, dropped=dropped)
        if ep.length == 0:
            raise UserError(f"{ep.label}: no frames left after filters {dropped}")
        return ep, record
    except UserError as e:
        record.update(status="quarantined", reason=str(e))
        return None, record


def declared_conventions(profile: Profile, profile_path) -> dict | None:
    """The `wp_data` block (see `wp_data.lerobot.conventions`) the profile declares: a recording
    profile all its conventions (defaults are its meaning) and its gripper, where the aligner puts
    it (`gripper` in state and action, scaled); another profile the conventions it sets. None
    without a profile: a pass-through keeps the source's block (or its robot_type's)."""
    if profile_path is None:
        return None
    recording = bool(profile.cameras or profile.state)
    conv = profile.conventions.model_dump() if recording else {
        k: getattr(profile.conventions, k) for k in profile.conventions.model_fields_set}
    block: dict = {"conventions": conv, "from": f"profile {profile_path}"}
    if recording:
        g, a, block["gripper"] = profile.gripper, profile.action, {}
        if g is not None:
            opened, closed = {"unit": (0.0, 1.0), "signed": (-1.0, 1.0)}.get(g.normalize, (g.open, g.closed))
            block["gripper"]["state"] = dict(feature="observation.state", index=-1, name="gripper",
                                             open=opened, closed=closed)
        if a is not None and (a.gripper_topic or (a.source != "command" and g is not None)):
            opened, closed = {"unit": (0.0, 1.0), "signed": (-1.0, 1.0)}[conv["gripper_action"]]
            block["gripper"]["command"] = dict(feature="action", index=-1, name="gripper", open=opened, closed=closed)
    return block


def run_segment(name: str, jobs: list[Job], profile: Profile, staging: Path, use_videos: bool,
                encoder: dict | None = None, conventions: dict | None = None) -> list[dict]:
    """Read, filter and write a run of consecutive jobs as one staged segment, then record it."""
    writer = dataset_writer.SegmentWriter(staging / name, use_videos, profile.robot_type, encoder, conventions)
    records = []
    # one episode read ahead in a thread while this one is written: JPEG decoding and video
    # encoding both release the GIL, so reading hides behind the encoder
    for ep, record in prefetch(lambda job: read_job(job, profile), jobs, ahead=1):
        _write(writer, ep, record, name)
        records.append(record)
        del ep   # two episodes in memory at most
    written = writer.close()
    outputs.write_json(staging / f"{name}.json", {"records": records, "features": writer.features if written else None})
    return records


def _write(writer: dataset_writer.SegmentWriter, ep, record: dict, name: str) -> None:
    if ep is not None:
        try:
            writer.add(ep)
            record.update(status="written", segment=name)
        except UserError as e:
            record.update(status="quarantined", reason=str(e))


def _list_jobs(sources: list[Path], profile: Profile) -> tuple[list[Job], list[dict]]:
    jobs, broken = [], []
    for src in sources:
        try:
            episodes = source_for(src, profile.format).list_episodes(src, profile)
        except UserError as e:
            broken.append({"source": str(src), "source_episode": "*", "status": "quarantined", "reason": str(e)})
            continue
        start = len(jobs)
        jobs += [Job(start + i, str(src), ep) for i, ep in enumerate(episodes)]
    return jobs, broken


def container_warnings(sources: list[Path], profile: Profile) -> list[str]:
    """What a ROS 2 bag's metadata.yaml declares against what it holds (message counts per
    topic), as validate's RECORDING_COUNT_MISMATCH: the episodes are read from the storage,
    so a lying index is a warning, not a quarantine."""
    from wp_data.sources import integrity, recording
    from wp_data.sources.rosbag_reader import is_rosbag2
    out = []
    for src in sources:
        if not is_rosbag2(src):
            continue
        try:
            _, problems = recording.scan_counts(src, profile)
        except UserError:    # an unreadable bag is quarantined by its episodes
            continue
        out += [f"{src}: {p.topic}: {p.message} ({p.check})" for p in problems if p.check == integrity.COUNT_MISMATCH]
    return out


def camera_warnings(sources: list[Path], profile: Profile) -> list[str]:
    """A profile without cameras over recordings that hold image topics: a dataset with no
    images is rarely what was meant (a starter profile leaves out the cameras it cannot
    read, saying so), so each such recording is named with its image topics."""
    if profile.cameras or profile.depth.cameras:
        return []
    from wp_data.sources import messages, recording
    topics: dict[str, None] = {}
    files = []
    for src in sources:
        if not recording.detect(src):
            continue
        try:
            with recording.open_recording(src, profile) as rec:
                images = [t.topic for t in rec.topics() if messages.image_like(t.msgtype, t.topic)]
        except UserError:    # an unreadable recording is quarantined by its episodes
            continue
        if images:
            topics.update(dict.fromkeys(images))
            files.append(str(src))
    if not files:
        return []
    named = ", ".join(files[:3]) + (f" and {len(files) - 3} more" if len(files) > 3 else "")
    return [f"the profile has no cameras, but {len(files)} recording(s) have image topics ({', '.join(topics)}): "
            f"{named}; the dataset has no images (list them under cameras:)"]


def _check_segments(segments: list[tuple[str, dict]], records: list[dict]) -> None:
    """Segments written in parallel must share the first segment's features."""
    reference = next((seg["features"] for _, seg in segments if seg["features"]), None)
    for name, seg in segments:
        if seg["features"] and seg["features"] != reference:
            for r in records:
                if r.get("segment") == name and r["status"] == "written":
                    r.update(status="quarantined",
                             reason=f"{r['source']}#{r['source_episode']}: features differ from the first "
                                    f"segment's: {seg['features']} vs {reference}")


def grouped_reasons(quarantined: list[dict]) -> list[str]:
    """One line per distinct reason, naming the files it hit, not one line per file."""
    groups: dict[str, list[str]] = {}
    for q in quarantined:
        m = re.match(r"file ([^,]+), (.*)", q["reason"], re.S)
        reason, where = (m.group(2), m.group(1)) if m else (q["reason"], "")
        groups.setdefault(reason, []).append(where)
    lines = []
    for reason, hits in groups.items():
        files = list(dict.fromkeys(f for f in hits if f))
        names = ", ".join(files[:5]) + (f" and {len(files) - 5} more" if len(files) > 5 else "")
        lines.append(f"{len(hits)} episode(s) in {len(files)} file(s) ({names}): {reason}" if files else reason)
    return lines


def ingest(sources: list[str], out: str | Path, profile_path: str | Path | None = None,
           repo_id: str = "local/dataset", strict: bool = False, use_videos: bool | None = None,
           progress: bool = True, segment_size: int | None = None, overwrite: bool = False,
           encoder: dict | None = None, executor: Executor = Executor()) -> dict:
    """Ingest `sources` into a LeRobot v3.0 dataset at `out`; returns the ingest report.

    `executor` runs the segments (`workers` at a time, this process one of them, or on Ray).

    `encoder`: video encoder settings (vcodec, preset, crf, g; see `dataset_writer.video_encoder`),
    LeRobot's defaults where absent.

    `out` follows the output rule (`wp_data.core.outputs`): absent, empty, or an earlier ingest's
    output (replaced on success), and never an input or a folder holding one.
    """
    if segment_size is not None:
        check_range("segment size", segment_size, 1)
    profile = load_profile(profile_path)
    use_videos = profile.video if use_videos is None else use_videos
    paths = expand_sources(sources)
    encoder = {k: v for k, v in (encoder or {}).items() if v is not None}
    dataset_writer.video_encoder(encoder)   # bad settings fail here, not in a worker
    # AV1 video is a small fraction of raw frames; a tenth of the sources is a generous floor
    need = sum(_size(p) for p in paths) // 10
    # a folder named as a source is an input as a whole: an --out inside it would be ingested next time
    folders = [Path(s) for s in sources if Path(s).is_dir()]
    with outputs.claim_output(out, COMMAND, inputs=[*paths, *folders], overwrite=overwrite, need_bytes=need) as out:
        staging = dataset_writer.staging_dir(out)
        # a refusal removes the staging (the rerun must change something); a crash or an
        # interrupt keeps it, and says so, since the same command resumes from it
        with outputs.scratch(staging, resumable=True):
            try:
                return _ingest(paths, out, staging, profile, profile_path, repo_id, executor, strict, use_videos,
                               progress, segment_size, encoder)
            except OSError as e:   # disk full, read-only: the staging is useless, the output untouched
                raise UserError(f"{out}: {e.strerror or e}: {e.filename or ''}".rstrip(": ")) from None


def _size(path: Path) -> int:
    return path.stat().st_size if path.is_file() else sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _ingest(paths: list[Path], out: Path, staging: Path, profile: Profile, profile_path, repo_id: str, ex: Executor,
            strict: bool, use_videos: bool, progress: bool, segment_size: int | None, encoder: dict) -> dict:
    from tqdm import tqdm

    jobs, broken = _list_jobs(paths, profile)
    warnings = container_warnings(paths, profile) + camera_warnings(paths, profile)
    selected = profile.filters.select.episodes
    skipped = [{"source": j.source, "source_episode": j.episode, "status": "filtered",
                "reason": "episode index not selected"} for j in jobs if selected is not None and j.index not in selected]
    jobs = [j for j in jobs if selected is None or j.index in selected]
    # Segments are fixed by the job list alone (not by --workers), so a resumed run stages
    # exactly the same ones. Auto: about 8 segments, so workers share the load, at most 16
    # episodes each (lerobot's metadata load per segment costs a second or two to merge).
    segment_size = segment_size or min(16, max(1, math.ceil(len(jobs) / 8)))
    fingerprint = _fingerprint(paths, profile, {"use_videos": use_videos, "repo_id": repo_id,
                                                 "segment_size": segment_size, "encoder": encoder})
    stamp = staging / "fingerprint.txt"
    if staging.exists() and (not stamp.exists() or stamp.read_text() != fingerprint):
        shutil.rmtree(staging)  # inputs or settings changed: an old partial run is not ours
    staging.mkdir(parents=True, exist_ok=True)
    stamp.write_text(fingerprint)
    segments = {f"segment_{i // segment_size:06d}": jobs[i:i + segment_size] for i in range(0, len(jobs), segment_size)}
    done: dict[str, dict] = {}
    for name in segments:
        rec = staging / f"{name}.json"
        if rec.exists():
            seg = json.loads(rec.read_text())
            if seg["features"] is None or (staging / name / "meta" / "info.json").exists():
                done[name] = seg
    todo = [n for n in segments if n not in done]
    bar = tqdm(total=len(jobs), initial=sum(len(segments[n]) for n in done), desc="ingest", unit="ep",
               disable=not progress, file=sys.stderr)
    # The parent is one of the workers: it starts writing at once, while the pool's processes
    # start (seconds: forkserver, no fork of a threaded parent, preloads lerobot once for all)
    conventions = declared_conventions(profile, profile_path)   # written into the dataset's meta/info.json
    tasks = [(n, segments[n], profile, staging, use_videos, encoder, conventions) for n in todo]
    # the bar moves as each segment ends, wherever it ran; results are taken in order
    for _ in ex.map(run_segment, tasks, start="forkserver", parent_works=True,
                    preload=["lerobot.datasets.lerobot_dataset", "wp_data.ingest.run"],
                    on_done=lambda i: bar.update(len(segments[todo[i]]))):
        pass
    bar.close()
    staged = [(n, json.loads((staging / f"{n}.json").read_text())) for n in segments]
    ordered = [r for _, seg in staged for r in seg["records"]]
    _check_segments(staged, ordered)
    written = [r for r in ordered if r["status"] == "written"]
    quarantined = broken + [r for r in ordered if r["status"] == "quarantined"]
    for w in lookahead_warnings(written):
        print(f"warning: {w}", file=sys.stderr)
        warnings.append(w)
    report = {
        "report_version": REPORT_VERSION, "out": str(out), "repo_id": repo_id,
        "sources": [str(p) for p in paths],
        "profile": str(profile_path) if profile_path else None,
        "episodes": [dict(episode_index=i, **{k: v for k, v in r.items() if k != "segment"})
                     for i, r in enumerate(written)],
        "quarantined": quarantined,
        "warnings": warnings,
        "filtered": skipped + [r for r in ordered if r["status"] == "filtered"],
        "totals": {"episodes_written": len(written), "episodes_quarantined": len(quarantined),
                   "frames_written": sum(r["frames_kept"] for r in written)},
    }
    if not written:
        raise UserError(f"{out}: no episodes to write; quarantined: "
                        + ("; ".join(grouped_reasons(quarantined)) or "none") + f"; filtered: {len(report['filtered'])}")
    if strict and quarantined:
        raise UserError("--strict: quarantined " + "; ".join(grouped_reasons(quarantined)), exit_code=2)
    keep = [n for n, seg in staged if any(r.get("segment") == n and r["status"] == "written" for r in seg["records"])]
    if len(keep) != len([n for n, seg in staged if seg["features"]]):
        raise UserError(f"{out}: segments disagree on features; see the quarantine list: "
                        + "; ".join(q["reason"] for q in quarantined))
    dataset_writer.aggregate([staging / n for n in keep], out,
                             extra_files={"ingest_report.json": json.dumps(report, indent=2, default=str)},
                             command=COMMAND)
    shutil.rmtree(staging, ignore_errors=True)
    return report
