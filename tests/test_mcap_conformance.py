"""The MCAP reading-conformance corpus through `wp-data inspect` and the recording source.

../shared/testdata/mcap-conformance holds each variant's expected records as JSON; the
.mcap files there are Git LFS pointers (oid sha256 + size), not the files. So the test
rebuilds every variant it can from its JSON with the `mcap` library's own Writer (the
variant's features -> writer options; "pad" -> 3 extra bytes at the end of the records
the corpus pads) and requires its sha256 to equal the pointer's oid: what we read is then
byte for byte the corpus file, all 416 of them.
"""
from __future__ import annotations

import hashlib
import io
import json
import struct
import zlib
from contextlib import contextmanager
from pathlib import Path

import pytest
from mcap._chunk_builder import ChunkBuilder
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Attachment
from mcap.writer import CompressionType, IndexType, Writer

from wp_data import cli
from wp_data.core.episode import SourceError
from wp_data.core.profile import Profile
from wp_data.sources import recording

CORPUS = Path(__file__).resolve().parents[1].parent / "shared" / "testdata" / "mcap-conformance"
if not CORPUS.is_dir():
    CORPUS = Path("/work/shared/testdata/mcap-conformance")
PAD = b"\x01\xff\xff"
# In "pad" variants these records end with PAD (records inside chunks are not padded);
# found by rebuilding until every sha256 matched.
PADDED = {Opcode.HEADER, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.STATISTICS, Opcode.METADATA,
          Opcode.METADATA_INDEX, Opcode.SUMMARY_OFFSET, Opcode.MESSAGE_INDEX, Opcode.CHUNK_INDEX,
          Opcode.ATTACHMENT, Opcode.ATTACHMENT_INDEX}
INDEXES = {"mx": IndexType.MESSAGE, "chx": IndexType.CHUNK, "ax": IndexType.ATTACHMENT, "mdx": IndexType.METADATA}


def _padded_attachment(self: Attachment, stream: RecordBuilder) -> None:
    """An Attachment record with PAD after its CRC (mcap's own write would cut it off)."""
    body = (struct.pack("<QQ", self.log_time, self.create_time) + _prefixed(self.name)
            + _prefixed(self.media_type) + struct.pack("<Q", len(self.data)) + self.data)
    record = body + struct.pack("<I", zlib.crc32(body)) + PAD
    stream.write(struct.pack("<BQ", Opcode.ATTACHMENT, len(record)) + record)


def _prefixed(text: str) -> bytes:
    raw = text.encode()
    return struct.pack("<I", len(raw)) + raw


@contextmanager
def _padding(enabled: bool):
    """While rebuilding a "pad" variant, records of the PADDED kinds end with PAD."""
    start, finish = RecordBuilder.start_record, RecordBuilder.finish_record
    chunk_init, attachment_write = ChunkBuilder.__init__, Attachment.write

    def start_record(self, opcode):
        self._wp_opcode = opcode
        start(self, opcode)

    def finish_record(self):
        if getattr(self, "_wp_opcode", None) in PADDED and not getattr(self, "_wp_in_chunk", False):
            self.write(PAD)
        finish(self)

    def chunk_builder_init(self, *args, **kwargs):
        chunk_init(self, *args, **kwargs)
        self.record_writer._wp_in_chunk = True
    if enabled:
        RecordBuilder.start_record, RecordBuilder.finish_record = start_record, finish_record
        ChunkBuilder.__init__, Attachment.write = chunk_builder_init, _padded_attachment
    try:
        yield
    finally:
        RecordBuilder.start_record, RecordBuilder.finish_record = start, finish
        ChunkBuilder.__init__, Attachment.write = chunk_init, attachment_write


def _bytes(values: list[str]) -> bytes:
    return bytes(int(v) for v in values)


