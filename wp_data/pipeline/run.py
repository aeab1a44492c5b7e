"""Pipeline files: library functions called in order, skipped when nothing they depend on changed.

A pipeline file (YAML, schema in `schemas/pipeline.schema.json`) names variables and
stages; each stage names a library function (`call: wp_data.ingest.run:ingest`) and its
keyword arguments (`args`), where strings may hold `{var}` placeholders and a string that
is one placeholder alone (`"{episodes}"`) takes the variable's value with its type. The
arguments are checked against the function's signature before any stage runs, and
converted to its annotated types (paths, numbers, dataclass options from mappings) when
the stage runs.

A stage's key hashes its call and expanded arguments, the files it reads (`inputs`, by
size and mtime) and the key of the stage before it, so changing one stage reruns it and
everything after it; a stage whose key is unchanged and whose outputs exist is skipped.
The key also chains on the previous stage's outputs as they were when it finished, so a
rerun upstream that changes its files reruns what depends on it. Records live in
`<out>/.pipeline/<stage>.json`.
"""
from __future__ import annotations

import dataclasses
import hashlib
import importlib
import inspect
import json
import re
import shutil
import sys
import time
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from wp_data.core import outputs as output_rule
from wp_data.core import shipped
from wp_data.core.errors import UserError
from wp_data.core.yaml_files import read_mapping, validated

Value = str | int | float | bool | list[str | int | float | bool]
_WHOLE = re.compile(r"^\{(\w+)\}$")
_ARGUMENTS = ConfigDict(arbitrary_types_allowed=True)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Stage(_Model):
    name: str
    call: str = Field(pattern=r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$",
                      description="the library function, module:function, e.g. wp_data.ingest.run:ingest")
    args: dict[str, Any] = Field({}, description="keyword arguments; strings may hold {var} placeholders")
    inputs: list[str] = []                # files/folders read besides earlier stages' outputs
    outputs: list[str] = []               # must exist for the stage to count as done
    clean: list[str] = []                 # folders removed before the stage (re)runs


class PipelineFile(_Model):
    name: str
    description: str = ""
    out: str = "out"
    vars: dict[str, Value] = {}
    presets: dict[str, dict[str, Value]] = {}
    stages: list[Stage]


def load_pipeline(path: str | Path) -> PipelineFile:
    """The pipeline file at `path`, or the shipped one of that name (`demo`, `pipelines/demo.yaml`)."""
    path = shipped.find(path, "pipelines")
    return validated(PipelineFile, read_mapping(path, "pipeline"), path, "pipeline")


def expand(value: Any, env: dict) -> Any:
    """`value` with `{var}` placeholders filled in, through lists and mappings."""
    if isinstance(value, str):
        if (m := _WHOLE.match(value)) and m.group(1) in env:
            return env[m.group(1)]
        try:
            return value.format(**env)
        except KeyError as e:
            raise UserError(f"pipeline: unknown variable {e} in {value!r}") from None
    if isinstance(value, list):
        return [expand(v, env) for v in value]
    if isinstance(value, dict):
        return {k: expand(v, env) for k, v in value.items()}
    return value


def stage_function(stage: Stage) -> Callable:
    """The function a stage names; UserError when it cannot be imported."""
    module, _, name = stage.call.partition(":")
    try:
        fn = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise UserError(f"pipeline stage {stage.name!r}: cannot find {stage.call}: {e}") from None
    if not callable(fn):
        raise UserError(f"pipeline stage {stage.name!r}: {stage.call} is not a function")
    return fn


