"""The `wp-data` command line: a thin shell over the library.

Each stage module exposes `register(cli: Commands)` and adds its subcommands; handlers
take the parsed args and return an exit code. Exit codes everywhere: 0 ok, 1 findings at
or above --fail-on / a failed run, 2 bad input (cannot be read, --strict quarantine).
Heavy imports (torch, lerobot) happen inside handlers, so `--help` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

# Stage modules that contribute commands, in help order.
COMMAND_MODULES = [
    "wp_data.ingest",          # ingest
    "wp_data.inspect",         # inspect
    "wp_data.validate.cli",    # validate
    "wp_data.sim.cli",         # sim record, eval, serve policy
    "wp_data.wam.cli",         # wam train, serve wam, precompute, cache, hub
    "wp_data.train.cli",       # shards build, train
    "wp_data.pipeline",        # run
    "wp_data.demo",            # demo, probe, summarize
]


class Commands:
    """Hands out (nested) subparsers so two modules can share a group like `serve`."""

    def __init__(self, parser: argparse.ArgumentParser):
        self._root = parser.add_subparsers(dest="command", metavar="COMMAND")
        self._groups: dict[str, argparse._SubParsersAction] = {}

    def add(self, name: str, handler, help: str, group: str | None = None) -> argparse.ArgumentParser:
        parent = self._root if group is None else self._group(group)
        p = parent.add_parser(name, help=help, description=help)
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
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name and name.startswith(e.name):   # that stage is not built yet
                continue
            raise
        module.register(cli)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "handler", None):
        parser.print_help()
        return 0
    from wp_data.errors import UserError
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


if __name__ == "__main__":
    sys.exit(main())
