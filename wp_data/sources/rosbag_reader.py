"""ROS 1 `.bag` files and ROS 2 bag folders (sqlite3 and mcap storage), through rosbags.

`rosbags.highlevel.AnyReader` uses the definitions embedded in the bag; types a bag does
not describe come from the profile's `messages` (custom .msg text) and then from the
stock typestore of the bag's ROS version (ROS 1 noetic, ROS 2 humble).
"""
from __future__ import annotations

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

from wp_data.model import SourceError
from wp_data.sources.messages import TopicInfo

BAG_ERRORS = (AnyReaderError, Bag1Error, Bag2Error, SerdeError, TypesysError, sqlite3.Error,
              struct.error, ValueError, KeyError, IndexError, EOFError, AssertionError, OSError)


def is_rosbag1(path: Path) -> bool:
    if path.suffix != ".bag" or not path.is_file():
        return False
    with open(path, "rb") as f:
        return f.read(13) == b"#ROSBAG V2.0\n"


def is_rosbag2(path: Path) -> bool:
    return path.is_dir() and (path / "metadata.yaml").is_file()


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

    def __init__(self, path: str | Path, messages: dict[str, str] | None = None):
        self.path = Path(path)
        ros1 = self.path.suffix == ".bag"
        stock = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        try:
            stock.register(custom_types(messages or {}))
        except TypesysError as e:
            raise SourceError(f"profile messages conflict with the stock ROS types: {e}") from None
        try:
            self._reader = AnyReader([self.path], default_typestore=stock)
            self._reader.open()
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
