"""MCAP files: ROS 2 (`cdr` + `ros2msg`), ROS 1 (`ros1` + `ros1msg`), JSON and protobuf channels.

Protobuf and JSON channels of Foxglove schemas (and other ROS-like shapes) are read as the
ROS type of their shape: `wp_data.sources.foxglove`.

Reads through the `mcap` library's seeking reader: by topic and log-time range through
the summary's chunk indexes, and a linear scan when a file has no summary or no chunk
indexes. Chunk CRCs are checked. Every failure of the container (bad CRC, missing
records) becomes a SourceError naming the file and, where known, topic and time.

A file that does not end with the MCAP magic was cut short (the recorder died): it is read
linearly up to its last whole chunk or message, and the cut is a RECORDING_TRUNCATED
problem giving the last time read (`cut_ns`); what a reader then does with the partial
recording is its choice (ingest: the profile's `salvage`).
"""
from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from functools import partial
from pathlib import Path
from typing import Any

import zstandard
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.exceptions import McapError
from mcap.data_stream import ReadDataStream
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import TypesysError

from wp_data.core.episode import SourceError
from wp_data.sources import foxglove
from wp_data.sources.integrity import TRUNCATED, ReadProblem
from wp_data.sources.messages import TopicInfo

MAGIC = b"\x89MCAP0\r\n"
SUPPORTED = ("cdr with ros2msg schemas, ros1 with ros1msg schemas, json with jsonschema (or no) schemas, "
             "protobuf with protobuf (FileDescriptorSet) schemas")
# What a corrupt file can raise from inside the mcap library and its decompressors.
CONTAINER_ERRORS = (McapError, struct.error, zlib.error, ValueError, KeyError, EOFError,
                    IndexError, RuntimeError, OSError, TypesysError)
CONTAINER_ERRORS += (zstandard.ZstdError,)   # zstd chunk errors are their own class


class JsonDecoderFactory(McapDecoderFactory):
    """JSON channels decode to plain dicts (sources/messages.py reads fields from dicts too)."""

    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any] | None:
        if message_encoding != "json" or (schema is not None and schema.encoding not in ("jsonschema", "")):
            return None
        return json.loads


class Ros1DecoderFactory(McapDecoderFactory):
    """ROS 1 channels (`ros1` + `ros1msg`, as `mcap convert` writes from .bag files), through
    rosbags' ROS 1 deserializer and the definitions in the schema."""

    def __init__(self) -> None:
        self._store = get_typestore(Stores.EMPTY)

    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any] | None:
        if message_encoding != "ros1" or schema is None or schema.encoding != "ros1msg":
            return None
        name = schema.name if "/msg/" in schema.name else schema.name.replace("/", "/msg/", 1)
        if name not in self._store.fielddefs:
            self._store.register(get_types_from_msg(schema.data.decode(), name))
        return partial(self._store.deserialize_ros1, typename=name)


