"""The one set of argparse types for every number typed on the `wp-data` command line.

Each type parses a finite number inside a stated range and refuses anything else where it is
parsed, before any work: NaN, inf, a value out of range or an over-long string is argparse's
one-line error (exit 2) with the range in it. Every numeric option of every command uses one of
these (tests/test_typed_numbers.py walks the parser and fails on a numeric option that does
not). Limits tied to the machine (threads) or the data (a horizon at most the longest episode)
are checked here as far as they can be known, and again where the data is opened.
"""
from __future__ import annotations

import argparse
import math
import os
import re


MAX_TEXT = 200           # characters of a number, a list of numbers or a range list
MAX_IMAGE_SIZE = 1024    # px a side of shard frames, as the recipe's data.image_size (4096 px: ~8 GB of shards)
MAX_WAM_IMAGE_SIZE = 256  # px a side the tiny WAM sees (all frames are held in memory at this size)
MAX_COUNT = 10_000_000   # steps, rows, episodes: more than any run here makes
MAX_BATCH = 65_536       # examples per batch or request
MAX_HORIZON = 10_000     # steps of an action chunk (500 s at 20 Hz); shards build checks the episodes
MAX_WORKERS = 1024       # processes; the executor caps them by the work and the CPUs
MAX_SEED = 2**32 - 1     # numpy's seed range
MAX_MS = 10_000.0        # camera lag, jitter and clock offset (10 s, as the profile's tolerances)
MAX_DIM = 255            # index of a vector dim (action / state)
MAX_EPISODES = 1_000_000  # an episode index
CPUS = os.cpu_count() or 1


def _shown(text: str) -> str:
    return repr(text if len(text) <= 40 else text[:40] + "...") + (f" ({len(text)} characters)" if len(text) > 40 else "")


class Number:
    """An argparse `type`: an int or a finite float in [lo, hi] (`open_lo`: lo itself excluded),
    optionally a multiple of `multiple_of`. `lo`, `hi` and `kind` say what it accepts."""

    def __init__(self, kind: type, lo: float, hi: float, *, open_lo: bool = False, multiple_of: int | None = None,
                 why: str = ""):
        self.kind, self.lo, self.hi, self.open_lo, self.multiple_of, self.why = kind, lo, hi, open_lo, multiple_of, why
        self.__name__ = kind.__name__          # argparse names the type in its own messages

    def accepts(self, value: float) -> bool:
        return (math.isfinite(value) and (value > self.lo if self.open_lo else value >= self.lo)
                and value <= self.hi and (self.multiple_of is None or value % self.multiple_of == 0))

    def __call__(self, text: str) -> int | float:
        if len(text) > MAX_TEXT:
            raise argparse.ArgumentTypeError(f"{_shown(text)} is not a number")
        try:
            value = self.kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{_shown(text)} is not {'an integer' if self.kind is int else 'a number'}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text.strip()} is not a finite number: expected {self.range()}")
        if not self.accepts(value):
            raise argparse.ArgumentTypeError(self.refusal(value))
        return value

    def range(self) -> str:
        lo, hi = (f"{self.lo:g}", f"{self.hi:g}") if self.kind is float else (self.lo, self.hi)
        return f"> {lo} and <= {hi}" if self.open_lo else f"{lo}..{hi}"

    def refusal(self, value: float) -> str:
        shown = f"{value:g}" if self.kind is float else value
        if self.multiple_of is not None and self.lo <= value <= self.hi:
            return f"{shown} is not a multiple of {self.multiple_of}"
        if self.open_lo:
            return f"{shown} is out of range: expected {self.range()}{self.why}"
        side = f">= {self.range().split('..')[0]}" if value < self.lo else f"<= {self.range().split('..')[1]}"
        return f"{shown} is out of range: expected {side} (range {self.range()}){self.why}"


def int_in(lo: int, hi: int, multiple_of: int | None = None, why: str = "") -> Number:
    """An integer in [lo, hi]."""
    return Number(int, lo, hi, multiple_of=multiple_of, why=why)


def finite_float(lo: float, hi: float, *, open_lo: bool = False) -> Number:
    """A finite float in [lo, hi], or (lo, hi] with `open_lo`."""
    return Number(float, lo, hi, open_lo=open_lo)


