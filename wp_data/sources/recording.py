"""Recordings as a source: MCAP files, ROS 1 bags, ROS 2 bag folders.

`read_streams` reads the profile's topics in one pass (each topic once, every message
decoded once) into RawStreams on each stream's chosen clock, refusing bad input with a
SourceError that names file, topic and time: a missing required topic, a type change,
zero/negative or non-monotonic header stamps, NaN vectors, raw images changing size, no
messages. `read_episode` cuts one episode out (per file, or between start/stop markers)
and aligns it (wp_data.sources.align).
"""
from __future__ import annotations

import difflib

import re
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from wp_data.sources.align import StreamRole, align_episode, corrected_for_latency, stream_roles
from wp_data.core.episode import AlignedEpisode, RawStream, SourceError
from wp_data.core.profile import Profile
from wp_data.sources import integrity
from wp_data.sources import messages as m
from wp_data.sources import image_decode, payloads
from wp_data.sources.mcap_reader import McapRecording, is_mcap
from wp_data.sources.rosbag_reader import (McapBagRecording, RosbagRecording, is_rosbag1, is_rosbag2,
                                           open_rosbag)

MARGIN_NS = 5 * 10**8   # read this much around an episode's markers: header clocks lag log time


class Recording(Protocol):
    """An open recording, whatever its container: what `open_recording` yields.

    McapRecording (an MCAP file), RosbagRecording (a ROS 1 bag, a ROS 2 bag folder) and
    McapBagRecording (a ROS 2 bag of MCAP files read one by one) are the three kinds.
    """
    path: Path
    problems: list[integrity.ReadProblem]   # what was read past (salvage), reported as findings
    cut_ns: int | None                      # truncated: the last log time read; None when whole

    def topics(self) -> list[m.TopicInfo]: ...

    def declared_counts(self) -> dict[str, dict[str, int]]:
        """Messages per topic as the container's own indexes declare them, by index."""
        ...

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None, check_types: bool = True
                 ) -> Iterator[tuple[str, str, int, bytes, Callable[[bytes], Any]]]:
        """(topic, msgtype, log_time_ns, payload, decode), each topic read once."""
        ...

    def __enter__(self) -> Recording: ...

    def __exit__(self, *exc: object) -> None: ...


def detect(path: str | Path) -> bool:
    path = Path(path)
    return (path.is_file() and is_mcap(path)) or is_rosbag1(path) or is_rosbag2(path)


@contextmanager
def open_recording(path: str | Path, profile: Profile | None = None) -> Iterator[Recording]:
    """The recording at `path`, open for the `with` block; SourceError when it is none."""
    path = Path(path)
    if not path.exists():
        raise SourceError("no such file or folder", file=str(path))
    if path.is_file() and is_mcap(path):
        rec: Recording = McapRecording(path)
    elif is_rosbag1(path) or is_rosbag2(path):
        rec = open_rosbag(path, profile.messages if profile else None)
    else:
        raise SourceError("not an MCAP file, ROS 1 .bag or ROS 2 bag folder", file=str(path))
    with rec:
        yield rec


