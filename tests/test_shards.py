"""Training shards: a user builds them from a dataset + prior cache and trains from them."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from support.train_synthetic import cached_demo, write_demo_dataset
from wp_data.cli import main
from wp_data.shards import ShardDataset, load_manifest, verify_shards


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    return cached_demo(tmp_path_factory)


@pytest.fixture(scope="module")
def shards(demo, tmp_path_factory):
    ds, cache = demo
    out = tmp_path_factory.mktemp("shards") / "s"
    rc = main(["shards", "build", str(ds), "--cache", str(cache), "--out", str(out),
               "--image-size", "32", "--horizon", "8", "--rows-per-shard", "100"])
    assert rc == 0
    return out


def test_build_holds_every_frame_with_chunks_and_priors(shards, demo):
    m = load_manifest(shards)
    assert m.rows == 10 * 30 and [s.rows for s in m.shards] == [100, 100, 100]
    assert m.views == ["agentview", "wrist"] and m.horizon == 8 and m.latent_shape == [2, 4, 2, 2]
    assert m.cache_manifest_sha256 and m.wam["name"] == "oracle-test-wam"
    sample = ShardDataset(shards)[29]                # last frame of episode 0
    assert sample["images"].shape == (2, 32, 32, 3) and sample["images"].dtype == torch.uint8
    assert sample["latents"].shape == (2, 4, 2, 2) and sample["trajectory"].shape == (16, 7)
    # past the episode end the chunk repeats the last action, and the pad mask says so
    assert sample["action_pad"].tolist() == [False] + [True] * 7
    assert torch.equal(sample["actions"][1:], sample["actions"][:1].expand(7, -1))


def test_frames_equal_lerobots_and_actions_round_trip(shards, demo):
    """Every row of the shards shows the frames LeRobotDataset gives (same size: no resize)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    ds_root, _ = demo
    lr = LeRobotDataset("local/synthetic", root=ds_root)
    sd = ShardDataset(shards)
    norm = sd.manifest.normalization
    batch = sd.__getitems__(list(range(len(sd))))
    for i in range(len(lr)):
        theirs = lr[i]
        assert (int(batch["episode_index"][i]), int(batch["frame_index"][i])) == \
            (int(theirs["episode_index"]), int(theirs["frame_index"]))
        for v, view in enumerate(sd.manifest.views):
            ref = (theirs[f"observation.images.{view}"].permute(1, 2, 0) * 255).round().to(torch.uint8)
            assert torch.equal(batch["images"][i, v], ref), (i, view)
        np.testing.assert_allclose(norm.unactions(batch["actions"][i, 0].numpy()), theirs["action"].numpy(),
                                   atol=1e-5)
        assert int(batch["task_index"][i]) == int(theirs["task_index"])
    actions = np.concatenate([np.load(shards / s.name / "actions.npy") for s in sd.manifest.shards])
    assert actions[..., :2].min() >= -1 - 1e-5 and actions[..., :2].max() <= 1 + 1e-5
    assert set(np.unique(actions[..., 6])) <= {-1.0, 1.0}       # the gripper is not rescaled


def test_dataset_reads_without_the_videos(tmp_path):
    """No decode in __getitem__: with the dataset's videos gone, the shards serve every sample.
    (A dataset of its own: the module's shared one is never moved.)"""
    ds = write_demo_dataset(tmp_path / "ds", episodes=2, length=12, use_videos=True)
    out = tmp_path / "s"
    assert main(["shards", "build", str(ds), "--out", str(out), "--image-size", "16", "--horizon", "4",
                 "--rows-per-shard", "10"]) == 0
    shutil.rmtree(ds / "videos")
    loader = torch.utils.data.DataLoader(ShardDataset(out), batch_size=4, shuffle=True, num_workers=2,
                                         collate_fn=ShardDataset.collate)
    assert sum(len(b["state"]) for b in loader) == 24


def test_batched_reads_equal_per_sample_reads(shards):
    sd = ShardDataset(shards)
    rows = [250, 3, 101, 3, 199]                     # across shards, unsorted, repeated
    batch = sd.__getitems__(rows)
    for k, v in batch.items():
        assert torch.equal(v, torch.stack([sd[r][k] for r in rows])), k
    with pytest.raises(IndexError):
        sd.__getitems__([300])


