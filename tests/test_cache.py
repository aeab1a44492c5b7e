"""Prior caches: precompute -> verify -> export -> import, kill -9 and resume, Ray == local."""
from __future__ import annotations

import filecmp
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from support.blob_episodes import shared_blob_dataset, untrained_wam_dir  # noqa: E402

from wp_data.cache.prior_cache import CacheError, PriorCache, dataset_fingerprint  # noqa: E402
from wp_data.cli import main  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
OPTS = ["--batch-size", "8", "--shard-rows", "16"]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache")
    dataset = shared_blob_dataset(tmp_path_factory)
    wam = untrained_wam_dir(root / "wam")
    cache = root / "cache"
    assert main(["precompute", str(dataset), "--wam", str(wam), "--out", str(cache), *OPTS]) == 0
    return root, dataset, wam, cache


def same_tree(a: Path, b: Path) -> None:
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for f in files:
        assert filecmp.cmp(a / f, b / f, shallow=False), f"{f} differs"


def test_precompute_verify_export_import_round_trip(setup, tmp_path, capsys):
    root, dataset, wam, cache = setup
    c = PriorCache.open(cache)
    m = c.manifest
    assert m["rows"] == 240 and m["index"]["episodes"] == 6 and len(m["shards"]) == 15
    assert m["dataset"]["fingerprint"] == dataset_fingerprint(dataset)
    assert m["wam"]["preprocessing"] == {
        "size": 32, "crop": 1.0, "flip": False, "image_orientation": "upright", "proprio": "identity",
        "state_key": "observation.state",
        "views": {"wrist": "observation.images.wrist", "primary": "observation.images.agentview"}}
    assert c.latents.shape == (240, 2, 8, 8, 8) and c.latents.dtype == np.float16
    assert c.trajectory.shape == (240, 16, 7) and c.value.shape == (240,)

    # a row holds what the WAM says about that very frame (decoded from the dataset's video)
    from wp_data.lerobot.reader import DatasetReader
    from wp_data.wam.interface import WamBatch
    from wp_data.wam.tiny import TinyWam
    reader, tiny = DatasetReader(dataset), TinyWam.load(wam)
    frames = {"primary": reader.frames(3, "observation.images.agentview")[8:16],
              "wrist": reader.frames(3, "observation.images.wrist")[8:16]}
    out = tiny.predict(WamBatch(frames, [reader.task(3)] * 8, reader.vectors(3, "observation.state")[8:16]))
    rows = np.arange(c.row(3, 8), c.row(3, 8) + 8)
    np.testing.assert_array_equal(c.latents[rows], out.latents.astype(np.float16))
    np.testing.assert_array_equal(c.trajectory[rows], out.trajectory.astype(np.float16))
    assert c.rows_for_episode(3) == slice(120, 160)
    lat, traj, value = c.read(int(rows[2]))
    assert np.array_equal(lat, c.latents[rows[2]]) and np.array_equal(traj, c.trajectory[rows[2]])
    assert value == c.value[rows[2]]

    assert main(["cache", "verify", str(cache), "--dataset", str(dataset)]) == 0
    exported = tmp_path / "wp"
    assert main(["cache", "export", str(cache), "--out", str(exported), "--split", "blob_lerobot"]) == 0
    # the export's marker (.wp_output.json: which files, their sha256, the WAM) sits beside the episodes
    assert sorted(p.name for p in (exported / "blob_lerobot").iterdir() if not p.name.startswith(".")) == \
        [f"episode_{i:06d}.npz" for i in range(6)]
    with np.load(exported / "blob_lerobot" / "episode_000002.npz", allow_pickle=False) as z:
        assert sorted(z.files) == ["action_chunk", "future_image_latents", "value"]
        assert z["future_image_latents"].dtype == np.float16 and z["future_image_latents"].shape == (40, 2, 8, 8, 8)
        assert z["action_chunk"].dtype == np.float16 and z["action_chunk"].shape == (40, 16, 7)
        assert z["value"].dtype == np.float32 and z["value"].shape == (40,)

    bound, unbound = tmp_path / "bound", tmp_path / "unbound"
    assert main(["cache", "import", str(exported), "--out", str(bound), "--dataset", str(dataset),
                 "--shard-rows", "16"]) == 0
    assert main(["cache", "import", str(exported / "blob_lerobot"), "--out", str(unbound)]) == 0
    assert PriorCache.open(bound).manifest["dataset"]["fingerprint"] == dataset_fingerprint(dataset)
    assert PriorCache.open(unbound).manifest["dataset"]["fingerprint"] is None
    PriorCache.open(unbound).check_dataset(dataset)   # unbound: episode lengths must agree
    again = tmp_path / "again"
    assert main(["cache", "export", str(bound), "--out", str(again), "--split", "blob_lerobot"]) == 0
    for i in range(6):
        with np.load(exported / "blob_lerobot" / f"episode_{i:06d}.npz") as a, \
                np.load(again / "blob_lerobot" / f"episode_{i:06d}.npz") as b:
            for k in a.files:
                assert a[k].dtype == b[k].dtype and a[k].tobytes() == b[k].tobytes(), (i, k)
    assert main(["cache", "info", str(bound)]) == 0
    assert "240 in 15 shards" in capsys.readouterr().out