@dataclass
class _Collector:
    """Accumulates one stream while the messages go by."""
    role: StreamRole
    kind: str
    stamps: list[int] = field(default_factory=list)
    logs: list[int] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)
    msgtype: str = ""
    names: list[str] | None = None
    header_ok: bool | None = None

    def __post_init__(self) -> None:
        if self.kind in ("image", "depth"):   # payloads go to disk as they arrive: hours of images are GBs
            self.values = payloads.SpilledPayloads()

    def add(self, msg: Any, msgtype: str, log_ns: int, file: str) -> None:
        r = self.role
        if self.header_ok is None:
            self.msgtype, self.header_ok = msgtype, m.has_header(msg)
        try:
            stamp = m.header_stamp_ns(msg) if r.clock == "header" and self.header_ok else log_ns
            if self.kind in ("image", "depth"):
                value = payloads.image_payload(msg, msgtype, r.topic)
                if self.kind == "depth" and value.encoding not in m.DEPTH_ENCODINGS:
                    raise SourceError(f"depth {r.name}: encoding {value.encoding!r} is not depth "
                                      f"({', '.join(sorted(m.DEPTH_ENCODINGS))})", topic=r.topic)
            elif self.kind == "text":
                value = m.text_from(msg)
            else:
                spec = r.spec
                fld = _field_of(r)
                value = m.vector_from(msg, msgtype, fld, getattr(spec, "names", None), getattr(spec, "index", None))
                if self.names is None and m.canonical_type(msgtype) == "sensor_msgs/JointState":
                    self.names = list(getattr(spec, "names", None) or m.get_field(msg, "name"))
                elif self.names is None:
                    self.names = m.vector_names(msgtype, fld, getattr(spec, "index", None))
        except SourceError as e:   # raised naming the topic only: add file and time
            raise SourceError(str(e).removeprefix(f"topic/key {r.topic}: "), file=file, topic=r.topic,
                              time_ns=log_ns) from None
        except (AttributeError, KeyError, ValueError, IndexError, TypeError) as e:
            raise SourceError(f"cannot read {r.role} from {msgtype}: {e}", file=file, topic=r.topic,
                              time_ns=log_ns) from None
        self.stamps.append(stamp)
        self.logs.append(log_ns)
        self.values.append(value)

    def stream(self, file: str, order: str = "quarantine", repairs: list[str] | None = None) -> RawStream:
        """`order`: what to do when timestamps go backwards (see `_order`)."""
        r = self.role
        clock = r.clock if self.header_ok else "log"
        ts, logs = np.asarray(self.stamps, np.int64), np.asarray(self.logs, np.int64)
        if len(ts) == 0:
            raise SourceError(f"no messages for {r.role} {r.name}", file=file, topic=r.topic)
        # errors give the log time: where the message sits in the recording
        _check_times(ts, logs, clock, file, r.topic, order == "quarantine")
        if (keep := _order(ts, logs, order, clock, r.topic, repairs)) is not None:
            ts, logs = ts[keep], logs[keep]
            self.values = (self.values.take(keep) if isinstance(self.values, payloads.SpilledPayloads)
                           else [self.values[i] for i in keep])
        if self.kind in ("image", "depth"):
            _check_raw_sizes(self.values, logs, file, r.topic)
            values: Any = image_decode.ImageFrames(self.values)
        elif self.kind == "text":
            values = self.values
        else:
            values = _stack(self.values, logs, file, r.topic)
        return RawStream(name=r.name, kind=self.kind, timestamps=ts, values=values, clock=clock,
                         log_times=logs, msgtype=self.msgtype,
                         source=f"{file}:{r.topic}", names=self.names)


def _field_of(r: StreamRole) -> str | None:
    spec = r.spec
    if r.role == "action_gripper":
        return spec.gripper_field
    return spec.field


def _check_times(ts: np.ndarray, logs: np.ndarray, clock: str, file: str, topic: str,
                 check_order: bool = True) -> None:
    if clock == "header" and (bad := np.flatnonzero(ts <= 0)).size:
        raise SourceError(f"header stamp {ts[bad[0]] / 1e9:.6f}s is zero or negative (unset stamps? "
                          f"use clock: log)", file=file, topic=topic, time_ns=int(logs[bad[0]]))
    if check_order and (back := np.flatnonzero(np.diff(ts) < 0)).size:
        k = back[0] + 1
        raise SourceError(f"TIMESTAMP_NON_MONOTONIC: {clock} timestamps go backwards by "
                          f"{(ts[k - 1] - ts[k]) / 1e6:.3f} ms (message {k}, stamp {ts[k] / 1e9:.6f}s after "
                          f"{ts[k - 1] / 1e9:.6f}s)", file=file, topic=topic, time_ns=int(logs[k]))