def test_refuses_a_cache_from_another_dataset(demo, tmp_path, capsys):
    ds, cache = demo
    other = write_demo_dataset(tmp_path / "other", episodes=2, length=10, seed=1, use_videos=False)
    rc = main(["shards", "build", str(other), "--cache", str(cache), "--out", str(tmp_path / "s")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "different dataset" in err and "Traceback" not in err
    assert not (tmp_path / "s").exists() and not list(tmp_path.glob(".s.*"))


def test_checksums_catch_a_corrupted_shard(shards, tmp_path):
    copy = tmp_path / "s"
    shutil.copytree(shards, copy)
    assert verify_shards(copy) == []
    f = copy / "shard-00001" / "state.npy"
    raw = bytearray(f.read_bytes())
    raw[-3] ^= 0xFF
    f.write_bytes(bytes(raw))
    assert verify_shards(copy) == [str(f)]
    assert main(["shards", "verify", str(copy)]) == 1


def test_rebuild_replaces_its_own_output_and_refuses_anything_else(tmp_path, capsys):
    ds = write_demo_dataset(tmp_path / "ds", episodes=2, length=12, use_videos=False)
    build = ["shards", "build", str(ds), "--horizon", "4"]
    out = tmp_path / "s"
    assert main([*build, "--out", str(out), "--image-size", "16"]) == 0
    m = load_manifest(out)
    assert m.latent_shape is None and m.rows == 24 and m.image_size == 16
    assert main([*build, "--out", str(out), "--image-size", "8"]) == 0        # its own earlier output
    assert load_manifest(out).image_size == 8 and verify_shards(out) == []
    thesis = tmp_path / "thesis"
    thesis.mkdir()
    (thesis / "thesis.tex").write_text("three years")
    capsys.readouterr()
    assert main([*build, "--out", str(thesis)]) == 2
    assert "not an output of `wp-data shards build`" in capsys.readouterr().err
    assert (thesis / "thesis.tex").read_text() == "three years"
    assert main([*build, "--out", str(thesis), "--overwrite"]) == 0
    assert load_manifest(thesis).rows == 24 and not (thesis / "thesis.tex").exists()
    for inp in (ds, tmp_path):                       # never an input, not even with --overwrite
        assert main([*build, "--out", str(inp), "--overwrite"]) == 2
        assert "is, contains or lies inside the input" in capsys.readouterr().err
    assert (ds / "meta" / "info.json").exists() and (tmp_path / "s" / "manifest.json").exists()


def _cache_with_nan(cache, dst, episode, frame):
    """A copy of `cache` with one NaN latent at (episode, frame), its checksums made to agree."""
    import json
    from wp_data.core.outputs import sha256_file
    shutil.copytree(cache, dst)
    m = json.loads((dst / "manifest.json").read_text())
    index = np.load(dst / "index.npy")
    row = int(index[index[:, 0] == episode][0, 1]) + frame
    entry = m["shards"][row // m["shard_rows"]]
    rows = np.load(dst / entry["file"])
    rows["latents"][row - entry["row_start"]].flat[3] = np.nan
    np.save(dst / entry["file"], rows, allow_pickle=False)
    entry["sha256"] = sha256_file(dst / entry["file"])
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


def test_a_nan_prior_stops_the_build_naming_episode_and_frame(demo, tmp_path, capsys):
    ds, cache = demo
    bad = _cache_with_nan(cache, tmp_path / "cache", episode=7, frame=12)
    capsys.readouterr()
    rc = main(["shards", "build", str(ds), "--cache", str(bad), "--out", str(tmp_path / "s"),
               "--image-size", "16", "--horizon", "4"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert "episode 7: latents, frame 12" in err and "non-finite" in err
    assert not (tmp_path / "s").exists() and not list(tmp_path.glob(".s.*"))


def test_a_nan_action_stops_the_build_naming_episode_and_frame(tmp_path, capsys):
    import pyarrow as pa
    import pyarrow.parquet as pq
    ds = write_demo_dataset(tmp_path / "ds", episodes=3, length=10, use_videos=False)
    f = sorted((ds / "data").rglob("*.parquet"))[0]
    t = pq.read_table(f)
    actions = t.column("action").to_pylist()
    actions[14][2] = float("inf")                      # episode 1, frame 4
    pq.write_table(t.set_column(t.schema.get_field_index("action"), "action",
                                pa.array(actions, t.schema.field("action").type)), f)
    capsys.readouterr()
    assert main(["shards", "build", str(ds), "--out", str(tmp_path / "s"), "--horizon", "4"]) == 2
    err = capsys.readouterr().err
    assert "episode 1: action, frame 4" in err and "non-finite" in err
    assert not (tmp_path / "s").exists()