def bind_stage(stage: Stage, args: dict) -> tuple[Callable, dict]:
    """The stage's function and its arguments converted to the annotated types (a path
    from text, a dataclass of options from a mapping); UserError naming the stage and the
    argument when one is not the function's or does not convert."""
    fn = stage_function(stage)
    where = f"pipeline stage {stage.name!r}: {stage.call}"
    try:
        inspect.signature(fn).bind(**args)
        hints = typing.get_type_hints(fn)
    except (TypeError, NameError) as e:
        raise UserError(f"{where}: {e}") from None
    typed, problems = {}, []
    for name, value in args.items():
        try:
            typed[name] = value if name not in hints else _adapter(hints[name]).validate_python(value)
        except ValidationError as e:
            problems += [f"  {'.'.join(map(str, (name, *err['loc'])))}: {err['msg']}" for err in e.errors()]
        except UserError as e:   # the type's own check (an executor's workers)
            problems.append(f"  {name}: {e}")
    if problems:
        raise UserError(f"{where}: invalid arguments:\n" + "\n".join(problems))
    return fn, typed


def _adapter(hint) -> TypeAdapter:
    """A converter to `hint`; a dataclass (an `Executor`) brings its own config."""
    if dataclasses.is_dataclass(hint):
        return TypeAdapter(hint)
    return TypeAdapter(hint, config=_ARGUMENTS)


def call_stage(stage: Stage, fn: Callable, typed: dict) -> Any:
    """Call the stage's function; its UserError comes back naming the stage."""
    try:
        return fn(**typed)
    except UserError as e:
        raise UserError(f"pipeline stage {stage.name!r}: {e}", exit_code=e.exit_code) from None


def _files_stamp(paths: list[str]) -> str:
    h = hashlib.sha256()
    for p in paths:
        path = Path(p)
        files = sorted(f for f in path.rglob("*") if f.is_file()) if path.is_dir() else [path]
        for f in files:
            st = f.stat() if f.exists() else None
            h.update(f"{f}|{st.st_size if st else -1}|{st.st_mtime_ns if st else -1}\n".encode())
    return h.hexdigest()


def _described(stage: Stage, args: dict) -> str:
    return f"{stage.call}({', '.join(f'{k}={v!r}' for k, v in args.items())})"


def variables(spec: PipelineFile, path: Path, out: str | None, preset: str | None,
              overrides: dict[str, Any] | None) -> dict:
    """The variables a run sees: the file's, its preset's, the overrides, `out` and `here`."""
    env = dict(spec.vars)
    if preset:
        if preset not in spec.presets:
            raise UserError(f"pipeline {path}: no preset {preset!r}; have {sorted(spec.presets)}")
        env.update(spec.presets[preset])
    env.update(overrides or {})
    env["out"] = str(out or env.get("out", spec.out))
    env.setdefault("here", str(path.resolve().parent))   # the pipeline file's folder
    # a variable may use the others, e.g. profile: "{here}/libero_hdf5.yaml"
    return {k: expand(v, env) for k, v in env.items()}