def count(lo: int = 0, hi: int = MAX_COUNT) -> Number:
    """A count of things (episodes, videos, retries) in [lo, hi]."""
    return int_in(lo, hi)


positive_int = int_in(1, MAX_COUNT)
batch_size = int_in(1, MAX_BATCH)
horizon = int_in(1, MAX_HORIZON)
workers = int_in(1, MAX_WORKERS)
seed = int_in(0, MAX_SEED)
port = int_in(0, 65535)                       # 0: any free port
threads = int_in(1, CPUS, why=f": this machine has {CPUS} CPUs")
image_size = int_in(8, MAX_IMAGE_SIZE)
wam_image_size = int_in(8, MAX_WAM_IMAGE_SIZE, multiple_of=8)
probability = finite_float(0.0, 1.0)
learning_rate = finite_float(0.0, 1.0, open_lo=True)
seconds = finite_float(0.0, 3600.0, open_lo=True)     # a timeout
megabytes = finite_float(0.0, 4096.0, open_lo=True)   # a request cap
milliseconds = finite_float(0.0, MAX_MS)
signed_milliseconds = finite_float(-MAX_MS, MAX_MS)


class Checked:
    """An argparse `type` for text holding numbers (`6,13`, `0-9,12`, `agentview=35`): each
    number must pass `number` (a `Number`, whose lo/hi it shows). `parse` turns the text into the
    value the command gets; by default the text itself, for the command's own parser."""

    def __init__(self, number: Number, pattern: str, example: str, parse=None, words: tuple[str, ...] = ()):
        self.number, self.pattern, self.example, self.parse, self.words = number, re.compile(pattern), example, parse, words
        self.lo, self.hi, self.kind = number.lo, number.hi, number.kind
        self.__name__ = "list"

    def __call__(self, text: str):
        if text.strip().lower() in self.words:
            return self.parse(text) if self.parse else text
        if len(text) > MAX_TEXT or not self.pattern.fullmatch(text.strip()):
            raise argparse.ArgumentTypeError(f"{_shown(text)}: expected {self.example}")
        for part in re.findall(r"[0-9.]+", text):
            self.number(part)        # the first number out of range is the message
        return self.parse(text) if self.parse else text


def _dims(text: str) -> list[int]:
    return [] if text.strip().lower() == "none" else [int(t) for t in text.split(",") if t.strip()]


# action dims left unscaled (shards build --action-skip): 6 or 6,13, or none; the dataset's
# action size is checked where it is opened
dim_list = Checked(int_in(0, MAX_DIM), r"[0-9]+(\s*,\s*[0-9]+)*", "dims like 6 or 6,13, or 'none'",
                   parse=_dims, words=("none",))
# episode indices like 0-9,12 (precompute --episodes); the command parses the text
episode_list = Checked(int_in(0, MAX_EPISODES), r"[0-9]+(-[0-9]+)?(,[0-9]+(-[0-9]+)?)*", "a list like 0-9,12")
# a camera lag in ms for every camera (35) or per camera (CAMERA=35,OTHER=5)
camera_ms = Checked(milliseconds, r"([0-9.]+|[A-Za-z_][\w]*=[0-9.]+(\s*,\s*[A-Za-z_][\w]*=[0-9.]+)*)",
                    "35 or CAMERA=35,OTHER=5 (ms, 0..10000)")

X26X_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow")


class _Preset(Number):
    """A video encoder speed preset: 0..13 (libsvtav1) or a libx264/x265 name."""

    def __call__(self, text: str) -> int | str:
        if text in X26X_PRESETS:
            return text
        try:
            return super().__call__(text)
        except argparse.ArgumentTypeError as e:
            raise argparse.ArgumentTypeError(f"{e}; or a name: {', '.join(X26X_PRESETS)}") from None


class _Crf(Number):
    """A quality (crf); an integral one stays an int: libsvtav1 takes no "30.0"."""

    def __call__(self, text: str) -> int | float:
        value = super().__call__(text)
        return int(value) if value.is_integer() else value


encoder_preset = _Preset(int, 0, 13)
crf = _Crf(float, 0.0, 63.0)
gop = int_in(1, 10_000)
