"""Shared pieces of the reliability suite: paths, tree hashing."""
from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))          # the real-writer factories live there
RESULTS = REPO / "benchmarks" / "results"

from wp_data.outputs import sha256_file as sha256  # noqa: E402  (one file-hash helper)


def tree_hashes(root: Path) -> dict[str, str]:
    """relative path -> sha256 of every file under root (empty dict if root is missing)."""
    root = Path(root)
    if root.is_file():
        return {root.name: sha256(root)}
    return {str(p.relative_to(root)): sha256(p) for p in sorted(root.rglob("*")) if p.is_file()} if root.exists() else {}


def mcap_with_backwards_log_time(src: Path, dst: Path, topic: str, back_ms: float = 30.0) -> int:
    """Copy an MCAP in file order, logging `topic`'s middle message `back_ms` before the
    message ahead of it (a clock step back on the recording machine). Returns that log time."""
    from mcap.reader import make_reader
    from mcap.writer import Writer
    with open(src, "rb") as f:
        records = [(s, c, m) for s, c, m in make_reader(f).iter_messages(log_time_order=False)]
    mine = [i for i, (_, c, _) in enumerate(records) if c.topic == topic]
    k = mine[len(mine) // 2]
    new_time = records[mine[len(mine) // 2 - 1]][2].log_time - int(back_ms * 1e6)
    schemas, channels = {}, {}
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start()
        for i, (s, c, m) in enumerate(records):
            if s.id not in schemas:
                schemas[s.id] = w.register_schema(s.name, s.encoding, s.data)
            if c.id not in channels:
                channels[c.id] = w.register_channel(c.topic, c.message_encoding, schemas[s.id], c.metadata)
            t = new_time if i == k else m.log_time
            w.add_message(channels[c.id], t, m.data, t if i == k else m.publish_time, m.sequence)
        w.finish()
    return new_time