def run_pipeline(path: str | Path, out: str | None = None, preset: str | None = None,
                 overrides: dict[str, Any] | None = None, only: list[str] | None = None,
                 force: bool = False) -> list[dict]:
    """Run the stages in order; returns one record per stage (ran / skipped, seconds).

    Every stage's function and argument names are checked before the first one runs; a
    stage that raises stops the run with a UserError naming the stage."""
    path = shipped.find(path, "pipelines")
    spec = load_pipeline(path)
    env = variables(spec, path, out, preset, overrides)
    planned = [(stage, expand(stage.args, env)) for stage in spec.stages]
    bound = [bind_stage(stage, args) for stage, args in planned]   # every stage checked before the first runs
    state = Path(env["out"]) / ".pipeline"
    state.mkdir(parents=True, exist_ok=True)
    previous_key, records = "", []
    for i, ((stage, args), (fn, typed)) in enumerate(zip(planned, bound)):
        described = _described(stage, args)
        key = hashlib.sha256("|".join([previous_key, stage.call, json.dumps(args, sort_keys=True, default=str),
                                       _files_stamp([expand(p, env) for p in stage.inputs])]).encode()).hexdigest()
        record_path = state / f"{stage.name}.json"
        # this run so far, so a stage like `summary` reports the stages before it
        output_rule.write_json(state / "last_run.json", records)
        outputs = [Path(expand(p, env)) for p in stage.outputs]
        old = read_record(record_path)
        selected = only is None or stage.name in only
        if not selected or (not force and old.get("key") == key and all(p.exists() for p in outputs)):
            records.append(dict(old, stage=stage.name, status="skipped" if selected else "not selected"))
            previous_key = hashlib.sha256(f"{key}|{old.get('outputs_stamp', '')}".encode()).hexdigest()
            why = "up to date, skipped" if selected else "not selected (--only)"
            print(f"[{i + 1}/{len(spec.stages)}] {stage.name}: {why}", file=sys.stderr)
            continue
        print(f"[{i + 1}/{len(spec.stages)}] {stage.name}: {described}", file=sys.stderr)
        start = time.perf_counter()
        for folder in (Path(expand(p, env)) for p in stage.clean):
            if Path(env["out"]).resolve() not in folder.resolve().parents:
                raise UserError(f"pipeline stage {stage.name!r}: clean: {folder} is outside {env['out']}")
            shutil.rmtree(folder, ignore_errors=True)
        record_path.unlink(missing_ok=True)   # a stage that fails leaves no record of success
        call_stage(stage, fn, typed)
        # what the next stage's key chains on: this stage's key and the outputs it produced
        stamp = _files_stamp([str(p) for p in outputs])
        previous_key = hashlib.sha256(f"{key}|{stamp}".encode()).hexdigest()
        record = {"stage": stage.name, "call": described, "key": key, "outputs": [str(p) for p in outputs],
                  "outputs_stamp": stamp, "seconds": round(time.perf_counter() - start, 2), "status": "ran"}
        output_rule.write_json(record_path, record)   # whole or not at all: a kill never leaves half a record
        records.append(record)
    output_rule.write_json(state / "last_run.json", records)
    return records


def read_record(path: Path) -> dict:
    """A stage's record of success; {} (not done) when absent or damaged.

    A damaged record (cut by a full disk, edited by hand) says nothing reliable about the
    stage, and rerunning a stage is always safe (its output rule replaces or resumes its own
    output), so the stage reruns with a warning naming the file instead of stopping the run."""
    if not path.exists():
        return {}
    try:
        doc = json.loads(path.read_text())
        if not isinstance(doc, dict):
            raise ValueError("not a JSON object")
        return doc
    except (OSError, ValueError) as e:
        print(f"warning: {path}: damaged pipeline record ({e}); running the stage again", file=sys.stderr)
        return {}


def run_stage(path: str | Path, name: str, out: str | None = None, preset: str | None = None,
              overrides: dict[str, Any] | None = None) -> Any:
    """Call stage `name` of a pipeline file now, with the file's variables, and return what
    its function returns; the run's records are neither read nor written."""
    path = shipped.find(path, "pipelines")
    spec = load_pipeline(path)
    env = variables(spec, path, out, preset, overrides)
    stage = next((s for s in spec.stages if s.name == name), None)
    if stage is None:
        raise UserError(f"pipeline {path}: no stage {name!r}; have {[s.name for s in spec.stages]}")
    return call_stage(stage, *bind_stage(stage, expand(stage.args, env)))


def parse_sets(pairs: list[str]) -> dict[str, Any]:
    """NAME=VALUE pairs -> variables. Values stay text (a stage converts them to the
    argument's type), except a YAML flow list such as `[none, camera]`."""
    out = {}
    for p in pairs:
        if "=" not in p:
            raise UserError(f"--set expects NAME=VALUE, got {p!r}")
        k, v = p.split("=", 1)
        if v.startswith("[") and v.endswith("]"):
            try:
                v = yaml.safe_load(v)
            except yaml.YAMLError:
                raise UserError(f"--set {k}: {v!r} is not a list like [a, b]") from None
        out[k] = v
    return out
