"""ROS 1 `.bag` files and ROS 2 bag folders (sqlite3 and mcap storage), through rosbags.

`rosbags.highlevel.AnyReader` uses the definitions embedded in the bag; types a bag does
not describe come from the profile's `messages` (custom .msg text) and then from the
stock typestore of the bag's ROS version (ROS 1 noetic, ROS 2 humble).

A ROS 2 folder is read from its storage files, not through metadata.yaml: rosbag2 writes
the QoS text of metadata.yaml and of the storage differently (`deadline: sec 0` against
`sec 2147483647`), and rosbags' directory reader keeps a storage connection only when the
two are equal, so it would read no message at all. metadata.yaml gives the file list and
the counts that are cross-checked against what was read (`wp_data.sources.integrity`).
The storage files present are read, merged in time order: a file metadata.yaml lists but
is missing is a RECORDING_FILE_MISSING problem, and a folder without metadata.yaml whose
files are named like rosbag2's splits (`<folder>_0.mcap`, `<folder>_1.mcap`, the case
`ros2 bag reindex` repairs) is one recording. Compressed bags (zstd per file or per
message) still go through the directory reader, with its connections matched to the
storage's on topic and type.
"""
from __future__ import annotations

import heapq
import re
import sqlite3
import struct
from collections.abc import Callable, Iterable, Iterator
from functools import partial
from pathlib import Path
from typing import Any

from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Bag1Error
from rosbags.rosbag2 import ReaderError as Bag2Error
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import TypesysError

from wp_data.core.episode import SourceError
from wp_data.sources.integrity import FILE_MISSING, ReadProblem
from wp_data.sources.mcap_reader import McapRecording, is_whole_mcap
from wp_data.sources.messages import TopicInfo

BAG_ERRORS = (AnyReaderError, Bag1Error, Bag2Error, SerdeError, TypesysError, sqlite3.Error,
              struct.error, ValueError, KeyError, IndexError, EOFError, AssertionError, OSError)


def is_rosbag1(path: Path) -> bool:
    if path.suffix != ".bag" or not path.is_file():
        return False
    with open(path, "rb") as f:
        return f.read(13) == b"#ROSBAG V2.0\n"


def split_files(path: Path) -> list[Path]:
    """Storage files named as rosbag2 names a bag's splits, `<folder>_<n>.mcap|db3`, by n."""
    pattern = re.compile(rf"{re.escape(path.name)}_(\d+)\.(mcap|db3)")
    found = [(int(m.group(1)), f) for f in path.iterdir() if (m := pattern.fullmatch(f.name)) and f.is_file()]
    return [f for _, f in sorted(found)]


def is_rosbag2(path: Path) -> bool:
    return path.is_dir() and ((path / "metadata.yaml").is_file() or bool(split_files(path)))


def read_metadata(path: Path) -> dict | None:
    """metadata.yaml's `rosbag2_bagfile_information`, or None for a folder without one."""
    import yaml
    file = path / "metadata.yaml"
    if not file.is_file():
        return None
    try:
        info = yaml.safe_load(file.read_text())["rosbag2_bagfile_information"]
        info["relative_file_paths"] = [str(p) for p in info["relative_file_paths"]]
        metadata_counts(info)    # what the cross-check reads must be there
        return info
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError) as e:
        raise SourceError(f"cannot read metadata.yaml: {type(e).__name__}: {e}", file=str(file)) from None


def metadata_counts(info: dict) -> dict[str, int]:
    counts: dict[str, int] = {}
    for t in info.get("topics_with_message_count") or []:
        name = t["topic_metadata"]["name"]
        counts[name] = counts.get(name, 0) + int(t["message_count"])
    return counts


def mcap_statistics(files: list[Path]) -> dict[str, int] | None:
    """Messages per topic by the MCAP summary statistics of these files (None: a file has none)."""
    from mcap.reader import SeekingReader
    from wp_data.sources.mcap_reader import CONTAINER_ERRORS
    counts: dict[str, int] = {}
    for file in files:
        try:
            with open(file, "rb") as f:
                summary = SeekingReader(f).get_summary()
            if summary is None or summary.statistics is None:
                return None
            for cid, n in summary.statistics.channel_message_counts.items():
                topic = summary.channels[cid].topic
                counts[topic] = counts.get(topic, 0) + n
        except CONTAINER_ERRORS:   # no readable summary: the messages read are still cross-checked
            return None            # against metadata.yaml
    return counts