def _order(ts: np.ndarray, logs: np.ndarray, order: str, clock: str, topic: str,
           repairs: list[str] | None) -> np.ndarray | None:
    """The profile's `timestamps.non_monotonic` policy: "sort" puts the messages in stamp
    order, "drop" drops each message stamped before one already seen ("keep": as recorded,
    for the TIMESTAMP_NON_MONOTONIC check). Returns the indices kept, None when nothing
    changes; what was done is appended to `repairs`."""
    back = np.flatnonzero(np.diff(ts) < 0) + 1
    if order not in ("sort", "drop") or not back.size:
        return None
    k = int(back[0])
    first = (f"first at log time {logs[k] / 1e9:.6f}s: stamp {ts[k] / 1e9:.6f}s after "
             f"{ts[k - 1] / 1e9:.6f}s")
    if order == "sort":
        keep = np.argsort(ts, kind="stable")
        done = f"sorted {int((keep != np.arange(len(ts))).sum())} message(s) into stamp order"
    else:
        keep = np.flatnonzero(ts >= np.maximum.accumulate(ts))
        done = f"dropped {len(ts) - len(keep)} message(s) stamped before an earlier one"
    if repairs is not None:
        repairs.append(f"TIMESTAMP_NON_MONOTONIC: topic {topic}: {clock} timestamps go backwards "
                       f"{back.size} time(s) ({first}); {done}")
    return keep


def _check_raw_sizes(payloads: payloads.SpilledPayloads, ts: np.ndarray, file: str, topic: str) -> None:
    sizes = payloads.sizes()
    if sizes and sizes[0] != (0, 0):
        for k, s in enumerate(sizes):
            if s != sizes[0]:
                raise SourceError(f"image size changes from {sizes[0][1]}x{sizes[0][0]} to {s[1]}x{s[0]}",
                                  file=file, topic=topic, time_ns=int(ts[k]))


def _stack(values: list[np.ndarray], ts: np.ndarray, file: str, topic: str) -> np.ndarray:
    n = len(values[0])
    for k, v in enumerate(values):
        if len(v) != n:
            raise SourceError(f"vector length changes from {n} to {len(v)}", file=file, topic=topic,
                              time_ns=int(ts[k]))
    arr = np.stack(values)
    if (bad := np.flatnonzero(~np.isfinite(arr).all(axis=1))).size:
        raise SourceError("NaN or infinite value", file=file, topic=topic, time_ns=int(ts[bad[0]]))
    return arr


def _discover_roles(rec: Recording) -> list[tuple[StreamRole, str]]:
    """With no profile: every decodable image, vector and text topic, by message type."""
    roles, refused = [], []
    for t in rec.topics():
        kind = m.kind_of(t.msgtype)
        if t.unsupported:
            refused.append(f"{t.topic}: {t.unsupported}")
        elif kind is None:
            refused.append(f"{t.topic}: type {t.msgtype!r} has no default reading (name a field in a profile)")
        else:
            roles.append((StreamRole(t.topic, kind, t.topic, None, "header"), kind))
    if not roles:
        raise SourceError("no topic can be read: " + ("; ".join(refused) or "the recording has no topics"),
                          file=str(rec.path))
    return roles


def _profile_roles(profile: Profile, topics: list[m.TopicInfo], file: str) -> list[tuple[StreamRole, str]]:
    have = {t.topic: t for t in topics}
    if not have:
        raise SourceError("the recording is empty (no topics, no messages)", file=file)
    out = []
    for r in stream_roles(profile):
        t = have.get(r.topic)
        if t is None:
            close = difflib.get_close_matches(r.topic, list(have), n=1, cutoff=0.6)
            hint = f"did you mean {close[0]}? " if close else ""
            raise SourceError(f"required topic for {r.role} {r.name} is not in the recording; {hint}"
                              f"(has {sorted(have)})", file=file, topic=r.topic)
        if t.unsupported:
            raise SourceError(f"cannot decode: {t.unsupported}", file=file, topic=r.topic)
        kind = {"camera": "image", "depth": "depth"}.get(r.role, "vector")
        if kind == "image" and m.kind_of(t.msgtype) != "image":
            raise SourceError(f"camera {r.name}: type {t.msgtype} is not an image type "
                              f"(sensor_msgs/Image, sensor_msgs/CompressedImage)", file=file, topic=r.topic)
        if kind == "depth" and m.canonical_type(t.msgtype) != "sensor_msgs/Image":
            raise SourceError(f"depth {r.name}: type {t.msgtype} is not sensor_msgs/Image (16UC1, 32FC1)",
                              file=file, topic=r.topic)
        out.append((r, kind))
    return out


