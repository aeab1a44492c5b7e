"""Nothing lost, nothing poisoned, round three: every file a command writes follows the
output rule, exports verify what they write, info.json cannot point outside its dataset or
lie about shapes, a crash leaves nothing behind it cannot resume from, a killed `train`
resumes, and the LIBERO-Plus tests that need ImageMagick say so."""
from __future__ import annotations

import argparse
import builtins
import io
import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from reliability.common import sha256
from wp_data.cli import build_parser, main, output_path
from wp_data.core.errors import UserError


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A v3.0 dataset written by lerobot, an MCAP recording, a World Pilot split and the prior
    cache imported from it, an untrained WAM."""
    from support.blob_episodes import untrained_wam_dir
    from support.factories import write_lerobot_v30
    from support.recording_factory import write_teleop_recording
    from wp_data.cache.worldpilot_npz import import_npz
    root = tmp_path_factory.mktemp("round_three")
    write_lerobot_v30(root / "ds", n_episodes=2, T=12)
    (root / "rec").mkdir()
    write_teleop_recording(root / "rec" / "ep0.mcap", "mcap", seconds=1.0, size=(16, 16))
    split = root / "npz" / "split"
    split.mkdir(parents=True)
    for ep in range(2):
        np.savez_compressed(split / f"episode_{ep:06d}.npz",
                            future_image_latents=np.zeros((3, 2, 4, 2, 2), np.float16),
                            action_chunk=np.zeros((3, 4, 7), np.float16), value=np.zeros(3, np.float32))
    import_npz(root / "npz", root / "cache", split="split")
    return {"ds": root / "ds", "rec": root / "rec", "npz": root / "npz", "cache": root / "cache",
            "wam": untrained_wam_dir(root / "wam")}


def copy_of(base: dict, key: str, tmp: Path, name: str | None = None) -> Path:
    dst = tmp / (name or key)
    shutil.copytree(base[key], dst)
    return dst


@pytest.fixture(scope="module")
def demo_recipe(tmp_path_factory):
    """A tiny training recipe over a small demo dataset and its oracle cache, shards built."""
    from support.train_synthetic import cached_demo
    from wp_data.train.data import build_recipe_shards
    from wp_data.train.recipe import load_recipe
    ds, cache = cached_demo(tmp_path_factory, name="round_three", episodes=4, length=20)
    overrides = [f"data.dataset={ds}", f"data.cache={cache}", f"data.shards={ds.parent / 'shards'}",
                 "data.image_size=32", "model.d_model=32", "model.n_heads=2", "model.backbone_layers=1",
                 "model.head_layers=1", "model.conv_channels=[8,16]", "model.prior_hidden=64",
                 "train.batch_size=4", "train.warmup_steps=2", "train.log_every=1", "train.steps=4",
                 "train.ckpt_every=2"]
    recipe = load_recipe(TINY, overrides)
    build_recipe_shards(recipe)
    return recipe, overrides


TINY = Path(__file__).resolve().parents[2] / "train" / "tiny_cpu.yaml"


# ---------------------------------------------------------------- item 1: reports are outputs

def test_validate_never_writes_a_report_over_an_input_or_a_users_file(base, tmp_path, capsys):
    ds, rec = copy_of(base, "ds", tmp_path), copy_of(base, "rec", tmp_path)
    info, mcap = ds / "meta" / "info.json", rec / "ep0.mcap"
    kept = {p: sha256(p) for p in (info, mcap)}
    for target, flag, path in [(ds, "--json", info), (ds, "--html", info), (rec, "--html", mcap),
                               (mcap, "--json", mcap)]:
        assert main(["validate", str(target), "--no-progress", flag, str(path)]) == 2, (target, flag)
        assert "lies inside the input" in capsys.readouterr().err
    assert {p: sha256(p) for p in kept} == kept
    notes = tmp_path / "notes.json"
    notes.write_text('{"mine": true}\n')
    for flag in ("--json", "--html"):
        assert main(["validate", str(ds), "--no-progress", flag, str(notes)]) == 2
        assert "is not an earlier output of `wp-data validate`" in capsys.readouterr().err
    assert notes.read_text() == '{"mine": true}\n'
    with pytest.raises(UserError, match="named by both --json and --html"):
        from wp_data.validate.run import validate_to_files
        validate_to_files(ds, json=tmp_path / "r", html=tmp_path / "r", progress=False)
    # our own earlier reports are replaced by a rerun
    report, page = tmp_path / "report.json", tmp_path / "report.html"
    for _ in range(2):
        assert main(["validate", str(ds), "--no-progress", "--json", str(report), "--html", str(page)]) in (0, 1)
    assert json.loads(report.read_text())["complete"] is True and page.stat().st_size > 1000


OUTPUT_WORDS = {"out", "output", "json", "html", "write", "video", "videos", "plot", "plots", "save", "export",
                "report", "dump", "csv", "png"}


def _commands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    """(command words, its parser) for every command of the tree."""
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from _commands(sub, prefix + (name,))
    if "handler" in parser._defaults:
        yield " ".join(prefix), parser


def _name(a: argparse.Action) -> str:
    return a.option_strings[0] if a.option_strings else a.dest


def _outputs(parser: argparse.ArgumentParser) -> tuple[list, list]:
    """(declared, undeclared): arguments typed `output_path`, and arguments that look like an
    output (a word of OUTPUT_WORDS in their name, taking a path-like value) but are not."""
    declared, undeclared = [], []
    for cmd, p in _commands(parser):
        for a in p._actions:
            if a.type is output_path:
                declared.append((cmd, _name(a)))
                continue
            words = set(re.split(r"[^a-z]+", " ".join([*a.option_strings, a.dest]).lower()))
            path_like = a.nargs != 0 and not a.choices and a.type in (None, str, Path)
            if words & OUTPUT_WORDS and path_like and not isinstance(a, argparse._HelpAction):
                undeclared.append((cmd, _name(a)))
    return declared, undeclared


# where each declared output is pointed at an input file and at a user's file; OUT is replaced
RUNTIME = {
    ("ingest", "--out"): lambda b: (["ingest", b["ds"], "--out", "OUT"], b["ds"] / "meta" / "info.json"),
    ("inspect", "--write-profile"): lambda b: (["inspect", b["rec"] / "ep0.mcap", "--write-profile", "OUT"],
                                               b["rec"] / "ep0.mcap"),
    ("validate", "--json"): lambda b: (["validate", b["ds"], "--no-progress", "--json", "OUT"],
                                       b["ds"] / "meta" / "info.json"),
    ("validate", "--html"): lambda b: (["validate", b["rec"], "--no-progress", "--html", "OUT"], b["rec"] / "ep0.mcap"),
    ("cache export", "--out"): lambda b: (["cache", "export", b["cache"], "--split", "s", "--out", "OUT"],
                                          b["cache"] / "manifest.json"),
    ("cache import", "--out"): lambda b: (["cache", "import", b["npz"], "--split", "split", "--out", "OUT"],
                                          b["npz"] / "split" / "episode_000000.npz"),
    ("shards build", "--out"): lambda b: (["shards", "build", b["ds"], "--out", "OUT"], b["ds"] / "meta" / "info.json"),
    ("precompute", "--out"): lambda b: (["precompute", b["ds"], "--wam", b["wam"], "--out", "OUT", "--view",
                                         "primary=observation.images.image", "--view",
                                         "wrist=observation.images.image"], b["ds"] / "meta" / "info.json"),
    ("wam train", "--out"): lambda b: (["wam", "train", b["ds"], "--out", "OUT"], b["ds"] / "meta" / "info.json"),
    ("train", "--out"): lambda b: (["train", "--recipe", TINY, "--out", "OUT", *b["train"]],
                                   b["train_dataset"] / "meta" / "info.json"),
    ("eval", "--out"): lambda b: (["eval", "--policy", "random", "--out", "OUT"], None),
    ("sim record", "--out"): lambda b: (["sim", "record", "--task", "lift", "--episodes", "1", "--out", "OUT"], None),
    ("hub pull", "--out"): lambda b: (["hub", "pull", "someone/data", "--out", "OUT"], None),
}
NOT_RUN = {   # declared, not run here, and why
    ("run", "--out"): "a pipeline's {out} folder: its stages claim their own outputs inside it (the rows above)",
    ("demo", "--out"): "the demo pipeline's {out}: as `run --out`",
    ("summarize", "out"): "the folder a pipeline wrote; its summary stage writes summary.md inside it",
}


def test_an_undeclared_output_argument_is_found():
    p = argparse.ArgumentParser()
    cmds = p.add_subparsers()
    c = cmds.add_parser("toy")
    c.set_defaults(handler=None)
    c.add_argument("--report-file")
    c.add_argument("--plots", type=output_path)
    c.add_argument("--video", type=int)          # a count, not a path
    c.add_argument("--json", action="store_true")
    assert _outputs(p) == ([("toy", "--plots")], [("toy", "--report-file")])


def test_every_output_argument_is_declared_and_refuses_an_input_or_a_users_file(base, demo_recipe, tmp_path,
                                                                                capsys):
    declared, undeclared = _outputs(build_parser())
    assert not undeclared, f"output-looking arguments without type=output_path (wp_data.cli): {undeclared}"
    assert set(declared) == set(RUNTIME) | set(NOT_RUN), "a new output argument: add it to RUNTIME (or NOT_RUN, why)"
    recipe, overrides = demo_recipe
    b = {**base, "train": overrides, "train_dataset": recipe.data.dataset}
    commands = dict(_commands(build_parser()))
    for (cmd, flag), case in RUNTIME.items():
        argv, inp = case(b)
        can_overwrite = any("--overwrite" in a.option_strings for a in commands[cmd]._actions)
        notes = tmp_path / f"notes_{cmd.replace(' ', '_')}{flag.replace('-', '_')}.txt"
        notes.write_text("a user's notes\n")
        # an input even with --overwrite; a user's file without it
        for path, extra, words in [(inp, ["--overwrite"] if can_overwrite else [], "input"), (notes, [], notes.name)]:
            if path is None:
                continue
            before = sha256(path)
            rc = main([str(path) if a == "OUT" else str(a) for a in argv] + extra)
            err = capsys.readouterr().err
            assert rc == 2 and words in err and "Traceback" not in err, (cmd, flag, path, rc, err[-500:])
            assert sha256(path) == before, (cmd, flag, path)


# ---------------------------------------------------------------- item 2: exports verify what they write

def test_cache_export_refuses_a_corrupted_or_nan_cache_and_writes_nothing(base, tmp_path, capsys):
    cache = copy_of(base, "cache", tmp_path)
    manifest = json.loads((cache / "manifest.json").read_text())
    shard = cache / manifest["shards"][0]["file"]
    good = shard.read_bytes()
    export = ["cache", "export", str(cache), "--out", str(tmp_path / "npz"), "--split", "s"]
    shard.write_bytes(good[:-3] + bytes([good[-3] ^ 0x40]) + good[-2:])     # one flipped bit
    assert main(export) == 2
    assert "sha256 does not match the manifest" in capsys.readouterr().err
    rows = np.load(io.BytesIO(good), allow_pickle=False).copy()
    rows["latents"][4] = np.nan
    np.save(shard, rows, allow_pickle=False)
    manifest["shards"][0]["sha256"] = sha256(shard)                         # checksums made to match
    (cache / "manifest.json").write_text(json.dumps(manifest))
    assert main(export) == 2
    assert "latents not finite at rows [4]" in capsys.readouterr().err
    assert not list(tmp_path.glob("npz/**/*.npz"))


# ---------------------------------------------------------------- item 3: paths in info.json stay inside

def test_info_json_paths_that_leave_the_dataset_are_refused(base, tmp_path, capsys):
    from wp_data.cache.prior_cache import dataset_fingerprint
    ds, other = copy_of(base, "ds", tmp_path), copy_of(base, "ds", tmp_path, "other")
    info_path = ds / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    for key, value in [("video_path", "../other/" + info["video_path"]),
                       ("data_path", f"{other}/{info['data_path']}")]:
        info_path.write_text(json.dumps({**info, key: value}))
        assert main(["validate", str(ds), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert f"{key} '{value}' leads outside the dataset" in err and "info.json" in err, err
        assert main(["shards", "build", str(ds), "--out", str(tmp_path / "shards")]) == 2
        assert f"{key} '{value}' leads outside the dataset" in capsys.readouterr().err
        with pytest.raises(UserError, match=f"{key} .* leads outside the dataset"):
            dataset_fingerprint(ds)
    assert not (tmp_path / "shards").exists()


# ---------------------------------------------------------------- item 4: declared shapes are checked

def test_validate_reports_an_info_shape_the_data_does_not_have(base, tmp_path):
    ds = copy_of(base, "ds", tmp_path)
    info_path = ds / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["features"]["observation.state"]["shape"] = [9]                    # the data holds 8
    info_path.write_text(json.dumps(info))
    assert main(["validate", str(ds), "--no-progress", "--json", str(tmp_path / "r.json")]) == 1
    report = json.loads((tmp_path / "r.json").read_text())
    found = [f for f in report["findings"] if "declares shape [9]" in f["message"]]
    assert len(found) == 2, report["findings"]                              # both episodes
    assert {(f["severity"], f["stream"]) for f in found} == {("error", "observation.state")}
    assert "meta/info.json" in found[0]["message"] and "[8] per frame" in found[0]["message"]


# ---------------------------------------------------------------- item 5: a crash leaves nothing it cannot resume

def test_a_crashed_stage_leaves_no_staging_and_its_earlier_output_in_place(tmp_path, monkeypatch, capsys):
    from wp_data.core import outputs
    out = tmp_path / "out"
    with outputs.staged_dir(out, "toy") as tmp:
        tmp.mkdir()
        (tmp / "a.txt").write_text("first")
    with pytest.raises(RuntimeError):                       # a traceback in the stage
        with outputs.staged_dir(out, "toy") as tmp:
            tmp.mkdir()
            (tmp / "a.txt").write_text("half")
            raise RuntimeError("crash")
    real = os.replace

    def replace(src, dst):                                  # dies renaming the new output into place
        if Path(src).name == ".out.wp_tmp":
            raise OSError(5, "Input/output error")
        return real(src, dst)
    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OSError):
        with outputs.staged_dir(out, "toy") as tmp:
            tmp.mkdir()
            (tmp / "a.txt").write_text("second")
    monkeypatch.undo()
    assert (out / "a.txt").read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]     # no staging, no .wp_old
    with pytest.raises(ValueError, match="own staging"):    # the rerun would remove a default staging
        with outputs.staged_dir(out, "toy", resumable=True):
            pass

    def stuck(path):
        raise OSError(13, "Permission denied")
    monkeypatch.setattr(outputs, "remove_output", stuck)   # a staging that cannot be removed is named
    with pytest.raises(RuntimeError, match="crash"):
        with outputs.staged_dir(tmp_path / "other", "toy", staging=tmp_path / ".other.mine") as tmp:
            tmp.mkdir()
            raise RuntimeError("crash")
    assert "could not remove the staging of this failed run" in capsys.readouterr().err


# ---------------------------------------------------------------- item 6: a killed train resumes

class Killed(BaseException):
    """The process dies here."""


def _dies_writing(name: str):
    """An `open` under which writing a file whose name holds `name` dies after half its bytes."""
    real = io.open

    class HalfThenDie:
        def __init__(self, f):
            self.f = f

        def write(self, data):
            self.f.write(data[:len(data) // 2])
            self.f.close()
            raise Killed

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

        def __getattr__(self, attr):
            return getattr(self.f, attr)

    def dying_open(file, mode="r", *a, **kw):
        f = real(file, mode, *a, **kw)
        return HalfThenDie(f) if any(m in mode for m in "wa") and name in os.fspath(file) else f
    return dying_open


def test_a_train_killed_while_it_writes_its_recipe_resumes(demo_recipe, tmp_path, monkeypatch):
    from wp_data.train.loop import train
    recipe, _ = demo_recipe
    run = tmp_path / "run"
    train(recipe, run, progress=False, stop_after=2)
    before = (run / "recipe.yaml").read_bytes()
    dying = _dies_writing("recipe.yaml")
    monkeypatch.setattr(io, "open", dying)
    monkeypatch.setattr(builtins, "open", dying)
    with pytest.raises(Killed):                             # the resume is killed mid-write
        train(recipe, run, resume=True, progress=False)
    monkeypatch.undo()
    assert (run / "recipe.yaml").read_bytes() == before
    train(recipe, run, resume=True, progress=False)
    assert json.loads((run / "checkpoints" / "latest.json").read_text())["step"] == 4
    assert not [p.name for p in run.iterdir() if p.name.startswith(".recipe.yaml")]


# ---------------------------------------------------------------- item 7: tests that need MagickWand say so

def test_the_libero_plus_tests_that_need_magickwand_skip_without_it():
    import ast
    src = (Path(__file__).resolve().parents[1] / "test_libero_plus.py").read_text()
    tree = ast.parse(src)
    needs = {"test_scene_equals_liberoplus_env", "test_motion_blur_runs_at_other_sizes",
             "test_expert_one_task_per_category_through_the_cli",
             "test_one_built_scene_serves_its_camera_robot_language_and_noise_tasks"}
    marked = {f.name for f in tree.body if isinstance(f, ast.FunctionDef) and "needs_wand" in ast.unparse(f)}
    assert needs <= marked, needs - marked
    assert "wand_available()" in src and "MAGICKWAND_APT" in src
