"""`wp-data inspect SRC`: what a recording holds, the first thing to run on a new rig.

Prints every topic with its type, encoding, message count, rate, time span and
header-minus-log offset (from the first messages of each topic), the findings of the
read (counts that disagree with metadata.yaml or the MCAP statistics, missing split files,
a truncated file: `wp_data.sources.integrity`), the first values and, for gripper-like
topics, the range of values seen. `--write-profile` turns the report into a starter
profile (wp_data.ingest.starter_profile).
"""
from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from wp_data.core.episode import SourceError

# The readers (cv2, mcap, rosbags) load inside the functions, so `wp-data --help` stays fast.

HEADER_SAMPLE = 200      # messages per topic decoded for header offsets and first values


GRIPPER_WORDS = re.compile(r"gripper|finger|hand|claw", re.I)


SCALAR_TYPES = {"std_msgs/Float32", "std_msgs/Float64", "std_msgs/Float32MultiArray", "std_msgs/Float64MultiArray"}


RANGE_SAMPLE = 50_000    # messages per gripper-like topic read for its value range


def inspect_recording(path: str | Path, header_sample: int = HEADER_SAMPLE, progress: bool = True) -> dict:
    """Topics with counts, log-time spans, rates and header-minus-log offsets (ms); for a
    LeRobot dataset folder, its features and conventions (`wp_data.ingest.inspect_lerobot`)."""
    from wp_data.ingest import inspect_lerobot
    if inspect_lerobot.is_dataset_folder(path):   # also refuses, as a folder, one that is no bag
        return inspect_lerobot.inspect_dataset(path)
    from tqdm import tqdm

    from wp_data.sources import messages as m
    from wp_data.sources import image_decode, payloads
    from wp_data.sources.integrity import count_problems
    from wp_data.sources.recording import open_recording
    path = Path(path)
    with open_recording(path) as rec:
        infos = {t.topic: t for t in rec.topics()}
        samples: dict[str, list[Any]] = {t: [] for t in infos}
        offsets: dict[str, list[float]] = {t: [] for t in infos}
        times: dict[str, list[int]] = {t: [] for t in infos}
        notes: dict[str, str] = {}
        ranges: dict[str, list[float]] = {}     # topic -> [min, max] of its gripper-like values
        # delay: a recording read in under a second shows no bar at all
        bar = tqdm(desc="inspect", unit="msg", disable=not progress, file=sys.stderr, mininterval=0.5, delay=1.0)
        n = 0
        for topic, msgtype, log_ns, data, decode in rec.messages(check_types=False):
            t = infos[topic]
            times[topic].append(log_ns)
            t.count += 1
            t.first_ns = log_ns if t.first_ns is None else min(t.first_ns, log_ns)
            t.last_ns = log_ns if t.last_ns is None else max(t.last_ns, log_ns)
            if not t.unsupported and len(samples[topic]) < header_sample and topic not in notes:
                try:
                    msg = decode(data)
                except Exception as e:  # a payload that does not decode is a finding, not a crash
                    notes[topic] = f"cannot decode: {e}"
                    continue
                samples[topic].append(msg)
                if m.has_header(msg):
                    offsets[topic].append((m.header_stamp_ns(msg) - log_ns) / 1e6)
                _track_range(ranges, topic, t.msgtype, msg)
            elif topic in ranges and t.count <= RANGE_SAMPLE:
                try:   # the gripper may move only late: its open/closed guess needs the whole span
                    _track_range(ranges, topic, t.msgtype, decode(data))
                except Exception:  # noqa: BLE001 - the first messages decoded; a bad one later is ingest's to report
                    pass
            n += 1
            if n % 2000 == 0:
                bar.update(2000)
        bar.update(n % 2000)
        bar.close()
        # what the indexes declare against what was read, plus missing files and a cut
        problems = list(rec.problems) + count_problems(rec.declared_counts(), {k: t.count for k, t in infos.items()})
    report = _report(path, infos, samples, offsets, notes, times)
    for entry in report["topics"]:
        if entry["topic"] in ranges:
            entry["value_range"] = ranges[entry["topic"]]
    report["findings"] = [p.to_dict() for p in problems]
    return report


def _gripper_values(msgtype: str, msg: Any, topic: str) -> np.ndarray | None:
    """The values a gripper guess reads: a scalar's data, a JointState's finger joints (all its
    joints when the topic is named like a gripper); None for other topics."""
    from wp_data.sources import messages as m
    t = m.canonical_type(msgtype)
    if t in SCALAR_TYPES and GRIPPER_WORDS.search(topic):
        return np.atleast_1d(np.asarray(m.get_field(msg, "data"), float))[:1]
    if t == "sensor_msgs/JointState":
        names = list(m.get_field(msg, "name"))
        fingers = [i for i, n in enumerate(names) if GRIPPER_WORDS.search(n)]
        pos = np.asarray(m.get_field(msg, "position"), float)
        if fingers and len(pos) == len(names):
            return pos[fingers[:1]]
        if GRIPPER_WORDS.search(topic) and len(pos):
            return pos[:1]
    return None


