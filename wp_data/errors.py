"""Errors a user sees as one clear line (no traceback) with a documented exit code."""
from __future__ import annotations


class UserError(Exception):
    """Bad input or a refused operation. exit_code 2 = cannot read / refused input."""

    exit_code = 2

    def __init__(self, message: str, exit_code: int | None = None):
        super().__init__(message)
        if exit_code is not None:
            self.exit_code = exit_code
