"""argparse types that range-check a number where it is parsed, the valid range in the message."""
from __future__ import annotations

import argparse
from collections.abc import Callable

from wp_data.errors import valid_range

MAX_IMAGE_SIZE = 1024   # px a side of shard frames, as the recipe's data.image_size (4096 px: ~8 GB of shards)


def int_in(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """An argparse `type`: an integer in [lo, hi] (either end open when None)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"{value} is out of range: expected {valid_range(lo, hi)}")
        return value
    parse.__name__ = "int"          # argparse names the type in its own messages
    return parse


positive_int = int_in(1)
