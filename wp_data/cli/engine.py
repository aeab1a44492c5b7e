"""--engine and --workers: where a command's items run, declared the one way for every command.

`add_flags(p, ...)` declares them; `executor(args)` is the `Executor` the command hands its
stage (stages never build one). tests/test_cli_engine.py walks the parser: a command with
either flag got it here, so a new one cannot skip the executor's checks.
"""
from __future__ import annotations

import argparse

from wp_data.cli import ranges
from wp_data.core.executor import ENGINES, Executor

MARK = "_executor_flags"


def add_flags(p: argparse.ArgumentParser, workers: str | None = None, engine: str | None = None) -> None:
    """`--workers` (with `workers` as its help) and/or `--engine` (with `engine`)."""
    if workers is not None:
        p.add_argument("--workers", type=ranges.workers, default=1, help=workers)
    if engine is not None:
        p.add_argument("--engine", choices=ENGINES, default="local", help=engine)
    p.set_defaults(**{MARK: True})


def executor(args: argparse.Namespace) -> Executor:
    return Executor(getattr(args, "engine", "local"), getattr(args, "workers", 1))