def _read(rec, roles: list[tuple[StreamRole, str]], start_ns: int | None = None,
          end_ns: int | None = None, order: str = "quarantine",
          repairs: list[str] | None = None) -> dict[str, RawStream]:
    """One pass over the needed topics; each message decoded once, fed to its streams.
    `order`: the non-monotonic timestamp policy (see `_order`)."""
    file = str(rec.path)
    by_topic: dict[str, list[_Collector]] = {}
    for r, kind in roles:
        if r.spec is None:   # discovered stream: default field, and log clock for text
            r.spec = _DefaultSpec()
        by_topic.setdefault(r.topic, []).append(_Collector(r, kind))
    for topic, msgtype, log_ns, data, decode in rec.messages(by_topic, start_ns, end_ns):
        try:
            msg = decode(data)
        except SourceError:
            raise
        except Exception as e:  # a corrupt payload can fail anywhere inside a decoder
            raise SourceError(f"cannot decode {msgtype} message: {type(e).__name__}: {e}", file=file,
                              topic=topic, time_ns=log_ns) from None
        for c in by_topic[topic]:
            c.add(msg, msgtype, log_ns, file)
    # a camera's declared latency comes off its stamps before any check or alignment sees them
    return {c.role.name: _latency_corrected(c.role, c.stream(file, order, repairs))
            for cs in by_topic.values() for c in cs}


def _latency_corrected(r: StreamRole, s: RawStream) -> RawStream:
    return corrected_for_latency(s, getattr(r.spec, "latency_ms", 0.0)) if r.role in ("camera", "depth") else s


@dataclass
class _DefaultSpec:
    field: str | None = None
    names: list[str] | None = None
    index: int | None = None
    resize: tuple[int, int] | None = None
    flip: bool = False


def read_streams(path: str | Path, profile: Profile | None) -> list[RawStream]:
    """The recording's raw streams: the profile's (all required), or with None every
    topic we can decode (images found by message type). Timestamps stay in recorded order,
    backwards steps included: the raw checks report them (TIMESTAMP_NON_MONOTONIC)."""
    with open_recording(path, profile) as rec:
        if profile is None:
            roles = _discover_roles(rec)
        else:
            roles = _profile_roles(profile, rec.topics(), str(rec.path))
            roles += _task_roles(profile)
        return list(_read(rec, roles, order="keep").values())


def _task_roles(profile: Profile) -> list[tuple[StreamRole, str]]:
    out = []
    if profile.task.topic:
        out.append((StreamRole("task", "text", profile.task.topic, _DefaultSpec(), "log"), "text"))
    return out


def _texts(rec, topic: str) -> list[tuple[int, str]]:
    have = [t.topic for t in rec.topics()]
    if topic not in have:
        close = difflib.get_close_matches(topic, have, n=1, cutoff=0.6)
        raise SourceError("topic is not in the recording" + (f"; did you mean {close[0]}?" if close else ""),
                          file=str(rec.path), topic=topic)
    out = []
    for _, msgtype, log_ns, data, decode in rec.messages([topic]):
        try:
            out.append((log_ns, m.text_from(decode(data))))
        except Exception as e:
            raise SourceError(f"cannot read text from {msgtype}: {e}", file=str(rec.path), topic=topic,
                              time_ns=log_ns) from None
    return out


def _spans(rec, profile: Profile) -> list[tuple[int | None, int | None]]:
    ep = profile.episodes
    if ep.split == "per_file":
        return [(None, None)]
    if not ep.topic:
        raise SourceError("episodes: split 'marker' needs a topic")
    spans, start = [], None
    for log_ns, text in _texts(rec, ep.topic):
        word = text.strip().lower()
        if word == ep.start.lower():
            start = log_ns
        elif word == ep.stop.lower() and start is not None:
            spans.append((start, log_ns))
            start = None
    if start is not None:            # recording ended during an episode: keep it up to the end
        spans.append((start, None))
    return spans


