"""The output rule, from the user's side: `wp-data ingest --out` never destroys what it did not
write, never an input, and two writers of one output never race."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from support.factories import write_libero_hdf5
from wp_data.core import outputs
from wp_data.core.errors import UserError
from wp_data.ingest.run import ingest

ROOT = Path(__file__).resolve().parents[1]
PROFILE = ROOT / "pipelines" / "libero_hdf5.yaml"


@pytest.fixture()
def demo(tmp_path) -> Path:
    src = tmp_path / "rec"
    src.mkdir()
    write_libero_hdf5(src / "LIVING_ROOM_SCENE2_put_the_box_in_the_basket_demo.hdf5", 1, T=12, seed=3)
    return src


def wp_data(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "wp_data.cli", *args], capture_output=True, text=True, **kw)


def test_a_users_folder_is_refused_and_kept(demo, tmp_path):
    out = tmp_path / "thesis"
    out.mkdir()
    (out / "thesis.tex").write_text("three years of work")
    with pytest.raises(UserError, match="not an output of `wp-data ingest`.*--overwrite"):
        ingest([str(demo)], out, PROFILE, progress=False)
    assert (out / "thesis.tex").read_text() == "three years of work"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec", "thesis"]   # no staging or temp left


def test_a_plain_file_at_out_is_refused(demo, tmp_path):
    out = tmp_path / "notes.txt"
    out.write_text("keep me")
    with pytest.raises(UserError, match="exists and is not a folder"):
        ingest([str(demo)], out, PROFILE, progress=False)
    assert out.read_text() == "keep me"


@pytest.mark.parametrize("where", ["same", "parent"])
def test_an_input_is_never_the_output(demo, where):
    out = demo if where == "same" else demo.parent
    before = sorted(p.name for p in demo.iterdir())
    with pytest.raises(UserError, match="is, contains or lies inside the input"):
        ingest([str(demo)], out, PROFILE, progress=False, overwrite=True)   # not even with --overwrite
    assert sorted(p.name for p in demo.iterdir()) == before


def test_a_rerun_replaces_its_own_output_and_overwrite_replaces_a_foreign_one(demo, tmp_path):
    out = tmp_path / "ds"
    ingest([str(demo)], out, PROFILE, progress=False)
    assert outputs.own_output(out, "ingest")
    ingest([str(demo)], out, PROFILE, progress=False)
    assert (out / "meta" / "info.json").exists() and outputs.own_output(out, "ingest")

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "x").write_text("x")
    ingest([str(demo)], foreign, PROFILE, progress=False, overwrite=True)
    assert not (foreign / "x").exists() and outputs.own_output(foreign, "ingest")


def test_another_commands_output_is_not_ingests(tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    outputs.mark_output(cache, "precompute")
    (cache / "manifest.json").write_text("{}")
    with pytest.raises(UserError, match="not an output of `wp-data ingest`"):
        outputs.check_output(cache, "ingest")


def test_a_second_writer_refuses_at_once_naming_the_holder(tmp_path):
    out = tmp_path / "ds"
    with outputs.output_lock(out, "ingest"):
        t0 = time.monotonic()
        with pytest.raises(UserError, match=rf"in use by `wp-data ingest` \(pid {os.getpid()} on "):
            with outputs.output_lock(out, "precompute"):
                pass
        assert time.monotonic() - t0 < 1.0
    with outputs.output_lock(out, "ingest"):   # released: free again
        pass
    assert not list(tmp_path.glob(".*wp_lock"))


def test_a_lock_left_by_a_killed_writer_is_taken_over(tmp_path):
    out = tmp_path / "ds"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from wp_data.core.outputs import output_lock\n"
        f"with output_lock({str(out)!r}, 'ingest'):\n    print('held', flush=True); time.sleep(60)")],
        stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(UserError, match=f"pid {holder.pid}"):
        with outputs.output_lock(out, "ingest"):
            pass
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    assert list(tmp_path.glob(".*wp_lock"))            # the dead writer's file is still there
    with outputs.output_lock(out, "ingest") as lock:   # and is taken over
        assert json.loads(lock.read_text())["pid"] == os.getpid()


@pytest.mark.slow
def test_two_concurrent_ingests_one_refuses_one_writes(tmp_path):
    """Two real ingests into one folder: the second, started while the first holds the
    output, refuses naming it; the first finishes. The first is paused (SIGSTOP) while it
    holds the lock, so the overlap does not hang on how fast either starts up."""
    src = tmp_path / "rec"
    src.mkdir()
    write_libero_hdf5(src / "LIVING_ROOM_SCENE2_put_the_box_in_the_basket_demo.hdf5", 16, T=100, seed=3)
    out = tmp_path / "ds"
    args = [sys.executable, "-m", "wp_data.cli", "ingest", str(src), "--profile", str(PROFILE), "--out", str(out)]
    first = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lock, deadline = tmp_path / ".ds.wp_lock", time.monotonic() + 240
    while not (lock.is_file() and f'"pid": {first.pid}' in lock.read_text()):
        assert first.poll() is None and time.monotonic() < deadline, "the first ingest never held its output"
        time.sleep(0.05)
    first.send_signal(signal.SIGSTOP)
    try:
        second = subprocess.run(args, capture_output=True, text=True, timeout=300)
    finally:
        first.send_signal(signal.SIGCONT)
    _, first_err = first.communicate(timeout=300)
    assert first.returncode == 0, first_err[-2000:]
    assert second.returncode == 2, second.stderr[-2000:]
    assert "in use by `wp-data ingest`" in second.stderr and f"pid {first.pid}" in second.stderr
    assert "Traceback" not in second.stderr
    assert outputs.own_output(out, "ingest")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_place_fails_before_the_work_in_one_line(demo, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        r = wp_data("ingest", str(demo), "--profile", str(PROFILE), "--out", str(ro / "ds"))
    finally:
        ro.chmod(0o755)
    assert r.returncode == 2 and "cannot write here" in r.stderr and "Traceback" not in r.stderr
    assert list(ro.iterdir()) == []


def test_too_little_space_fails_before_the_work(demo, tmp_path, monkeypatch):
    import shutil
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage._replace(free=1000))
    with pytest.raises(UserError, match="MB free, this output needs about"):
        ingest([str(demo)], tmp_path / "ds", PROFILE, progress=False)
    assert not (tmp_path / "ds").exists()


def test_a_mount_point_is_refused(monkeypatch, tmp_path):
    out = tmp_path / "mnt"
    out.mkdir()
    (out / "x").write_text("x")
    monkeypatch.setattr(os.path, "ismount", lambda p: Path(p) == out)
    with pytest.raises(UserError, match="mount point"):
        outputs.check_output(out, "ingest", overwrite=True)


def test_a_read_only_filesystem_fails_before_the_work(demo, tmp_path, monkeypatch):
    # as root (CI) a chmod cannot make a folder read-only; the kernel's answer is what counts
    import errno
    import tempfile

    def read_only(*a, **kw):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))
    monkeypatch.setattr(tempfile, "mkstemp", read_only)
    with pytest.raises(UserError, match="cannot write here .Read-only file system"):
        ingest([str(demo)], tmp_path / "ds", PROFILE, progress=False)
    assert not (tmp_path / "ds").exists()


def test_an_output_inside_an_input_folder_is_refused(tmp_path):
    dataset = tmp_path / "dataset"
    (dataset / "meta").mkdir(parents=True)
    (dataset / "meta" / "info.json").write_text("{}")
    with pytest.raises(UserError, match="lies inside the input"):
        outputs.check_output(dataset / "meta", "precompute", inputs=[dataset], overwrite=True)
    assert (dataset / "meta" / "info.json").exists()


def test_cache_import_and_export_follow_the_rule(tmp_path):
    import numpy as np
    from wp_data.cache.worldpilot_npz import export_npz, import_npz
    split = tmp_path / "wp_cache" / "toy_split"
    split.mkdir(parents=True)
    for ep in range(2):
        np.savez_compressed(split / f"episode_{ep:06d}.npz",
                            future_image_latents=np.zeros((3, 2, 4, 2, 2), np.float16),
                            action_chunk=np.zeros((3, 4, 7), np.float16), value=np.zeros(3, np.float32))
    with pytest.raises(UserError, match="lies inside the input"):
        import_npz(split.parent, split / "cache", split="toy_split")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "keep.txt").write_text("keep")
    with pytest.raises(UserError, match="not an output of `wp-data cache import`"):
        import_npz(split.parent, mine, split="toy_split")
    assert (mine / "keep.txt").exists()
    cache = tmp_path / "cache"
    assert import_npz(split.parent, cache, split="toy_split")["rows"] == 6
    with outputs.output_lock(tmp_path / "out" / "again", "cache export"):
        with pytest.raises(UserError, match="in use by `wp-data cache export`"):
            export_npz(cache, tmp_path / "out", "again")
    assert [p.name for p in export_npz(cache, tmp_path / "out", "again")] == ["episode_000000.npz",
                                                                             "episode_000001.npz"]
    with pytest.raises(UserError, match="contains or lies inside the input"):
        export_npz(cache, tmp_path, "cache")


def test_a_second_sim_recorder_into_the_same_out_refuses_and_leaves_the_first_alone(tmp_path):
    from wp_data.sim.recording.recorder import record
    out = tmp_path / "rec"
    with outputs.output_lock(out, "sim record"):      # the first recorder, still at work
        staging = tmp_path / ".rec.partial"
        staging.mkdir()
        (staging / "episode_000.mcap").write_text("half a recording")
        with pytest.raises(UserError, match="in use by `wp-data sim record`"):
            record("lift", 1, out)
        assert (staging / "episode_000.mcap").exists()  # its staging folder was not cleared


# ---------------------------------------------------------------- issue 25: nothing lost, round two

def test_a_rerun_replaces_only_its_own_files_and_keeps_what_the_user_put_inside(demo, tmp_path):
    """Issue 25 item 1: the notes and the sim recording a user keeps in the dataset folder survive."""
    out = tmp_path / "ds"
    ingest([str(demo)], out, PROFILE, progress=False)
    written = json.loads((out / outputs.MARKER).read_text())["files"]
    assert "meta/info.json" in written and "MY_NOTES.md" not in written
    (out / "MY_NOTES.md").write_text("what I changed and why")
    (out / "sim_record").mkdir()
    (out / "sim_record" / "episode_000.mcap").write_bytes(b"a recording")
    (out / "meta" / "my_plot.png").write_bytes(b"png")
    ingest([str(demo)], out, PROFILE, progress=False)
    assert (out / "MY_NOTES.md").read_text() == "what I changed and why"
    assert (out / "sim_record" / "episode_000.mcap").read_bytes() == b"a recording"
    assert (out / "meta" / "my_plot.png").exists()
    assert "MY_NOTES.md" not in json.loads((out / outputs.MARKER).read_text())["files"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "rec"]


def test_staged_dir_publishes_whole_and_refuses_to_write_over_a_users_file(tmp_path):
    out = tmp_path / "out"
    with outputs.staged_dir(out, "toy") as tmp:
        tmp.mkdir()
        (tmp / "a.txt").write_text("1")
    assert json.loads((out / outputs.MARKER).read_text()) == {"command": "toy", "files": ["a.txt"]}
    (out / "b.txt").write_text("the user's")
    with pytest.raises(UserError, match=r"b.txt: is not a file this command wrote"):
        with outputs.staged_dir(out, "toy") as tmp:
            tmp.mkdir()
            (tmp / "a.txt").write_text("2")
            (tmp / "b.txt").write_text("ours")
    assert (out / "b.txt").read_text() == "the user's" and (out / "a.txt").read_text() == "1"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]   # the staging went


def test_staged_dir_removes_a_failed_staging_unless_resumable_and_then_says_so(tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with outputs.staged_dir(out, "toy") as tmp:
            tmp.mkdir()
            raise RuntimeError("crash")
    assert list(tmp_path.iterdir()) == []
    staging = tmp_path / ".out.work"
    with pytest.raises(RuntimeError):
        with outputs.staged_dir(out, "toy", resumable=True, staging=staging) as tmp:
            tmp.mkdir()
            raise RuntimeError("crash")
    assert staging.exists() and "rerun the same command to resume" in capsys.readouterr().err
    with pytest.raises(UserError):   # a refusal: the rerun must change something, the staging is useless
        with outputs.staged_dir(out, "toy", resumable=True, staging=staging):
            raise UserError("refused")
    assert not staging.exists() and not out.exists()


def test_an_out_inside_an_input_folder_is_refused(demo):
    """Issue 25 item 3: `ingest rec --out rec/sub` would make the next `ingest rec` ingest the dataset."""
    before = sorted(p.name for p in demo.iterdir())
    with pytest.raises(UserError, match="lies inside the input"):
        ingest([str(demo)], demo / "sub", PROFILE, progress=False)
    assert sorted(p.name for p in demo.iterdir()) == before


def _toy_cache(tmp_path: Path, name: str = "cache", value: float = 0.0) -> Path:
    import numpy as np
    from wp_data.cache.worldpilot_npz import import_npz
    split = tmp_path / f"src_{name}" / "toy"
    split.mkdir(parents=True)
    for ep in range(2):
        np.savez_compressed(split / f"episode_{ep:06d}.npz",
                            future_image_latents=np.full((3, 2, 4, 2, 2), value, np.float16),
                            action_chunk=np.zeros((3, 4, 7), np.float16), value=np.zeros(3, np.float32))
    import_npz(split.parent, tmp_path / name, split="toy", wam_name=f"wam_{name}")
    return tmp_path / name


def test_cache_export_keeps_to_its_own_files_and_import_refuses_another_wams_npz(tmp_path):
    """Issue 25 item 4."""
    from wp_data.cache.worldpilot_npz import export_npz, import_npz
    cache, other = _toy_cache(tmp_path), _toy_cache(tmp_path, "other", 1.0)
    split = tmp_path / "npz" / "train"
    split.mkdir(parents=True)
    (split / "episode_000001.npz").write_bytes(b"the user's own file")
    (split / "README.md").write_text("notes")
    with pytest.raises(UserError, match="episode_000001.npz: exists and was not written by `wp-data cache export`"):
        export_npz(cache, tmp_path / "npz", "train")
    assert (split / "episode_000001.npz").read_bytes() == b"the user's own file"
    (split / "episode_000001.npz").unlink()
    export_npz(cache, tmp_path / "npz", "train")
    export_npz(cache, tmp_path / "npz", "train")              # its own files: a rerun replaces them
    assert (split / "README.md").read_text() == "notes"

    dataset = tmp_path / "dataset"
    (dataset / "meta").mkdir(parents=True)
    (dataset / "meta" / "info.json").write_text("{}")
    with pytest.raises(UserError, match="is a LeRobot dataset"):
        export_npz(cache, dataset, "train")
    assert sorted(p.name for p in dataset.iterdir()) == ["meta"]

    export_npz(other, tmp_path / "other_npz", "train")       # another WAM's priors left in the split
    import shutil
    shutil.copy(tmp_path / "other_npz" / "train" / "episode_000000.npz", split / "episode_000000.npz")
    with pytest.raises(UserError, match="episode_000000.npz: differs from the one exported with WAM wam_cache"):
        import_npz(tmp_path / "npz", tmp_path / "mixed", split="train")
    export_npz(cache, tmp_path / "npz", "train")             # put back, and the other one under a new name
    shutil.copy(tmp_path / "other_npz" / "train" / "episode_000000.npz", split / "episode_000007.npz")
    with pytest.raises(UserError, match="not written by the export"):
        import_npz(tmp_path / "npz", tmp_path / "mixed", split="train")
    assert not (tmp_path / "mixed").exists()


def test_a_refused_ingest_removes_its_staging_and_a_crashed_one_keeps_it_and_says_so(demo, tmp_path, capsys,
                                                                                     monkeypatch):
    """Issue 25 item 10, last sentence."""
    out = tmp_path / "ds"
    with pytest.raises(UserError):
        ingest([str(demo)], out, PROFILE, progress=False, segment_size=-1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec"]
    from wp_data.lerobot import writer

    def crash(*a, **kw):
        raise RuntimeError("a bug")
    monkeypatch.setattr(writer, "aggregate", crash)
    with pytest.raises(RuntimeError):
        ingest([str(demo)], out, PROFILE, progress=False)
    assert (tmp_path / ".ds.wp_staging").exists()
    assert "rerun the same command to resume" in capsys.readouterr().err


@pytest.fixture()
def small_disk(tmp_path):
    """A 1 MB tmpfs when we may mount one (root); None otherwise."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(disk)],
                                           capture_output=True).returncode:
        yield None
        return
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def test_a_full_disk_during_a_checkpoint_leaves_no_tmp_and_says_so(tmp_path, small_disk, monkeypatch):
    """Issue 25 item 11: no SafetensorError traceback, no step_*.tmp."""
    import torch
    from wp_data.train import checkpoints as loop
    model = torch.nn.Linear(1024, 512)   # 2 MB of weights: more than the disk holds
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    run = small_disk or tmp_path / "run"
    if small_disk is None:   # no tmpfs here: the full disk as safetensors reports it
        from safetensors import SafetensorError

        def full(*a, **kw):
            raise SafetensorError("Error while serializing: IoError(Os { code: 28, kind: StorageFull, "
                                  "message: \"No space left on device\" })")
        monkeypatch.setattr(loop, "save_file", full)
    with pytest.raises(UserError, match=r"cannot write checkpoint step_0000003 .*--resume"):
        loop.save_checkpoint(run, 3, model, None, opt, sched, {})
    assert not list((run / "checkpoints").glob("step_*")) and not (run / "checkpoints" / "latest.json").exists()