def storage_files(path: Path, info: dict | None) -> tuple[list[Path], list[ReadProblem]]:
    """A ROS 2 folder's storage files present (the folder itself when compressed), and a
    RECORDING_FILE_MISSING problem for each file metadata.yaml lists that is missing."""
    if info is None:
        return split_files(path), []
    if (info.get("compression_mode") or "none").lower() != "none":
        return [path], []
    listed = [path / Path(p).name for p in info["relative_file_paths"]]
    problems = [ReadProblem(FILE_MISSING, f"metadata.yaml lists {f.name}, which is missing: the files present are read")
                for f in listed if not f.is_file()]
    present = [f for f in listed if f.is_file()]
    if not present:
        raise SourceError(f"all the database files are missing: metadata.yaml lists "
                          f"{', '.join(f.name for f in listed) or 'none'}, none is present", file=str(path))
    return present, problems


def open_rosbag(path: Path, messages: dict[str, str] | None = None) -> RosbagRecording | McapBagRecording:
    """A ROS 1 bag or ROS 2 folder; a ROS 2 folder whose MCAP storage was cut short (the
    recorder died, often before writing metadata.yaml) is read by the mcap library, which
    reads a cut file up to its last whole chunk (rosbags refuses it)."""
    if path.is_dir():
        info = read_metadata(path)
        files, problems = storage_files(path, info)
        if files != [path] and any(f.suffix == ".mcap" and not is_whole_mcap(f) for f in files):
            return McapBagRecording(path, files, info, problems)
    return RosbagRecording(path, messages)


def custom_types(messages: dict[str, str]) -> dict:
    """The profile's `messages` (type name -> .msg text) as a rosbags types dict."""
    typs: dict = {}
    for name, text in messages.items():
        try:
            typs.update(get_types_from_msg(text, name))
        except TypesysError as e:
            raise SourceError(f"profile messages: cannot parse the definition of {name}: {e}") from None
    return typs


class RosbagRecording:
    """An open ROS 1 bag or ROS 2 bag folder. Use as a context manager."""
    cut_ns: int | None = None      # never cut: rosbags refuses a cut file (open_rosbag reads those another way)

    def __init__(self, path: str | Path, messages: dict[str, str] | None = None):
        self.path = Path(path)
        ros1 = self.path.suffix == ".bag"
        stock = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        try:
            stock.register(custom_types(messages or {}))
        except TypesysError as e:
            raise SourceError(f"profile messages conflict with the stock ROS types: {e}") from None
        self.problems: list[ReadProblem] = []
        self._metadata = None if ros1 else read_metadata(self.path)
        self._files = [self.path] if ros1 else self._storage_files()
        try:
            self._reader = AnyReader(self._files, default_typestore=stock)
            self._reader.open()
            if self._files == [self.path] and not ros1:
                _match_storage_connections(self._reader)
        except BAG_ERRORS as e:
            hint = ("; the bag carries no definition of this type and ours differs: give the rig's "
                    ".msg text in the profile's messages") if "hash mismatch" in str(e) else ""
            raise SourceError(f"cannot open bag: {e}{hint}", file=str(self.path)) from None
        # Connections the bag does not describe take the profile's types, then the stock ones.
        known = self._reader.typestore.fielddefs
        missing = {c.msgtype for c in self._reader.connections if c.msgtype not in known}
        if missing:
            try:
                self._reader.typestore.register({k: v for k, v in stock.fielddefs.items() if k not in known})
            except TypesysError as e:
                self._reader.close()
                raise SourceError(f"cannot register message types {sorted(missing)}: {e}",
                                  file=str(self.path)) from None

    def _storage_files(self) -> list[Path]:
        """The files to read: the folder itself for a compressed bag, else its storage files."""
        files, problems = storage_files(self.path, self._metadata)
        self.problems += problems
        return files

    def declared_counts(self) -> dict[str, dict[str, int]]:
        """Messages per topic as the bag's indexes declare them, by index."""
        out = {}
        if self._metadata is not None:
            out["metadata.yaml"] = metadata_counts(self._metadata)
        mcaps = [f for f in self._files if f.suffix == ".mcap"]
        if mcaps and (stats := mcap_statistics(mcaps)) is not None:
            out["the MCAP summary statistics"] = stats
        return out

    def __enter__(self) -> RosbagRecording:
        return self

    def __exit__(self, *exc: object) -> None:
        self._reader.close()

    def topics(self) -> list[TopicInfo]:
        out: dict[str, TopicInfo] = {}
        for c in self._reader.connections:
            info = out.get(c.topic)
            fmt = "ros1" if self.path.suffix == ".bag" else "cdr"
            unsupported = None if c.msgtype in self._reader.typestore.fielddefs else (
                f"type {c.msgtype} has no definition in the bag or the profile's messages")
            if info is None:
                out[c.topic] = TopicInfo(c.topic, c.msgtype, fmt, "msg", unsupported=unsupported)
            elif c.msgtype not in info.msgtype.split(" | "):
                info.msgtype = f"{info.msgtype} | {c.msgtype}"
        return list(out.values())

    def _deserialize(self, msgtype: str, raw: bytes) -> Any:
        return self._reader.deserialize(raw, msgtype)

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None, check_types: bool = True
                 ) -> Iterator[tuple[str, str, int, bytes, Callable[[bytes], Any]]]:
        """(topic, msgtype, log_time_ns, payload, decode) in log-time order (see McapRecording)."""
        wanted = None if topics is None else set(topics)
        conns = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        if not conns:
            return
        decoders = {c.msgtype: partial(self._deserialize, c.msgtype) for c in conns}
        types: dict[str, str] = {}
        log_ns = None
        try:
            for conn, log_ns, raw in self._reader.messages(conns, start=start_ns, stop=end_ns):
                first = types.setdefault(conn.topic, conn.msgtype)
                if first != conn.msgtype and check_types:
                    raise SourceError(f"message type changes from {first} to {conn.msgtype}",
                                      file=str(self.path), topic=conn.topic, time_ns=log_ns)
                yield conn.topic, conn.msgtype, log_ns, raw, decoders[conn.msgtype]
        except BAG_ERRORS as e:
            where = "before the first message" if log_ns is None else f"after the message at {log_ns / 1e9:.6f}s"
            raise SourceError(f"corrupt bag data {where}: {e}", file=str(self.path), time_ns=log_ns) from None