def list_episodes(path: str | Path, profile: Profile) -> list[str]:
    """["0"] per file, or one id per start/stop span of the marker topic."""
    with open_recording(path, profile) as rec:   # a truncated file lists what it holds; read_episode decides
        return [str(i) for i in range(len(_spans(rec, profile)))]


def _refuse_cut(rec: Recording, profile: Profile, end_ns: int | None = None, whole: bool = False) -> None:
    """A truncated recording is refused, unless the profile says `salvage: true`; then an
    episode is read only when it ended (stop marker) before the cut (`whole`)."""
    cut = rec.cut_ns
    if cut is None:
        return
    reason = next(p.message for p in rec.problems if p.time_ns == cut)
    if not profile.salvage:
        raise SourceError(f"{reason} (salvage: true in the profile keeps its whole episodes)", file=str(rec.path))
    if whole and (end_ns is None or end_ns > cut):
        raise SourceError(f"{reason}: the episode runs past the cut, so it is not whole", file=str(rec.path),
                          time_ns=cut)


def _task(rec, profile: Profile, end_ns: int | None) -> str:
    t = profile.task
    if t.text:
        return t.text
    if t.topic:
        texts = [(ts, s) for ts, s in _texts(rec, t.topic) if end_ns is None or ts <= end_ns]
        if texts:
            return texts[-1][1]
    if t.from_filename:
        match = re.search(t.from_filename, Path(rec.path).stem)
        if match:
            return (match.group(1) if match.groups() else match.group(0)).replace("_", " ")
    return ""


def read_episode(path: str | Path, episode_id: str, profile: Profile) -> AlignedEpisode:
    """One episode, aligned onto the profile's fps grid (see wp_data.sources.align)."""
    with open_recording(path, profile) as rec:
        spans = _spans(rec, profile)
        try:
            start, end = spans[int(episode_id)]
        except (ValueError, IndexError):
            raise SourceError(f"no episode {episode_id!r} (has {len(spans)})", file=str(path)) from None
        _refuse_cut(rec, profile, end, whole=True)
        roles = _profile_roles(profile, rec.topics(), str(rec.path))
        repairs: list[str] = []
        streams = _read(rec, roles, None if start is None else start - MARGIN_NS,
                        None if end is None else end + MARGIN_NS, profile.timestamps.non_monotonic, repairs)
        if start is not None:
            streams = {k: _window(s, start, end, str(path)) for k, s in streams.items()}
        task = _task(rec, profile, end)
    ep = align_episode(streams, profile, task=task, source=str(path), episode=episode_id)
    if repairs:
        ep.provenance["repairs"] = repairs
    return ep


def _window(s: RawStream, start: int, end: int | None, file: str) -> RawStream:
    ts = s.timestamps
    keep = np.flatnonzero((ts >= start) & (ts <= (end if end is not None else ts[-1])))
    if not keep.size:
        raise SourceError("no messages inside the episode's start/stop markers", file=file,
                          topic=s.source.rsplit(":", 1)[-1], time_ns=start)
    lo, hi = int(keep[0]), int(keep[-1]) + 1
    values = s.values[lo:hi]
    return RawStream(name=s.name, kind=s.kind, timestamps=ts[lo:hi], values=values, clock=s.clock,
                     log_times=s.log_times[lo:hi], msgtype=s.msgtype, source=s.source, names=s.names)


def scan_counts(path, profile=None) -> tuple[dict[str, int], list[integrity.ReadProblem]]:
    """Count every message of a recording (payloads not decoded) and cross-check the counts."""
    counts: dict[str, int] = {}
    with open_recording(path, profile) as rec:
        for topic, *_ in rec.messages(check_types=False):
            counts[topic] = counts.get(topic, 0) + 1
        return counts, list(rec.problems) + integrity.count_problems(rec.declared_counts(), counts)