class _FakeResults:
    """What eval writes, without a simulator: trials and videos, or a full disk halfway."""
    videos = 1
    full = False

    def __call__(self, out, cfg, records, wall, workers):
        import errno
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "trials.jsonl").write_text("{}\n")
        if self.videos:
            (out / "videos").mkdir()
            (out / "videos" / "lift_none_0.mp4").write_bytes(b"mp4")
        if self.full:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        (out / "results.json").write_text("{}")
        return {"videos": ["videos/lift_none_0.mp4"] if self.videos else []}


def test_eval_leaves_nothing_on_a_full_disk_and_a_rerun_drops_the_old_videos(tmp_path, monkeypatch):
    """Issue 25 items 11 and 15."""
    from wp_data.sim.evaluation import evaluate as ev
    fake = _FakeResults()
    monkeypatch.setattr(ev, "run_trials", lambda cfg, trials, workers: ([], 0.0))
    monkeypatch.setattr(ev, "write_results", fake)
    out = tmp_path / "eval"
    fake.full = True
    with pytest.raises(UserError, match="No space left on device"):
        ev.evaluate("scripted", out, episodes=1)
    assert list(tmp_path.iterdir()) == []   # nothing partial, nothing unmarked that a rerun would refuse
    fake.full = False
    ev.evaluate("scripted", out, episodes=1)
    assert (out / "videos" / "lift_none_0.mp4").exists()
    fake.videos = 0
    assert ev.evaluate("scripted", out, episodes=1)["videos"] == []
    assert not (out / "videos").exists()


