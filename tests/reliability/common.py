"""Shared pieces of the reliability suite: paths, tree hashing."""
from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))          # the real-writer factories live there
# Tests never write into the checkout: their figures go to a temp folder unless a run asks
# for them, e.g. `WP_RESULTS_DIR=benchmarks/results ./wp test tests/reliability` (docs/reliability.md)
RESULTS = Path(os.environ.get("WP_RESULTS_DIR") or Path(tempfile.gettempdir()) / "wp_data_results")

from wp_data.core.outputs import sha256_file as sha256  # noqa: E402  (one file-hash helper)


def tree_hashes(root: Path) -> dict[str, str]:
    """relative path -> sha256 of every file under root (empty dict if root is missing)."""
    root = Path(root)
    if root.is_file():
        return {root.name: sha256(root)}
    return {str(p.relative_to(root)): sha256(p) for p in sorted(root.rglob("*")) if p.is_file()} if root.exists() else {}


def rewrite_mcap(src: Path, dst: Path, edit) -> None:
    """Copy an MCAP message by message in file order; `edit(i, channel, message)` returns
    the (log_time, data) to write for message i."""
    from mcap.reader import make_reader
    from mcap.writer import Writer
    with open(src, "rb") as f:
        records = list(make_reader(f).iter_messages(log_time_order=False))
    schemas, channels = {}, {}
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start()
        for i, (s, c, m) in enumerate(records):
            if s.id not in schemas:
                schemas[s.id] = w.register_schema(s.name, s.encoding, s.data)
            if c.id not in channels:
                channels[c.id] = w.register_channel(c.topic, c.message_encoding, schemas[s.id], c.metadata)
            t, data = edit(i, c, m)
            w.add_message(channels[c.id], t, data, t if t != m.log_time else m.publish_time, m.sequence)
        w.finish()


def topic_messages(path: Path, topic: str) -> list:
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        return [m for _, c, m in make_reader(f).iter_messages(log_time_order=False) if c.topic == topic]


def mcap_with_backwards_log_time(src: Path, dst: Path, topic: str, back_ms: float = 30.0) -> int:
    """`topic`'s middle message logged `back_ms` before the message ahead of it (a clock
    step back on the recording machine), in its place in the file. Returns that log time."""
    mine = topic_messages(src, topic)
    k = len(mine) // 2
    target, new_time = mine[k].log_time, mine[k - 1].log_time - int(back_ms * 1e6)
    rewrite_mcap(src, dst, lambda i, c, m: (new_time if c.topic == topic and m.log_time == target else m.log_time,
                                            m.data))
    return new_time


def mcap_with_corrupt_jpeg(src: Path, dst: Path, topic: str, frames: int = 3, junk: int = 10) -> list[int]:
    """`frames` consecutive CompressedImage messages mid-way get `junk` bytes before their
    JPEG end marker: libjpeg warns "Corrupt JPEG data: N extraneous bytes" and still returns
    an image. Returns their log times."""
    import struct
    mine = topic_messages(src, topic)
    bad = {m.log_time for m in mine[len(mine) // 2:len(mine) // 2 + frames]}

    def edit(i, c, m):
        if c.topic != topic or m.log_time not in bad:
            return m.log_time, m.data
        soi = m.data.index(b"\xff\xd8")                 # CDR: ..., uint32 length, the JPEG (last field)
        jpeg = m.data[soi:]
        jpeg = jpeg[:-2] + b"\x13" * junk + jpeg[-2:]
        return m.log_time, m.data[:soi - 4] + struct.pack("<I", len(jpeg)) + jpeg
    rewrite_mcap(src, dst, edit)
    return sorted(bad)


def jpeg_bomb(jpeg: bytes, side: int = 30000) -> bytes:
    """`jpeg` with its start-of-frame header claiming side x side pixels (a decompression bomb)."""
    b, i = bytearray(jpeg), 2
    while not (0xC0 <= b[i + 1] <= 0xCF and b[i + 1] not in (0xC4, 0xC8, 0xCC)):
        i += 2 + int.from_bytes(b[i + 2:i + 4], "big")
    b[i + 5:i + 9] = side.to_bytes(2, "big") * 2
    return bytes(b)


def mcap_with_jpeg(src: Path, dst: Path, topic: str, edit_jpeg) -> int:
    """`topic`'s middle CompressedImage message with its JPEG replaced by `edit_jpeg(jpeg)`.
    Returns its log time."""
    import struct
    mine = topic_messages(src, topic)
    target = mine[len(mine) // 2].log_time

    def edit(i, c, m):
        if c.topic != topic or m.log_time != target:
            return m.log_time, m.data
        soi = m.data.index(b"\xff\xd8")                 # CDR: ..., uint32 length, the JPEG (last field)
        jpeg = edit_jpeg(m.data[soi:])
        return m.log_time, m.data[:soi - 4] + struct.pack("<I", len(jpeg)) + jpeg
    rewrite_mcap(src, dst, edit)
    return target
