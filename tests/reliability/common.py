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
