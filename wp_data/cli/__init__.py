"""The `wp-data` command line: argparse over the library's functions, and nothing else.

Every command is registered here, in this package and nowhere else: each module below
adds its commands with `register(cli: Commands)`, and each handler turns its arguments
into one library call and prints what it returned. No library module imports this
package; a pipeline file calls the same functions directly. Exit codes everywhere: 0 ok,
1 findings at or above --fail-on / a failed run, 2 bad input (cannot be read, --strict
quarantine). Heavy imports (torch, lerobot) happen inside handlers, so `--help` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from pathlib import Path

# The modules of this package that add commands, in help order.
COMMAND_MODULES = [
    "wp_data.cli.ingest",      # ingest, inspect
    "wp_data.cli.validate",    # validate
    "wp_data.cli.sim",         # sim record, eval, serve policy
    "wp_data.cli.wam",         # wam train, serve wam, precompute
    "wp_data.cli.cache",       # cache ...
    "wp_data.cli.hub",         # hub push, hub pull
    "wp_data.cli.train",       # shards build, train
    "wp_data.cli.pipeline",    # run, demo, summarize, probe, schemas
]


def output_path(text: str) -> Path:
    """The argparse type of every argument that names a file or folder the command writes
    (--out, --json, --html, --write-profile). It is the declaration: a test walks every command
    and fails on an output-looking argument without it. The command itself applies the output
    rule (`wp_data.core.outputs`: never an input, never a user's file)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("an empty path: name the file or folder to write")
    return Path(text)


class DefaultsHelp(argparse.ArgumentDefaultsHelpFormatter):
    """--help shows each option's default, except where there is none to show (None, off)."""

    def _get_help_string(self, action):
        if action.default in (None, False) or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


class Commands:
    """Hands out (nested) subparsers so two modules can share a group like `serve`."""

    def __init__(self, parser: argparse.ArgumentParser):
        self._root = parser.add_subparsers(dest="command", metavar="COMMAND")
        self._groups: dict[str, argparse._SubParsersAction] = {}
        self.parsers: list[argparse.ArgumentParser] = []

    def add(self, name: str, handler, help: str, group: str | None = None) -> argparse.ArgumentParser:
        parent = self._root if group is None else self._group(group)
        p = parent.add_parser(name, help=help, description=help, formatter_class=DefaultsHelp)
        self.parsers.append(p)
        p.set_defaults(handler=handler)
        return p

    def _group(self, name: str) -> argparse._SubParsersAction:
        if name not in self._groups:
            g = self._root.add_parser(name, help=f"{name} subcommands")
            self._groups[name] = g.add_subparsers(dest=f"{name}_command", metavar="SUBCOMMAND",
                                                  required=True)
        return self._groups[name]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="wp-data", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    cli = Commands(parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(cli)
    for p in cli.parsers:
        for action in p._actions:       # an option without help text still shows its default
            if action.help is None and action.default not in (None, False, argparse.SUPPRESS):
                action.help = "default: %(default)s"
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")
    from wp_data.core.malloc import limit_arenas
    limit_arenas()     # before any thread starts: hours of frames must not fragment the heap
    parser = build_parser()
    try:
        args, extra = parser.parse_known_args(argv)
    except SystemExit as e:   # a refused argument (rc 2, argparse's message) or --help (rc 0)
        return int(e.code or 0)
    # key=value overrides may follow options (`train --recipe R --out RUN train.steps=9`)
    if extra and isinstance(getattr(args, "overrides", None), list) and all(
            "=" in e and not e.startswith("-") for e in extra):
        args.overrides += extra
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "handler", None):
        parser.print_help()
        return 0
    from wp_data.core.errors import UserError
    try:
        return int(args.handler(args) or 0)
    except UserError as e:
        print(f"wp-data {args.command}: error: {e}", file=sys.stderr)
        return e.exit_code
    except OSError as e:   # disk full, read-only, permissions: one line, not a traceback
        print(f"wp-data {args.command}: error: {e.strerror or e}: {e.filename or ''}".rstrip(": "), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
