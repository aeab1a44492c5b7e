"""Stages take their executor from their caller: every command's --engine and --workers are
declared in one place (`wp_data.cli.engine`), and no library module builds an Executor but
as a parameter's default, so a new flag or stage cannot slip past the executor's checks."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

from wp_data.cli import build_parser, engine
from wp_data.cli.reference import _commands
from wp_data.core.errors import UserError
from wp_data.core.executor import Executor
from wp_data.pipeline.run import Stage, bind_stage

PACKAGE = Path(__file__).resolve().parents[1] / "wp_data"


def _options(parser) -> set[str]:
    return {o for a in parser._actions for o in a.option_strings}


def test_every_command_with_engine_or_workers_declares_them_through_cli_engine():
    seen = []
    for name, parser in _commands(build_parser()):
        if _options(parser) & {"--engine", "--workers"}:
            seen.append(name)
            assert parser.get_default(engine.MARK), f"{name}: --engine/--workers not declared by wp_data.cli.engine"
            args = parser.parse_args([a for a in _required(parser)])
            assert isinstance(engine.executor(args), Executor)
    # the commands that run items somewhere: a grep would miss a renamed one, this list would not
    assert {"wp-data ingest", "wp-data validate", "wp-data precompute", "wp-data shards build",
            "wp-data sim record", "wp-data eval"} <= set(seen), seen


def _required(parser) -> list[str]:
    """The fewest arguments that parse: each required option or positional given 'x'."""
    out = []
    for a in parser._actions:
        if a.required and a.option_strings:
            out += [a.option_strings[0], "x"]
        elif not a.option_strings and a.nargs not in ("*", "?", 0) and a.dest != "help":
            out += ["x"] * (a.nargs if isinstance(a.nargs, int) else 1)
    return out


def test_no_library_module_builds_an_executor_but_as_a_default():
    for f in PACKAGE.rglob("*.py"):
        if f.relative_to(PACKAGE).as_posix() in ("core/executor.py", "cli/engine.py"):
            continue
        tree = ast.parse(f.read_text())
        defaults = {id(d) for node in ast.walk(tree) if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
                    for d in node.args.defaults + node.args.kw_defaults if d is not None}
        defaults |= {id(node.value) for node in ast.walk(tree)   # a dataclass field's default
                     if isinstance(node, ast.AnnAssign) and node.value is not None}
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "Executor":
                assert id(node) in defaults and not node.args and not node.keywords, \
                    f"{f}:{node.lineno}: builds an Executor; take one from the caller"


def test_a_pipeline_stage_gets_its_executor_from_a_mapping():
    stage = Stage(name="ingest", call="wp_data.ingest.run:ingest",
                  args={"sources": ["a"], "out": "b", "executor": {"workers": 2}})
    _, typed = bind_stage(stage, stage.args)
    assert typed["executor"] == Executor(workers=2)
    for bad, said in [({"workers": 0}, "--workers must be at least 1"), ({"wrokers": 2}, "wrokers"),
                      ({"engine": "slurm"}, "--engine must be one of")]:
        with pytest.raises(UserError, match=said) as e:
            bind_stage(stage, {**stage.args, "executor": bad})
        assert "pipeline stage 'ingest'" in str(e.value)
