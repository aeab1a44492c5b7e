"""Pipeline files: several `wp-data` stages in order, skipped when nothing they depend on changed.

A pipeline file (YAML, schema in `schemas/pipeline.schema.json`) names variables and
stages; each stage is one `wp-data` command line with `{var}` placeholders. A stage's key
hashes its expanded command, the files it reads (`inputs`, by size and mtime) and the key
of the stage before it, so changing one stage reruns it and everything after it; a stage
whose key is unchanged and whose outputs exist is skipped. The key also chains on the
previous stage's outputs as they were when it finished, so a rerun upstream that changes
its files reruns what depends on it. Records live in
`<out>/.pipeline/<stage>.json`.
"""
from __future__ import annotations

import hashlib
import json
import shlex
import shutil
import sys
import time
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from wp_data.errors import UserError
from wp_data.yaml_files import read_mapping, validated


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Truncate(_Model):
    """Cut a file to a fraction of its bytes: the demo's injected corrupt recording."""
    file: str
    keep_fraction: float = Field(0.6, gt=0, lt=1)


class Stage(_Model):
    name: str
    run: str | None = None               # a wp-data command line, e.g. "ingest {out}/rec --out {out}/ds"
    truncate: Truncate | None = None
    inputs: list[str] = []                # files/folders read besides earlier stages' outputs
    outputs: list[str] = []               # must exist for the stage to count as done
    clean: list[str] = []                 # folders removed before the stage (re)runs
    ok_exit: list[int] = [0]              # exit codes that do not stop the pipeline


class PipelineFile(_Model):
    name: str
    description: str = ""
    out: str = "out"
    vars: dict[str, str | int | float | bool] = {}
    presets: dict[str, dict[str, str | int | float | bool]] = {}
    stages: list[Stage]


def load_pipeline(path: str | Path) -> PipelineFile:
    path = Path(path)
    return validated(PipelineFile, read_mapping(path, "pipeline"), path, "pipeline")


def _expand(text: str, env: dict) -> str:
    try:
        return text.format(**env)
    except KeyError as e:
        raise UserError(f"pipeline: unknown variable {e} in {text!r}") from None


def _files_stamp(paths: list[str]) -> str:
    h = hashlib.sha256()
    for p in paths:
        path = Path(p)
        files = sorted(f for f in path.rglob("*") if f.is_file()) if path.is_dir() else [path]
        for f in files:
            st = f.stat() if f.exists() else None
            h.update(f"{f}|{st.st_size if st else -1}|{st.st_mtime_ns if st else -1}\n".encode())
    return h.hexdigest()


def run_pipeline(path: str | Path, out: str | None = None, preset: str | None = None,
                 overrides: dict[str, str] | None = None, only: list[str] | None = None,
                 force: bool = False) -> list[dict]:
    """Run the stages in order; returns one record per stage (ran / skipped, seconds, exit)."""
    from wp_data.cli import main as wp_main

    spec = load_pipeline(path)
    env = dict(spec.vars)
    if preset:
        if preset not in spec.presets:
            raise UserError(f"pipeline {path}: no preset {preset!r}; have {sorted(spec.presets)}")
        env.update(spec.presets[preset])
    env.update(overrides or {})
    env["out"] = out or str(env.get("out", spec.out))
    env.setdefault("here", str(Path(path).resolve().parent))   # the pipeline file's folder
    state = Path(env["out"]) / ".pipeline"
    state.mkdir(parents=True, exist_ok=True)
    previous_key, records = "", []
    for i, stage in enumerate(spec.stages):
        command = (_expand(stage.run, env) if stage.run else
                   f"(truncate {_expand(stage.truncate.file, env)} to {stage.truncate.keep_fraction:.0%})")
        key = hashlib.sha256("|".join([previous_key, command,
                                       _files_stamp([_expand(p, env) for p in stage.inputs])]).encode()).hexdigest()
        record_path = state / f"{stage.name}.json"
        # this run so far, so a stage like `summarize` reports the stages before it
        (state / "last_run.json").write_text(json.dumps(records, indent=2))
        outputs = [Path(_expand(p, env)) for p in stage.outputs]
        old = json.loads(record_path.read_text()) if record_path.exists() else {}
        selected = only is None or stage.name in only
        if not selected or (not force and old.get("key") == key and all(p.exists() for p in outputs)):
            records.append(dict(old, stage=stage.name, status="skipped" if selected else "not selected"))
            previous_key = hashlib.sha256(f"{key}|{old.get('outputs_stamp', '')}".encode()).hexdigest()
            why = "up to date, skipped" if selected else "not selected (--only)"
            print(f"[{i + 1}/{len(spec.stages)}] {stage.name}: {why}", file=sys.stderr)
            continue
        print(f"[{i + 1}/{len(spec.stages)}] {stage.name}: wp-data {command}", file=sys.stderr)
        start = time.perf_counter()
        for folder in (Path(_expand(p, env)) for p in stage.clean):
            if Path(env["out"]).resolve() not in folder.resolve().parents:
                raise UserError(f"pipeline stage {stage.name!r}: clean: {folder} is outside {env['out']}")
            shutil.rmtree(folder, ignore_errors=True)
        if stage.truncate:
            target = Path(_expand(stage.truncate.file, env))
            if not target.is_file():
                raise UserError(f"pipeline stage {stage.name!r}: no file {target} to truncate")
            data = target.read_bytes()
            target.write_bytes(data[:int(len(data) * stage.truncate.keep_fraction)])
            code = 0
        else:
            code = wp_main(shlex.split(command))
        # what the next stage's key chains on: this stage's key and the outputs it produced
        stamp = _files_stamp([str(p) for p in outputs])
        previous_key = hashlib.sha256(f"{key}|{stamp}".encode()).hexdigest()
        record = {"stage": stage.name, "command": command, "key": key, "exit": code, "outputs_stamp": stamp,
                  "seconds": round(time.perf_counter() - start, 2), "status": "ran"}
        if code not in stage.ok_exit:
            record_path.unlink(missing_ok=True)
            raise UserError(f"pipeline stage {stage.name!r} failed with exit {code}: wp-data {command}",
                            exit_code=1)
        record_path.write_text(json.dumps(record, indent=2))
        records.append(record)
    (state / "last_run.json").write_text(json.dumps(records, indent=2))
    return records


def _parse_sets(pairs: list[str]) -> dict[str, str]:
    out = {}
    for p in pairs:
        if "=" not in p:
            raise UserError(f"--set expects NAME=VALUE, got {p!r}")
        k, v = p.split("=", 1)
        out[k] = v
    return out


def _cmd_run(args) -> int:
    records = run_pipeline(args.pipeline, out=args.out, preset=args.preset, overrides=_parse_sets(args.set),
                           only=args.only.split(",") if args.only else None, force=args.force)
    ran = sum(r["status"] == "ran" for r in records)
    print(f"pipeline done: {ran} stage(s) ran, {len(records) - ran} up to date")
    return 0


def add_run_arguments(p) -> None:
    p.add_argument("--out", help="output folder (the {out} variable)")
    p.add_argument("--preset", help="a named preset of variables from the pipeline file")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="override a variable")
    p.add_argument("--only", help="comma-separated stage names to run (others are skipped)")
    p.add_argument("--force", action="store_true", help="rerun stages even when up to date")


def register(cli) -> None:
    p = cli.add("run", _cmd_run, "run a pipeline file (stages skipped when their inputs did not change)")
    p.add_argument("pipeline", help="e.g. pipelines/demo.yaml")
    add_run_arguments(p)
