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

from factories import write_libero_hdf5
from wp_data import outputs
from wp_data.errors import UserError
from wp_data.ingest import ingest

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
    (out / "stale.txt").write_text("from the first run")
    ingest([str(demo)], out, PROFILE, progress=False)
    assert not (out / "stale.txt").exists() and (out / "meta" / "info.json").exists()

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
        "import sys, time; from wp_data.outputs import output_lock\n"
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


def test_two_concurrent_ingests_one_refuses_one_writes(tmp_path):
    # both start at once; each takes seconds to write, far longer than the two start-ups differ
    src = tmp_path / "rec"
    src.mkdir()
    write_libero_hdf5(src / "LIVING_ROOM_SCENE2_put_the_box_in_the_basket_demo.hdf5", 16, T=100, seed=3)
    out = tmp_path / "ds"
    args = [sys.executable, "-m", "wp_data.cli", "ingest", str(src), "--profile", str(PROFILE), "--out", str(out)]
    runs = [subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    errs = [p.communicate(timeout=300)[1] for p in runs]
    done = [(p.returncode, e) for p, e in zip(runs, errs)]
    (ok, ok_err), (refused, refused_err) = sorted(done, key=lambda d: d[0])
    assert (ok, refused) == (0, 2), done
    assert "in use by `wp-data ingest`" in refused_err and "Traceback" not in refused_err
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