def test_the_lock_holder_is_read_even_while_it_is_being_written(tmp_path):
    """Issue 25 item 12: a second writer between the holder's flock and its write."""
    import fcntl
    import threading
    out = tmp_path / "ds"
    lock = tmp_path / ".ds.wp_lock"
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)     # held, its info not written yet

    def write_info():
        time.sleep(0.3)
        os.write(fd, json.dumps({"command": "ingest", "pid": 4242, "host": "rig", "since": "now"}).encode())
    threading.Thread(target=write_info).start()
    try:
        with pytest.raises(UserError, match=r"in use by `wp-data ingest` \(pid 4242 on rig"):
            with outputs.output_lock(out, "ingest"):
                pass
    finally:
        os.close(fd)


def test_precompute_or_ingest_onto_a_shards_folder_is_one_clear_refusal(demo, tmp_path, capsys):
    """Issue 25 item 15: the folder is named for what it is, and nothing claims it is a dataset."""
    from wp_data.cache.precompute import precompute
    from wp_data.cli import main
    ds = tmp_path / "ds"
    ingest([str(demo)], ds, PROFILE, progress=False)
    shards = tmp_path / "shards"
    shards.mkdir()
    (shards / "manifest.json").write_text('{"rows": 8}')
    outputs.mark_output(shards, "shards build")
    wam = tmp_path / "wam"
    wam.mkdir()
    with pytest.raises(UserError, match=r"is the output of `wp-data shards build`, not an output of `wp-data precompute`"):
        precompute(ds, str(wam), shards)
    capsys.readouterr()
    assert main(["ingest", str(demo), "--profile", str(PROFILE), "--out", str(shards)]) == 2
    err = capsys.readouterr().err
    assert "is the output of `wp-data shards build`" in err and "replacing" not in err
    assert sorted(p.name for p in shards.iterdir()) == [outputs.MARKER, "manifest.json"]


def test_a_damaged_pipeline_record_reruns_the_stage_with_a_warning(tmp_path, capsys):
    """Issue 22 item 6: a truncated .pipeline/*.json is no traceback."""
    from wp_data.pipeline.run import run_pipeline
    out = tmp_path / "run"
    pipe = tmp_path / "pipe.yaml"
    pipe.write_text(f"name: toy\nout: {out}\nstages:\n  - name: note\n    call: wp_data.core.outputs:write_text\n"
                    f"    args: {{path: '{{out}}/note.txt', text: hello}}\n    outputs: ['{{out}}/note.txt']\n")
    assert [r["status"] for r in run_pipeline(pipe)] == ["ran"]
    assert [r["status"] for r in run_pipeline(pipe)] == ["skipped"]
    record = out / ".pipeline" / "note.json"
    record.write_text(record.read_text()[:20])
    capsys.readouterr()
    assert [r["status"] for r in run_pipeline(pipe)] == ["ran"]
    assert f"{record}: damaged pipeline record" in capsys.readouterr().err
    assert json.loads(record.read_text())["status"] == "ran"
