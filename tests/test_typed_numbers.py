"""Every number a user types is bounded in one place, and a test enumerates them.

Profile fields: every numeric field of every section of `wp_data.core.profile.Profile`, found by
walking the pydantic models (a new field is enumerated without a line here), is fed NaN, inf,
1e12 and a string longer than any profile string may be; each must be refused by `load_profile`
as a `ProfileError` that names the field, never accepted and never a traceback. A 10 MB profile
is refused before it is parsed (yaml_files.MAX_YAML_BYTES, for recipes and pipelines too).

Command-line options: the argparse tree of every `wp-data` command is walked; an option whose
type is int/float-like must use a type of `wp_data.cli.ranges`, and each is given 0, -1, NaN,
inf, 1e12, a 10 MB string and the values just past its range: what is outside is refused as
argparse's one error line (exit 2) before anything is written; what is inside parses.

Recipe fields: every numeric field of `wp_data.train.recipe.Recipe` is walked like the profile's,
fed NaN, inf, 1e12, -1 and 0; what is outside its declared bounds is one `UserError` naming the
field, what is inside loads. Explicit cases: n_heads must divide d_model, threads are at most
this machine's CPUs, a shards horizon at most the longest episode.
"""
from __future__ import annotations

import typing
from pathlib import Path

import pytest
import yaml
from pydantic import BaseModel

from wp_data.core.profile import MAX_STRING, Profile, ProfileError, load_profile

BAD = {"nan": ".nan", "inf": ".inf", "huge": "1.0e12", "string": None}


def _model(annotation) -> type[BaseModel] | None:
    for a in [annotation, *typing.get_args(annotation)]:
        for b in [a, *typing.get_args(a)]:
            if isinstance(b, type) and issubclass(b, BaseModel):
                return b
    return None


def _numeric(annotation) -> bool:
    flat = [annotation, *typing.get_args(annotation)]
    flat += [c for a in flat for c in typing.get_args(a)]
    return any(a in (int, float) for a in flat) and not any(a is bool for a in flat[:1])


def numeric_fields(model: type[BaseModel] = Profile, path: tuple = ()) -> list[tuple]:
    """(path of keys, annotation) of every numeric field, through every nested section; a list
    of sections is entered at its first item."""
    out = []
    for name, f in model.model_fields.items():
        key = f.alias or name
        sub = _model(f.annotation)
        if sub is not None and sub is not model:
            inner = path + ((key, 0) if typing.get_origin(f.annotation) is list
                            or list in typing.get_args(f.annotation) else (key,))
            out += numeric_fields(sub, inner)
        elif _numeric(f.annotation) and name != "validate_":
            out.append((path + (key,), f.annotation))
    return out


def _minimal(path: tuple) -> dict:
    """The smallest profile that reaches `path` (required keys of the sections on the way)."""
    doc: dict = {"cameras": [{"name": "front", "topic": "/front"}], "state": [{"topic": "/joint_states"}],
                 "gripper": {"topic": "/gripper", "open": 0.04, "closed": 0.0},
                 "action": {"from": "command", "topic": "/cmd"},
                 "depth": {"cameras": [{"name": "depth", "topic": "/depth"}]},
                 "align": {"overrides": {"front": {"policy": "hold"}}}}
    if path[0] == "action" and "also" in path:
        doc["action"]["also"] = [{"topic": "/cmd_vel"}]
    return doc


def _set(doc: dict, path: tuple, value) -> None:
    node = doc
    for k in path[:-1]:
        if isinstance(k, int):
            node = node[k]
            continue
        node = node.setdefault(k, {} if not isinstance(node, list) else None)
    node[path[-1]] = value


FIELDS = numeric_fields()


def test_the_walk_finds_the_fields_it_must():
    paths = {".".join(map(str, p)) for p, _ in FIELDS}
    for expected in ("fps", "gripper.open", "cameras.0.latency_ms", "align.tolerance_ms",
                     "action.gripper_open", "filters.noops.arm_dims", "depth.max"):
        assert expected in paths, sorted(paths)


