"""Pipeline files call library functions: arguments typed from YAML, checked before the
first stage runs, up-to-date stages skipped; the library never imports the CLI."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from wp_data.cli import main
from wp_data.core.errors import UserError
from wp_data.pipeline.run import parse_sets, run_pipeline, run_stage

REPO = Path(__file__).resolve().parents[1]

# a user's own stage functions: a pipeline may call any importable function
STAGES = '''
from dataclasses import dataclass
from pathlib import Path

@dataclass
class Style:
    upper: bool = False
    repeat: int = 1

def write(out: Path, words: list[str], style: Style | None = None) -> Path:
    style = style or Style()
    text = " ".join(w.upper() if style.upper else w for w in words) * style.repeat
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    with open(out.parent / "calls.log", "a") as log:
        log.write(f"{out.name} {type(out).__name__} {type(style.repeat).__name__}\\n")
    return out

def count(src: Path, out: Path) -> int:
    n = len(src.read_text().split())
    out.write_text(str(n))
    return n

def fail(reason: str) -> None:
    from wp_data.core.errors import UserError
    raise UserError(reason)
'''

PIPELINE = '''
name: words
out: out
vars: {repeat: 2, words: [a, b], upper: false}
presets:
  loud: {upper: true}
stages:
  - name: write
    call: user_stages:write
    args: {out: "{out}/words.txt", words: "{words}", style: {upper: "{upper}", repeat: "{repeat}"}}
    outputs: ["{out}/words.txt"]
  - name: count
    call: user_stages:count
    args: {src: "{out}/words.txt", out: "{out}/count.txt"}
    outputs: ["{out}/count.txt"]
'''


@pytest.fixture
def pipeline(tmp_path, monkeypatch):
    (tmp_path / "user_stages.py").write_text(STAGES)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "user_stages", raising=False)
    path = tmp_path / "words.yaml"
    path.write_text(PIPELINE)
    return path


def test_stages_call_functions_with_typed_arguments_and_skip_when_up_to_date(pipeline, tmp_path):
    out = tmp_path / "run"
    records = run_pipeline(pipeline, out=str(out))
    assert [r["status"] for r in records] == ["ran", "ran"]
    # "{repeat}" alone keeps the number; the mapping became the dataclass; text became a Path
    assert (out / "words.txt").read_text() == "a ba b"
    assert (out / "calls.log").read_text() == "words.txt PosixPath int\n"
    assert (out / "count.txt").read_text() == "3"

    assert [r["status"] for r in run_pipeline(pipeline, out=str(out))] == ["skipped", "skipped"]
    # a changed variable reruns the stage that uses it and everything after it
    records = run_pipeline(pipeline, out=str(out), overrides=parse_sets(["words=[x, y, z]"]), preset="loud")
    assert [r["status"] for r in records] == ["ran", "ran"]
    assert (out / "words.txt").read_text() == "X Y ZX Y Z" and (out / "count.txt").read_text() == "5"
    assert json.loads((out / ".pipeline" / "last_run.json").read_text())[0]["stage"] == "write"


def test_a_wrong_argument_stops_the_run_before_any_stage(pipeline, tmp_path):
    text = pipeline.read_text().replace('src: "{out}/words.txt"', 'source: "{out}/words.txt"')
    pipeline.write_text(text)
    with pytest.raises(UserError, match=r"'count'.*missing a required argument: 'src'"):
        run_pipeline(pipeline, out=str(tmp_path / "run"))
    assert not (tmp_path / "run" / "words.txt").exists()

    pipeline.write_text(PIPELINE.replace('repeat: "{repeat}"', 'repeat: many'))
    with pytest.raises(UserError, match=r"(?s)'write'.*style.repeat: Input should be a valid integer"):
        run_pipeline(pipeline, out=str(tmp_path / "run"))


def test_a_failing_stage_is_named_and_not_recorded_as_done(pipeline, tmp_path, capsys):
    pipeline.write_text(PIPELINE + '''
  - name: gate
    call: user_stages:fail
    args: {reason: "findings at error"}
''')
    out = tmp_path / "run"
    assert main(["run", str(pipeline), "--out", str(out)]) == 2
    assert "stage 'gate': findings at error" in capsys.readouterr().err
    assert not (out / ".pipeline" / "gate.json").exists() and (out / ".pipeline" / "count.json").exists()


def test_run_stage_calls_one_stage_without_touching_the_records(pipeline, tmp_path):
    out = tmp_path / "run"
    run_pipeline(pipeline, out=str(out))
    before = (out / ".pipeline" / "last_run.json").read_text()
    assert run_stage(pipeline, "count", out=str(out)) == 3
    assert (out / ".pipeline" / "last_run.json").read_text() == before
    with pytest.raises(UserError, match="no stage 'nope'"):
        run_stage(pipeline, "nope", out=str(out))


def test_no_library_module_imports_the_cli():
    # the CLI imports the library, never the reverse (lazy imports inside functions included)
    offenders = [p.relative_to(REPO) for p in (REPO / "wp_data").rglob("*.py")
                 if "cli" not in p.relative_to(REPO / "wp_data").parts
                 and ("wp_data.cli" in p.read_text() or "from wp_data import cli" in p.read_text())]
    assert offenders == []


def test_every_command_is_registered_in_the_cli_package_only():
    offenders = [p.relative_to(REPO) for p in (REPO / "wp_data").rglob("*.py")
                 if "cli" not in p.relative_to(REPO / "wp_data").parts
                 and ("def register(cli" in p.read_text() or "add_parser(" in p.read_text())]
    assert offenders == []