def _track_range(ranges: dict, topic: str, msgtype: str, msg: Any) -> None:
    try:
        v = _gripper_values(msgtype, msg, topic)
    except (AttributeError, KeyError, TypeError, ValueError):
        return
    if v is None or not len(v) or not np.isfinite(v).all():
        return
    lo, hi = ranges.get(topic, [float(v.min()), float(v.max())])
    ranges[topic] = [min(lo, float(v.min())), max(hi, float(v.max()))]


def _report(path: Path, infos: dict, samples, offsets, notes, times) -> dict:
    from wp_data.sources import messages as m
    topics = []
    for name, t in infos.items():
        dt = np.diff(np.sort(np.asarray(times[name], np.int64)))
        dt = dt[dt > 0]
        entry = {
            "topic": name, "type": t.msgtype, "message_encoding": t.message_encoding,
            "schema_encoding": t.schema_encoding, "kind": m.kind_of(t.msgtype), "count": t.count,
            "first_ns": t.first_ns, "last_ns": t.last_ns,
            # the median interval: robust to dropped messages and to pauses between episodes
            "rate_hz": float(1e9 / np.median(dt)) if len(dt) else None,
            "max_gap_ms": float(dt.max() / 1e6) if len(dt) else None,
            "header_minus_log_ms": None, "note": t.unsupported or notes.get(name),
        }
        if offs := offsets[name]:
            d = np.asarray(offs)
            entry["header_minus_log_ms"] = {"median": float(np.median(d)), "p95": float(np.percentile(d, 95)),
                                            "max": float(d.max()), "min": float(d.min())}
        entry.update(_first_values(t, samples[name]))
        topics.append(entry)
    firsts = [t.first_ns for t in infos.values() if t.first_ns is not None]
    lasts = [t.last_ns for t in infos.values() if t.last_ns is not None]
    return {"file": str(path), "topics": topics, "messages": sum(t.count for t in infos.values()),
            "start_ns": min(firsts) if firsts else None, "end_ns": max(lasts) if lasts else None,
            "duration_s": (max(lasts) - min(firsts)) / 1e9 if firsts else 0.0}


def _first_values(t, msgs: list[Any]) -> dict:
    """What a starter profile needs from the first messages: image size, joint names, texts."""
    from wp_data.sources import messages as m
    from wp_data.sources import image_decode, payloads
    if not msgs:
        return {}
    kind, ctype = m.kind_of(t.msgtype), m.canonical_type(t.msgtype)
    try:
        if kind == "image":
            img = image_decode.decode_image(payloads.image_payload(msgs[0], t.msgtype, t.topic))
            return {"image": {"height": img.shape[0], "width": img.shape[1],
                              "encoding": payloads.image_payload(msgs[0], t.msgtype, t.topic).encoding}}
        if ctype == "sensor_msgs/JointState":
            # get_field: JSON and Foxglove joint states are dicts, ROS ones objects
            pos = np.array([m.vector_from(x, t.msgtype, "position")[:1] for x in msgs
                            if len(m.get_field(x, "position"))])
            return {"joint_names": list(m.get_field(msgs[0], "name")),
                    "first_range": [float(pos.min()), float(pos.max())] if len(pos) else None}
        if kind == "text":
            return {"texts": sorted({m.text_from(x) for x in msgs})[:10]}
        if ctype in SCALAR_TYPES and ctype.endswith("MultiArray"):
            return {"width": len(m.get_field(msgs[0], "data"))}
    except (SourceError, ValueError, AttributeError, KeyError) as e:
        return {"note": str(e)}
    return {}


def _fmt_time(ns: int | None) -> str:
    return "-" if ns is None else f"{ns / 1e9:.3f}"


def print_report(report: dict, out=None) -> None:
    if report.get("kind") == "lerobot":
        from wp_data.ingest import inspect_lerobot
        return inspect_lerobot.print_report(report, out)
    out = out or sys.stdout
    print(f"{report['file']}: {len(report['topics'])} topics, {report['messages']} messages, "
          f"{report['duration_s']:.3f} s ({_fmt_time(report['start_ns'])} .. {_fmt_time(report['end_ns'])})",
          file=out)
    rows = [("topic", "type", "count", "rate Hz", "first s", "last s", "hdr-log ms (median/p95)")]
    for t in report["topics"]:
        d = t["header_minus_log_ms"]
        rows.append((t["topic"], t["type"] or f"(no schema, {t['message_encoding']})", str(t["count"]),
                     f"{t['rate_hz']:.2f}" if t["rate_hz"] else "-", _fmt_time(t["first_ns"]),
                     _fmt_time(t["last_ns"]), f"{d['median']:+.2f} / {d['p95']:+.2f}" if d else "-"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip(), file=out)
    for t in report["topics"]:
        if t["note"]:
            print(f"note: {t['topic']}: {t['note']}", file=out)
    for f in report.get("findings", []):
        print(f"finding: {f['check']}: {f['topic'] or report['file']}: {f['message']}", file=out)