@pytest.mark.parametrize("bad", list(BAD))
@pytest.mark.parametrize("path", [p for p, _ in FIELDS], ids=lambda p: ".".join(map(str, p)))
def test_every_profile_number_refuses_what_no_rig_has(path, bad, tmp_path):
    doc = _minimal(path)
    _set(doc, path, "x" * (MAX_STRING + 1) if bad == "string" else "@@")
    text = yaml.safe_dump(doc, sort_keys=False)
    if bad != "string":
        text = text.replace("'@@'", BAD[bad])
    f = tmp_path / "p.yaml"
    f.write_text(text)
    with pytest.raises(ProfileError) as e:
        load_profile(f)
    msg = str(e.value)
    assert len(msg) < 2000, msg[:300]
    assert "Traceback" not in msg
    assert str(path[-1]) in msg, msg


def test_a_good_profile_still_loads(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text(yaml.safe_dump(_minimal(("fps",)) | {"fps": 30}))
    assert load_profile(f).fps == 30


def test_two_cameras_of_one_name_are_refused(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text(yaml.safe_dump({"cameras": [{"name": "front", "topic": "/a"}, {"name": "front", "topic": "/b"}]}))
    with pytest.raises(ProfileError, match="front"):
        load_profile(f)


def test_a_10mb_profile_is_refused_before_it_is_parsed(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("task:\n  text: " + "x" * 10_000_000 + "\n")
    with pytest.raises(ProfileError, match="over the 1 MB"):
        load_profile(f)


def test_a_string_longer_than_any_profile_string_is_refused(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text(yaml.safe_dump({"task": {"text": "x" * (MAX_STRING + 1)}}))
    with pytest.raises(ProfileError, match="task.text"):
        load_profile(f)


# ---------------------------------------------------------------- command-line options

import argparse  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import time  # noqa: E402

import annotated_types  # noqa: E402

from wp_data.cli import build_parser, main, ranges  # noqa: E402
from wp_data.core.errors import UserError  # noqa: E402

RANGES_TYPES = (ranges.Number, ranges.Checked)
TEN_MB = "9" * 10_000_000
CPUS = os.cpu_count() or 1


def _looks_numeric(type_) -> bool:
    """An argparse type that is int/float, or turns "3" into a number or a list of numbers."""
    if type_ in (int, float):
        return True
    if type_ is None or isinstance(type_, RANGES_TYPES) or not callable(type_):
        return False
    try:
        value = type_("3")
    except Exception:
        return False
    values = value if isinstance(value, (list, tuple)) else [value]
    return bool(values) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def commands(parser: argparse.ArgumentParser, words: tuple = ()) -> list[tuple[tuple, argparse.ArgumentParser]]:
    """(command words, parser) of every command, subcommands included."""
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out += commands(sub, words + (name,))
    return out + ([(words, parser)] if words and not any(
        isinstance(a, argparse._SubParsersAction) for a in parser._actions) else [])


def numeric_options(parser: argparse.ArgumentParser) -> list[tuple[tuple, argparse.ArgumentParser, argparse.Action]]:
    """(command words, its parser, action) of every option typed with a ranges type or int/float-like."""
    return [(words, p, a) for words, p in commands(parser) for a in p._actions
            if isinstance(a.type, RANGES_TYPES) or _looks_numeric(a.type)]


def _name(words, action) -> str:
    return " ".join(words) + " " + (action.option_strings[-1] if action.option_strings else action.dest)


OPTIONS = numeric_options(build_parser())
OPTION_IDS = [_name(w, a) for w, _, a in OPTIONS]


def test_the_cli_walk_finds_the_options_it_must():
    for expected in ("wam train --threads", "wam train --lr", "wam train --image-size", "wam train --width",
                     "serve wam --threads", "shards build --horizon", "shards build --action-skip",
                     "precompute --in-flight", "precompute --retries", "precompute --episodes", "ingest --crf",
                     "ingest --preset", "sim record --camera-lag-ms", "eval --video", "serve policy --port",
                     "train --smoke-steps", "probe --image-size", "validate --sample"):
        assert expected in OPTION_IDS, sorted(OPTION_IDS)


def test_every_numeric_option_uses_a_ranges_type():
    untyped = [i for i, (_, _, a) in zip(OPTION_IDS, OPTIONS) if not isinstance(a.type, RANGES_TYPES)]
    assert untyped == [], f"numeric options without a wp_data.cli.ranges type: {untyped}"
    unbounded = [i for i, (_, _, a) in zip(OPTION_IDS, OPTIONS) if a.type.lo is None or a.type.hi is None]
    assert unbounded == []


def test_an_undeclared_numeric_option_is_found():
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers().add_parser("stage")
    sub.add_argument("--count", type=int)
    sub.add_argument("--rate", type=float)
    sub.add_argument("--dims", type=lambda t: [int(x) for x in t.split(",")])
    sub.add_argument("--name")
    sub.add_argument("--bounded", type=ranges.positive_int)
    found = {_name(w, a): isinstance(a.type, RANGES_TYPES) for w, _, a in numeric_options(parser)}
    assert found == {"stage --count": False, "stage --rate": False, "stage --dims": False, "stage --bounded": True}


def _inside(type_, text: str) -> bool:
    """What the option's declared range says of `text` (not asking the type itself)."""
    if len(text) > ranges.MAX_TEXT:
        return False
    try:
        value = int(text) if type_.kind is int else float(text)
    except ValueError:
        return False
    lo_ok = value > type_.lo if getattr(type_, "number", type_).open_lo else value >= type_.lo
    multiple = getattr(type_, "multiple_of", None)
    return math.isfinite(value) and lo_ok and value <= type_.hi and (multiple is None or value % multiple == 0)


def _argv(words: tuple, parser: argparse.ArgumentParser, tmp: Path) -> list[str]:
    """The command with its required arguments pointed at paths in `tmp` that do not exist."""
    argv = list(words)
    for a in parser._actions:
        if a.option_strings and a.required:
            argv += [a.option_strings[-1], a.choices[0] if a.choices else str(tmp / "no" / a.dest)]
        elif not a.option_strings and a.nargs not in ("*", "?") and a.dest != "help":
            argv.append(str(tmp / "no" / a.dest))
    return argv


@pytest.mark.parametrize("words, parser, action", OPTIONS, ids=OPTION_IDS)
def test_every_numeric_option_refuses_what_is_out_of_its_range(words, parser, action, tmp_path, monkeypatch,
                                                               capsys):
    monkeypatch.chdir(tmp_path)        # a relative default output would land here, and be seen
    type_, flag = action.type, action.option_strings[-1]
    if not isinstance(type_, RANGES_TYPES):
        pytest.fail(f"{_name(words, action)}: a numeric option without a wp_data.cli.ranges type")
    values = ["0", "-1", "nan", "inf", "1e12", TEN_MB, str(type_.hi + 1), str(type_.lo - 1)]
    base = _argv(words, parser, tmp_path)
    start = time.perf_counter()
    for value in values:
        shown = value[:20]
        if _inside(type_, value):       # parses; the command is not run (it would do the work)
            build_parser().parse_known_args(base + [flag, value])
            continue
        assert main(base + [flag, value]) == 2, shown
        out, err = capsys.readouterr()
        lines = err.strip().splitlines()
        assert "Traceback" not in err and out == "", shown
        assert [line for line in lines if "error:" in line] == [lines[-1]], (shown, err[-500:])
        assert flag in lines[-1] and len(lines[-1]) < 300, (shown, lines[-1][:300])
        assert list(tmp_path.iterdir()) == [], f"{shown}: left {list(tmp_path.iterdir())}"
    assert time.perf_counter() - start < 10


def test_the_failures_of_the_issue_are_one_line_each(tmp_path, capsys):
    """`wam train --lr nan|-1`, `--width 0`, `--image-size 0|4|100000`, `--threads 0|10000`,
    `shards build --action-skip 99|-1`, `precompute --in-flight 0`, `--retries -1`."""
    wam = ["wam", "train", str(tmp_path / "ds"), "--out", str(tmp_path / "wam")]
    pre = ["precompute", str(tmp_path / "ds"), "--wam", str(tmp_path / "w"), "--out", str(tmp_path / "c")]
    cases = [(wam + ["--lr", "nan"], "nan is not a finite number"), (wam + ["--lr", "-1"], "> 0 and <= 1"),
             (wam + ["--width", "0"], ">= 1"), (wam + ["--image-size", "0"], ">= 8"),
             (wam + ["--image-size", "4"], ">= 8"), (wam + ["--image-size", "100000"], "<= 256"),
             (wam + ["--image-size", "36"], "not a multiple of 8"),
             (wam + ["--threads", "0"], ">= 1"), (wam + ["--threads", "10000"], f"this machine has {CPUS} CPUs"),
             (["shards", "build", str(tmp_path / "ds"), "--out", str(tmp_path / "s"), "--action-skip", "-1"],
              "expected dims like 6"),
             (["shards", "build", str(tmp_path / "ds"), "--out", str(tmp_path / "s"), "--action-skip", "999"],
              "<= 255"),
             (pre + ["--in-flight", "0"], ">= 1"), (pre + ["--retries", "-1"], ">= 0"),
             (pre + ["--episodes", "0-99999999999"], "<= 1000000")]
    for argv, words in cases:
        assert main(argv) == 2, argv
        last = capsys.readouterr().err.strip().splitlines()[-1]
        assert words in last, (argv[-2:], last)
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- recipe fields

from wp_data.train import recipe as recipe_module  # noqa: E402
from wp_data.train.recipe import Recipe, load_recipe  # noqa: E402

TINY = "train/tiny_cpu.yaml"
RECIPE_BAD = {"nan": ".nan", "inf": ".inf", "huge": "1.0e+12", "minus_one": "-1", "zero": "0"}
# bounds a validator holds rather than the field's declaration: this machine's CPUs, dims of a vector
VALIDATOR_BOUNDS = {"train.threads": (1, CPUS), "data.normalization.action_skip": (0, recipe_module.MAX_DIM),
                    "data.normalization.state_skip": (0, recipe_module.MAX_DIM)}


def _bounds(field) -> tuple[float | None, float | None, bool, bool]:
    """(lo, hi, lo_open, hi_open) from a pydantic field's constraints, or those of its items."""
    metadata = list(field.metadata)
    for arg in typing.get_args(field.annotation):       # tuple[Beta, Beta], list[Channels]
        metadata += [m for a in [arg, *typing.get_args(arg)] for m in getattr(a, "__metadata__", ())]
        metadata += [m for a in [arg, *typing.get_args(arg)] for f in getattr(a, "__metadata__", ())
                     for m in getattr(f, "metadata", ())]
    lo = hi = None
    lo_open = hi_open = False
    for m in metadata:
        if isinstance(m, annotated_types.Ge):
            lo = m.ge
        elif isinstance(m, annotated_types.Gt):
            lo, lo_open = m.gt, True
        elif isinstance(m, annotated_types.Le):
            hi = m.le
        elif isinstance(m, annotated_types.Lt):
            hi, hi_open = m.lt, True
    return lo, hi, lo_open, hi_open


def recipe_fields() -> list[tuple[str, tuple]]:
    """(dotted key, bounds) of every numeric recipe field."""
    out = []
    for path, _ in numeric_fields(Recipe):
        key = ".".join(map(str, path))
        model = Recipe
        for part in path[:-1]:
            model = _model(model.model_fields[part].annotation)
        field = model.model_fields[path[-1]]
        lo, hi, lo_open, hi_open = _bounds(field)
        if key in VALIDATOR_BOUNDS:
            lo, hi = VALIDATOR_BOUNDS[key]
        out.append((key, (lo, hi, lo_open, hi_open), field.annotation))
    return out


RECIPE_FIELDS = recipe_fields()


def test_the_recipe_walk_finds_the_fields_it_must_and_each_is_bounded():
    keys = {k for k, _, _ in RECIPE_FIELDS}
    for expected in ("data.image_size", "data.horizon", "model.d_model", "model.n_heads", "model.conv_channels",
                     "model.condition_dropout", "train.lr", "train.betas", "train.threads", "train.ema_decay",
                     "data.normalization.action_skip"):
        assert expected in keys, sorted(keys)
    unbounded = [k for k, (lo, hi, _, _), _ in RECIPE_FIELDS if lo is None or hi is None]
    assert unbounded == [], f"recipe numbers without both bounds: {unbounded}"


def _override(key: str, annotation, text: str) -> str:
    if key.endswith("betas"):
        return f"{key}=[{text}, 0.95]"
    flat = [annotation, *typing.get_args(annotation)]
    return f"{key}=[{text}]" if any(typing.get_origin(a) is list or a is list for a in flat) else f"{key}={text}"


@pytest.mark.parametrize("bad", list(RECIPE_BAD))
@pytest.mark.parametrize("key, bounds, annotation", RECIPE_FIELDS, ids=[k for k, _, _ in RECIPE_FIELDS])
def test_every_recipe_number_refuses_what_is_out_of_its_range(key, bounds, annotation, bad):
    lo, hi, lo_open, hi_open = bounds
    value = float(yaml.safe_load(RECIPE_BAD[bad]))
    inside = math.isfinite(value) and (value > lo if lo_open else value >= lo) and \
        (value < hi if hi_open else value <= hi)
    override = _override(key, annotation, RECIPE_BAD[bad])
    if inside:
        load_recipe(TINY, [override])
        return
    with pytest.raises(UserError) as e:
        load_recipe(TINY, [override])
    msg = str(e.value)
    assert "Traceback" not in msg and "\n" not in msg and len(msg) < 500, msg
    assert key.rsplit(".", 1)[0] in msg and key.rsplit(".", 1)[1] in msg, msg


def test_n_heads_must_divide_d_model_and_the_cli_says_so_in_one_line(tmp_path, capsys):
    with pytest.raises(UserError, match="model.n_heads: .*n_heads 3 must divide d_model 64"):
        load_recipe(TINY, ["model.n_heads=3"])
    assert load_recipe(TINY, ["model.n_heads=8"]).model.n_heads == 8
    for override, words in [("model.n_heads=3", "must divide d_model"), ("train.lr=nan", "train.lr"),
                            ("model.d_model=0", "model.d_model"), ("train.threads=10000", f"{CPUS} CPUs")]:
        assert main(["train", "--recipe", TINY, "--out", str(tmp_path / "run"), override]) == 2, override
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0] and "Traceback" not in err[0], err
    assert list(tmp_path.iterdir()) == []


def test_threads_are_at_most_this_machines_cpus():
    with pytest.raises(UserError, match=f"threads {CPUS + 1} is more than this machine's {CPUS} CPUs"):
        load_recipe(TINY, [f"train.threads={CPUS + 1}"])
    assert load_recipe(TINY, [f"train.threads={CPUS}"]).train.threads == CPUS
    # a run's stored recipe, trained on a larger machine, still reads
    assert load_recipe(TINY, [f"train.threads={CPUS + 1}"], this_machine=False).train.threads == CPUS + 1
    from wp_data.wam.training import TrainOptions
    with pytest.raises(UserError, match=f"wam train threads {CPUS + 1} is out of range"):
        TrainOptions(threads=CPUS + 1)


# ---------------------------------------------------------------- a horizon past the episodes

@pytest.fixture(scope="module")
def short_dataset(tmp_path_factory):
    from support.train_synthetic import write_demo_dataset
    return write_demo_dataset(tmp_path_factory.mktemp("typed") / "ds", episodes=2, size=16, length=12,
                              use_videos=False)


def test_a_shards_horizon_longer_than_every_episode_is_refused_before_anything_is_written(short_dataset,
                                                                                           tmp_path, capsys):
    out = tmp_path / "shards"
    assert main(["shards", "build", str(short_dataset), "--out", str(out), "--horizon", "13",
                 "--image-size", "16"]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "horizon 13 is longer than its longest episode (12 frames): expected 1..12" in last, last
    assert list(tmp_path.iterdir()) == [] and not list(short_dataset.parent.glob(".*tmp*"))
    assert main(["shards", "build", str(short_dataset), "--out", str(out), "--horizon", "12",
                 "--image-size", "16"]) == 0