def is_mcap(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


def is_whole_mcap(path: Path) -> bool:
    """False for a file cut short (no footer magic at its end)."""
    with open(path, "rb") as f:
        return _ends_with_magic(f)


def _ends_with_magic(f) -> bool:
    """A whole MCAP file ends with the magic after its footer; a cut one (almost surely) not."""
    f.seek(0, 2)
    if f.tell() < 2 * len(MAGIC):
        return False
    f.seek(-len(MAGIC), 2)
    whole = f.read(len(MAGIC)) == MAGIC
    f.seek(0)
    return whole


def _unsupported(channel: Channel, schema: Schema | None) -> str | None:
    enc, senc = channel.message_encoding, (schema.encoding if schema else "")
    if enc == "cdr" and senc == "ros2msg":
        return None
    if enc == "json" and senc in ("jsonschema", ""):
        return None
    if enc == "ros1" and senc == "ros1msg":
        return None
    if enc == "protobuf" and senc == "protobuf":
        return foxglove.schema_problem(enc, schema)
    return (f"message encoding {enc!r} with schema encoding {senc or 'none'!r} "
            f"(schema {schema.name if schema else 'none'!r}) is not supported; supported: {SUPPORTED}")


class McapRecording:
    """An open MCAP file. Use as a context manager."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.problems: list[ReadProblem] = []
        self.cut_ns: int | None = None          # truncated: the last log time read
        self._file = open(self.path, "rb")
        try:
            if _ends_with_magic(self._file):
                self._reader = SeekingReader(self._file, validate_crcs=True)
                self._summary = self._reader.get_summary()
                self._channels, self._schemas = self._channel_records()
            else:
                self._reader, self._summary = None, None
                self._channels, self._schemas = self._salvage_scan()
        except CONTAINER_ERRORS as e:
            self._file.close()
            raise SourceError(f"not a complete MCAP file (truncated or corrupt): {e}", file=str(path)) from None
        except SourceError:
            self._file.close()
            raise
        self._factories = [Ros2DecoderFactory(), Ros1DecoderFactory(), JsonDecoderFactory(),
                           ProtobufDecoderFactory()]
        self._decoders: dict[int, Callable[[bytes], Any]] = {}
        self._readings: dict[int, foxglove.Reading | None] = {}

    def __enter__(self) -> McapRecording:
        return self

    def __exit__(self, *exc: object) -> None:
        self._file.close()

    def _channel_records(self) -> tuple[dict[int, Channel], dict[int, Schema]]:
        """Channels and schemas: from the summary, or by a linear scan when it lacks them.

        A summary need not repeat channels or schemas; the mcap library's indexed reader
        then fails on the missing ids, so the scanned records complete its summary.
        """
        s = self._summary
        if s is not None:
            indexed = {cid for ci in s.chunk_indexes for cid in ci.message_index_offsets}
            no_channels = s.statistics is not None and s.statistics.channel_count == 0
            complete = no_channels or (s.channels and indexed <= set(s.channels) and all(
                c.schema_id in s.schemas for c in s.channels.values() if c.schema_id))
            if complete:
                return dict(s.channels), dict(s.schemas)
        channels, schemas, _, _ = self._scan(to_cut=False)
        if s is not None:
            s.channels.update(channels)
            s.schemas.update(schemas)
        return channels, schemas

    def _scan(self, to_cut: bool) -> tuple[dict[int, Channel], dict[int, Schema], int, int | None]:
        """One linear pass over the records: channels, schemas, the message count and the last
        log time. `to_cut`: a stream ending inside a record is the cut of a truncated file,
        not an error."""
        channels, schemas, n, last = {}, {}, 0, None
        self._file.seek(0)
        try:
            for record in StreamReader(self._file, validate_crcs=True).records:
                if isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Message):
                    n, last = n + 1, record.log_time if last is None else max(last, record.log_time)
        except CONTAINER_ERRORS as e:
            if not to_cut:
                raise SourceError(f"corrupt or truncated MCAP data: {e}", file=str(self.path)) from None
        return channels, schemas, n, last

    def _salvage_scan(self) -> tuple[dict[int, Channel], dict[int, Schema]]:
        """A cut file: the records up to the cut, which becomes a RECORDING_TRUNCATED problem."""
        channels, schemas, n, last = self._scan(to_cut=True)
        if last is None:
            raise SourceError("not a complete MCAP file (truncated or corrupt): no whole message before "
                              "the end of the file", file=str(self.path))
        self.cut_ns = last
        self.problems.append(ReadProblem(
            TRUNCATED, f"not a complete MCAP file (truncated: no footer): read {n} message(s) up to the last "
                       f"whole chunk or message, cut after t={last / 1e9:.6f}s", time_ns=last))
        return channels, schemas

    def declared_counts(self) -> dict[str, dict[str, int]]:
        """Messages per topic by the summary statistics (none for a file without them)."""
        stats = self._summary.statistics if self._summary is not None else None
        if stats is None or (not stats.channel_message_counts and stats.message_count):
            return {}
        counts: dict[str, int] = {}
        for cid, n in stats.channel_message_counts.items():
            topic = self._channels[cid].topic if cid in self._channels else f"channel {cid}"
            counts[topic] = counts.get(topic, 0) + n
        return {"the MCAP summary statistics": counts}

    def _salvaged_messages(self, topics: list[str] | None, start_ns: int | None, end_ns: int | None):
        """(schema, channel, message) of a cut file in file order, up to the cut."""
        self._file.seek(0)
        try:
            for record in StreamReader(self._file, validate_crcs=True).records:
                if not isinstance(record, Message) or record.channel_id not in self._channels:
                    continue
                channel = self._channels[record.channel_id]
                if ((topics is None or channel.topic in topics) and (start_ns is None or record.log_time >= start_ns)
                        and (end_ns is None or record.log_time < end_ns)):
                    yield self._schema(channel), channel, record
        except CONTAINER_ERRORS:
            return   # the cut, found and reported when the file was opened

    def _schema(self, channel: Channel) -> Schema | None:
        return self._schemas.get(channel.schema_id) if channel.schema_id else None

    def _reading(self, channel: Channel) -> foxglove.Reading | None:
        """The ROS reading of a Foxglove-style protobuf / JSON channel (None for the others)."""
        if channel.id not in self._readings:
            self._readings[channel.id] = foxglove.reading_for(channel.message_encoding, self._schema(channel))
        return self._readings[channel.id]

    def _msgtype(self, channel: Channel) -> str:
        if reading := self._reading(channel):
            return reading.msgtype
        schema = self._schema(channel)
        return schema.name if schema else ""

    def topics(self) -> list[TopicInfo]:
        """Topics with their type and encodings (counts and times are filled by `scan`)."""
        out: dict[str, TopicInfo] = {}
        for ch in sorted(self._channels.values(), key=lambda c: c.id):
            schema = self._schema(ch)
            msgtype = self._msgtype(ch)
            info = out.get(ch.topic)
            if info is None:
                out[ch.topic] = TopicInfo(ch.topic, msgtype, ch.message_encoding,
                                          schema.encoding if schema else "", unsupported=_unsupported(ch, schema))
            elif info.msgtype != msgtype:
                info.msgtype = f"{info.msgtype} | {msgtype}"   # a type change; reading it refuses
        return list(out.values())

    def decoder(self, channel: Channel) -> Callable[[bytes], Any]:
        """The channel's payload decoder; for an undecodable channel one that refuses clearly."""
        dec = self._decoders.get(channel.id)
        if dec is None:
            dec = self._decoders[channel.id] = self._make_decoder(channel)
        return dec

    def _make_decoder(self, channel: Channel) -> Callable[[bytes], Any]:
        schema = self._schema(channel)
        why = _unsupported(channel, schema)
        error = None
        if not why:
            for factory in self._factories:
                try:
                    dec = factory.decoder_for(channel.message_encoding, schema)
                except Exception as e:  # schema text from the file: any parser error is bad input
                    error = f"schema {schema.name if schema else ''!r} cannot be parsed: {e}"
                    break
                if dec is not None:
                    reading = self._reading(channel)
                    return dec if reading is None else lambda data: reading.convert(dec(data))
        error = error or f"cannot decode: {why}"

        def refuse(data: bytes) -> Any:
            raise SourceError(error, file=str(self.path), topic=channel.topic)
        return refuse

    def _in_file_order(self, topics: list[str] | None, start_ns: int | None, end_ns: int | None
                       ) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """The matching messages in file order, one chunk in memory at a time.

        mcap's own `SeekingReader.iter_messages(log_time_order=False)` (1.6) queues the
        messages of every matching chunk before it yields the first: a whole recording's
        images in memory. Without chunk indexes its linear scan streams, so it is used.
        """
        s = self._summary
        if s is None or not s.chunk_indexes:
            yield from self._reader.iter_messages(topics=topics, starting_at=start_ns, ending_before=end_ns,
                                                  log_time_order=False)
            return
        wanted = None if topics is None else {cid for cid, c in s.channels.items() if c.topic in topics}
        for ci in sorted(s.chunk_indexes, key=lambda c: c.chunk_start_offset):
            if (start_ns is not None and ci.message_end_time < start_ns) or (
                    end_ns is not None and ci.message_start_time >= end_ns):
                continue
            if wanted is not None and ci.message_index_offsets and not wanted & ci.message_index_offsets.keys():
                continue
            self._file.seek(ci.chunk_start_offset + 1 + 8)     # past the record's opcode and length
            for record in breakup_chunk(Chunk.read(ReadDataStream(self._file)), validate_crc=True):
                if not isinstance(record, Message) or (wanted is not None and record.channel_id not in wanted):
                    continue
                if (start_ns is not None and record.log_time < start_ns) or (
                        end_ns is not None and record.log_time >= end_ns):
                    continue
                channel = s.channels[record.channel_id]
                yield s.schemas.get(channel.schema_id) if channel.schema_id else None, channel, record

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None, check_types: bool = True
                 ) -> Iterator[tuple[str, str, int, bytes, Callable[[bytes], Any]]]:
        """(topic, msgtype, log_time_ns, payload, decode) in file order (as recorded), each topic
        read once. Not re-sorted by log time: a message logged out of order keeps its place, so
        the stream checks see its time go backwards instead of losing it silently.

        With `check_types`, a topic whose message type changes raises SourceError at the
        first message of the second type.
        """
        topics = None if topics is None else list(topics)
        types: dict[str, str] = {}
        log_ns = None
        try:
            records = (self._salvaged_messages(topics, start_ns, end_ns) if self._reader is None else
                       self._in_file_order(topics, start_ns, end_ns))
            for _, channel, message in records:
                log_ns = message.log_time
                msgtype = self._msgtype(channel)
                first = types.setdefault(channel.topic, msgtype)
                if first != msgtype and check_types:
                    raise SourceError(f"message type changes from {first} to {msgtype}",
                                      file=str(self.path), topic=channel.topic, time_ns=log_ns)
                yield channel.topic, msgtype, log_ns, message.data, self.decoder(channel)
        except CONTAINER_ERRORS as e:
            where = "before the first message" if log_ns is None else f"after the message at {log_ns / 1e9:.6f}s"
            raise SourceError(f"corrupt MCAP data {where}: {e}", file=str(self.path), time_ns=log_ns) from None

