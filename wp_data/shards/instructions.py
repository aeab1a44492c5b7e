"""The instruction embedding shared by the shards and the runtime."""
from __future__ import annotations

import hashlib
import re

import numpy as np

INSTRUCTION_DIM = 64


def embed_instruction(text: str, dim: int = INSTRUCTION_DIM) -> np.ndarray:
    """A fixed hashed bag of words + character trigrams, L2-normalised.

    Deterministic and dependency-free, so the runtime embeds any instruction string the
    same way the shards did (paraphrases land near their source). A frozen text encoder
    (e.g. a packaged MiniLM) can replace it; the table in the shards is what training uses.
    """
    vec = np.zeros(dim, np.float32)
    text = " ".join(re.findall(r"[a-z0-9]+", text.lower()))
    grams = text.split() + [text[i:i + 3] for i in range(max(0, len(text) - 2))]
    for g in grams:
        h = int.from_bytes(hashlib.sha256(g.encode()).digest()[:8], "little")
        vec[h % dim] += 1.0 if (h >> 32) & 1 else -1.0
    n = np.linalg.norm(vec)
    return vec / n if n > 0 else vec