def rebuild(spec: dict) -> bytes:
    """The variant written by mcap's Writer from its JSON records and feature list."""
    features = set(spec["meta"]["variant"]["features"])
    index = IndexType.NONE
    for name, kind in INDEXES.items():
        if name in features:
            index |= kind
    buf = io.BytesIO()
    with _padding("pad" in features):
        w = Writer(buf, compression=CompressionType.NONE, index_types=index, repeat_channels="rch" in features,
                   repeat_schemas="rsh" in features, use_chunking="ch" in features,
                   use_statistics="st" in features, use_summary_offsets="sum" in features, enable_data_crcs=True)
        header = dict(spec["records"][0]["fields"])
        w.start(profile=header["profile"], library=header["library"])
        seen = set()
        for rec in spec["records"][1:]:
            kind, f = rec["type"], dict(rec["fields"])
            if kind == "DataEnd":
                break
            if kind in ("Schema", "Channel") and (kind, f["id"]) in seen:
                continue
            seen.add((kind, f.get("id")))
            if kind == "Schema":
                w.register_schema(f["name"], f["encoding"], _bytes(f["data"]))
            elif kind == "Channel":
                w.register_channel(f["topic"], f["message_encoding"], int(f["schema_id"]), f["metadata"])
            elif kind == "Message":
                w.add_message(int(f["channel_id"]), int(f["log_time"]), _bytes(f["data"]),
                              int(f["publish_time"]), int(f["sequence"]))
            elif kind == "Attachment":
                w.add_attachment(int(f["create_time"]), int(f["log_time"]), f["name"], f["media_type"],
                                 _bytes(f["data"]))
            elif kind == "Metadata":
                w.add_metadata(f["name"], f["metadata"])
        w.finish()
    return buf.getvalue()


def _pointer_oid(mcap_path: Path) -> str:
    fields = dict(line.split(" ", 1) for line in mcap_path.read_text().splitlines() if " " in line)
    return fields["oid"].split(":", 1)[1]


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> list[tuple[Path, dict]]:
    """(rebuilt file, its JSON) for every variant whose rebuild is byte-identical to the corpus."""
    assert CORPUS.is_dir(), f"conformance corpus missing at {CORPUS}"
    out = tmp_path_factory.mktemp("mcap-conformance")
    files, mismatch = [], []
    for spec_path in sorted(CORPUS.rglob("*.json")):
        spec = json.loads(spec_path.read_text())
        data = rebuild(spec)
        if hashlib.sha256(data).hexdigest() != _pointer_oid(spec_path.with_suffix(".mcap")):
            mismatch.append(spec_path.name)
            continue
        path = out / spec_path.with_suffix(".mcap").name
        path.write_bytes(data)
        files.append((path, spec))
    assert not mismatch, f"rebuilds differ from the corpus: {mismatch}"
    assert len(files) == 416, f"{len(files)} corpus files"
    return files


def _expected(spec: dict) -> dict:
    channels = {}
    for rec in spec["records"]:
        f = dict(rec["fields"])
        if rec["type"] == "Channel":
            channels[f["id"]] = f["topic"]
    topics: dict[str, dict] = {t: {"count": 0, "times": []} for t in channels.values()}
    for rec in spec["records"]:
        if rec["type"] == "Message":
            f = dict(rec["fields"])
            t = topics[channels[f["channel_id"]]]
            t["count"] += 1
            t["times"].append(int(f["log_time"]))
    return topics


def test_inspect_reads_every_corpus_file(corpus, capsys):
    for path, spec in corpus:
        assert cli.main(["inspect", str(path), "--json"]) == 0, path.name
        report = json.loads(capsys.readouterr().out)
        expected = _expected(spec)
        got = {t["topic"]: t for t in report["topics"]}
        assert set(got) == set(expected), path.name
        for topic, exp in expected.items():
            assert got[topic]["count"] == exp["count"], path.name
            if exp["times"]:
                assert (got[topic]["first_ns"], got[topic]["last_ns"]) == (min(exp["times"]), max(exp["times"])), path.name
        assert report["messages"] == sum(e["count"] for e in expected.values()), path.name


def test_made_up_encodings_are_refused_with_one_clear_line(corpus, capsys):
    with_messages = [(p, s) for p, s in corpus if any(r["type"] == "Message" for r in s["records"])]
    assert len(with_messages) > 100
    for path, spec in with_messages:
        with pytest.raises(SourceError) as e:
            recording.read_streams(path, None)
        msg = str(e.value)
        assert "\n" not in msg and str(path) in msg and "not supported" in msg, msg
        assert "example" in msg, msg
    # naming the topic in a profile gives the same refusal through the episode path
    path = next(p for p, _ in with_messages if p.name.startswith("TenMessages-ch-chx-mx-st-sum"))
    profile = Profile.model_validate({"state": [{"topic": "example", "field": "data", "clock": "log"}], "fps": 10})
    with pytest.raises(SourceError, match=r"topic/key example.*encoding 'a'"):
        recording.read_episode(path, "0", profile)
    # and inspect shows the refusal as a note, not a failure
    assert cli.main(["inspect", str(path)]) == 0
    assert "note: example: message encoding 'a'" in capsys.readouterr().out


def test_inspect_on_an_lfs_pointer_is_a_one_line_error(capsys):
    pointer = next(CORPUS.rglob("*.mcap"))
    assert cli.main(["inspect", str(pointer)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "not an MCAP file" in err