def test_import_refuses_a_dataset_with_other_episode_lengths(setup, tmp_path, tmp_path_factory, capsys):
    root, dataset, wam, cache = setup
    exported = tmp_path / "wp"
    assert main(["cache", "export", str(cache), "--out", str(exported), "--split", "s"]) == 0
    other = shared_blob_dataset(tmp_path_factory, episodes=2, length=30)
    assert main(["cache", "import", str(exported), "--out", str(tmp_path / "x"), "--dataset", str(other)]) == 2
    err = capsys.readouterr().err
    assert "episode_000000.npz: episode 0 has 40 rows but dataset" in err and "30 frames" in err
    assert not (tmp_path / "x" / "manifest.json").exists()


def test_mismatched_dataset_wam_or_preprocessing_is_refused(setup, tmp_path_factory):
    root, dataset, wam, cache = setup
    c = PriorCache.open(cache)
    other = shared_blob_dataset(tmp_path_factory, episodes=2, length=30)
    with pytest.raises(CacheError, match="different dataset: fingerprint"):
        c.check_dataset(other)
    with pytest.raises(CacheError, match="WAM weights hash"):
        c.check_wam(weights_sha256="0" * 64)
    with pytest.raises(CacheError, match="preprocessing differs.*image_orientation"):
        c.check_wam(preprocessing={"image_orientation": "rotated_180"})
    with pytest.raises(CacheError, match="episode 3 has 40 frames, no frame 40"):
        c.row(3, 40)
    c.check_wam(name="wp_data/tiny-wam", weights_sha256=c.manifest["wam"]["weights_sha256"],
                preprocessing=c.manifest["wam"]["preprocessing"])


def test_corrupted_shard_fails_verify_naming_shard_and_rows(setup, tmp_path, capsys):
    import shutil
    root, dataset, wam, cache = setup
    bad = tmp_path / "bad"
    shutil.copytree(cache, bad)
    shard = bad / "shards" / "shard-00004.npy"
    data = bytearray(shard.read_bytes())
    data[-100] ^= 0xFF
    shard.write_bytes(bytes(data))
    assert main(["cache", "verify", str(bad)]) == 1
    assert "shards/shard-00004.npy (rows 64..79): sha256 does not match" in capsys.readouterr().out
    shard.write_bytes(bytes(data[:-300]))   # truncated: the shard no longer even opens
    assert main(["cache", "verify", str(bad)]) == 1
    assert "shard 4 (rows 64..79)" in capsys.readouterr().out


def test_kill_9_then_resume_gives_the_same_bytes(setup, tmp_path):
    root, dataset, wam, cache = setup
    out = tmp_path / "resumed"
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    cmd = [sys.executable, "-m", "wp_data.cli", "precompute", str(dataset), "--wam", str(wam), "--out", str(out),
           *OPTS]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and len(list((out / "shards").glob("shard-*.npy"))) < 3 and proc.poll() is None:
        time.sleep(0.002)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "manifest.json").exists(), "the run finished before it could be killed"
    with pytest.raises(CacheError, match="interrupted precompute"):
        PriorCache.open(out)
    assert main(["precompute", str(dataset), "--wam", str(wam), "--out", str(out), *OPTS]) == 0
    same_tree(cache, out)


@pytest.mark.ray
@pytest.mark.slow
def test_ray_engine_equals_local(setup, tmp_path):
    root, dataset, wam, cache = setup
    out = tmp_path / "ray"
    assert main(["precompute", str(dataset), "--wam", str(wam), "--out", str(out), *OPTS,
                 "--engine", "ray", "--workers", "1"]) == 0
    same_tree(cache, out)


def test_precompute_refuses_bad_input(setup, tmp_path, capsys):
    root, dataset, wam, cache = setup
    assert main(["precompute", str(dataset), "--wam", str(wam), "--out", str(tmp_path / "c"),
                 "--episodes", "99"]) == 2
    assert "no episode 99" in capsys.readouterr().err
    assert main(["precompute", str(dataset), "--wam", str(wam), "--out", str(tmp_path / "c"),
                 "--view", "primary=observation.images.nope"]) == 2
    assert "no image feature for WAM view 'primary'" in capsys.readouterr().err
    (tmp_path / "not_a_wam").mkdir()
    assert main(["precompute", str(dataset), "--wam", str(tmp_path / "not_a_wam"), "--out", str(tmp_path / "c")]) == 2
    assert "not a tiny WAM directory" in capsys.readouterr().err