def _match_storage_connections(reader: AnyReader) -> None:
    """A compressed ROS 2 bag goes through rosbags' directory reader, which drops every
    storage connection whose QoS text differs from metadata.yaml's: give each metadata
    connection the storage's QoS and digest (matched on topic and type) so none is dropped."""
    directory = reader.readers[0].storage
    storage = {(c.topic, c.msgtype): c for s in getattr(directory, "storages", []) for c in s.connections}
    for conns in (directory.connections, reader.connections):
        for i, c in enumerate(conns):
            if (twin := storage.get((c.topic, c.msgtype))) is not None:
                conns[i] = c._replace(ext=twin.ext, digest=twin.digest or c.digest)



class McapBagRecording:
    """A ROS 2 bag folder of MCAP storage files, read file by file through McapRecording and
    merged in log-time order (used when a storage file was cut short)."""

    def __init__(self, path: Path, files: list[Path], metadata: dict | None, problems: list[ReadProblem]):
        self.path, self._metadata = path, metadata
        self._recs: list[McapRecording] = []
        try:
            for f in files:
                self._recs.append(McapRecording(f))
        except SourceError:
            self.__exit__()
            raise
        self.problems = problems + [p for r in self._recs for p in r.problems]
        cuts = [r.cut_ns for r in self._recs if r.cut_ns is not None]
        self.cut_ns = min(cuts) if cuts else None

    def __enter__(self) -> McapBagRecording:
        return self

    def __exit__(self, *exc: object) -> None:
        for r in self._recs:
            r.__exit__()

    def topics(self) -> list[TopicInfo]:
        out: dict[str, TopicInfo] = {}
        for r in self._recs:
            for t in r.topics():
                have = out.setdefault(t.topic, t)
                if t.msgtype not in have.msgtype.split(" | "):
                    have.msgtype = f"{have.msgtype} | {t.msgtype}"
        return list(out.values())

    def declared_counts(self) -> dict[str, dict[str, int]]:
        out = {"metadata.yaml": metadata_counts(self._metadata)} if self._metadata is not None else {}
        stats = [r.declared_counts().get("the MCAP summary statistics") for r in self._recs]
        if stats and all(s is not None for s in stats):
            total: dict[str, int] = {}
            for by_topic in stats:
                for topic, n in by_topic.items():
                    total[topic] = total.get(topic, 0) + n
            out["the MCAP summary statistics"] = total
        return out

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None, check_types: bool = True
                 ) -> Iterator[tuple[str, str, int, bytes, Callable[[bytes], Any]]]:
        """As McapRecording.messages, the files merged on log time."""
        topics = None if topics is None else list(topics)
        types: dict[str, str] = {}
        for item in heapq.merge(*(r.messages(topics, start_ns, end_ns, check_types) for r in self._recs),
                                key=lambda x: x[2]):
            first = types.setdefault(item[0], item[1])
            if first != item[1] and check_types:
                raise SourceError(f"message type changes from {first} to {item[1]}", file=str(self.path),
                                  topic=item[0], time_ns=item[2])
            yield item
