"""Errors a user sees as one clear line (no traceback) with a documented exit code."""
from __future__ import annotations


class UserError(Exception):
    """Bad input or a refused operation. exit_code 2 = cannot read / refused input."""

    exit_code = 2

    def __init__(self, message: str, exit_code: int | None = None):
        super().__init__(message)
        if exit_code is not None:
            self.exit_code = exit_code


def valid_range(lo: float | None, hi: float | None = None) -> str:
    """The words for a range: `1..1024`, `>= 1`, `<= 8`."""
    if lo is not None and hi is not None:
        return f"{lo}..{hi}"
    return f">= {lo}" if lo is not None else f"<= {hi}"


def check_range(name: str, value: float, lo: float | None = None, hi: float | None = None) -> None:
    """UserError naming `name`, its value and the valid range when `value` is outside [lo, hi]."""
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise UserError(f"{name} {value} is out of range: expected {valid_range(lo, hi)}")
