"""The one dataset reader gives the frames LeRobotDataset gives, for every episode.

Datasets are written by our writer (episodes concatenated in each mp4, so from_timestamp
is non-zero from the second episode on), by `wp-data ingest`'s merge of several segments
(one file per segment) and by lerobot's own aggregate_datasets over the same segments
(files concatenated without re-encoding, as on the Hub), plus a v2.1 folder.
"""
from __future__ import annotations

import numpy as np
import pytest

from support.blob_episodes import blob_episode
from support.factories import write_lerobot_v21
from wp_data.lerobot.reader import DatasetReader
from wp_data.lerobot.writer import SegmentWriter, aggregate, write_dataset
from wp_data.core.episode import SourceError

CAMS = ["observation.images.agentview", "observation.images.wrist"]


def _segments(root, episodes, per_segment):
    staged = []
    for i in range(0, len(episodes), per_segment):
        w = SegmentWriter(root / "staging" / f"segment_{i:06d}")
        for ep in episodes[i:i + per_segment]:
            w.add(ep)
        assert w.close()
        staged.append(w.dest)
    return staged


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("reader")
    eps = [blob_episode(s, length=17 + 3 * s, size=32) for s in range(5)]
    one = write_dataset(eps, root / "one")
    from lerobot.datasets.aggregate import aggregate_datasets
    staged = _segments(root, eps, per_segment=2)
    aggregate_datasets(["local/s"] * len(staged), "local/lerobot_agg", roots=staged, aggr_root=root / "lerobot_agg")
    agg = aggregate(staged, root / "agg")   # what `wp-data ingest` makes of them
    return {"one": one, "agg": agg, "lerobot_agg": root / "lerobot_agg", "episodes": eps}


def _lerobot_frames(root, repo):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    lr = LeRobotDataset(repo, root=root)
    out = {}
    for i in range(len(lr)):
        item = lr[i]
        e = int(item["episode_index"])
        for key in CAMS:
            img = (item[key].permute(1, 2, 0) * 255).round().to(dtype=__import__("torch").uint8).numpy()
            out.setdefault((e, key), []).append(img)
        out.setdefault((e, "action"), []).append(item["action"].numpy())
        out.setdefault((e, "task"), item["task"])
    return lr, out


@pytest.mark.parametrize("name", ["one", "agg", "lerobot_agg"])
def test_every_frame_equals_lerobots_for_every_episode(datasets, name):
    root = datasets[name]
    reader = DatasetReader(root)
    lr, theirs = _lerobot_frames(root, f"local/{name}")
    files, froms = zip(*(reader.meta(e).videos[CAMS[0]][:2] for e in reader.episodes))
    assert reader.episodes == list(range(5))
    if name == "agg":    # one file per segment of 2 episodes, the second episode of each at an offset
        assert len(set(files)) == 3 and [f > 0 for f in froms] == [False, True, False, True, False]
    else:                # one file: every episode after the first at an offset
        assert len(set(files)) == 1 and all(f > 0 for f in froms[1:])
    for e in reader.episodes:
        assert reader.length(e) == datasets["episodes"][e].length
        for key in CAMS:
            ours = reader.frames(e, key)
            assert ours.dtype == np.uint8 and ours.shape == (reader.length(e), 32, 32, 3)
            assert np.array_equal(ours, np.stack(theirs[e, key])), (e, key)
        np.testing.assert_array_equal(reader.vectors(e, "action"), np.stack(theirs[e, "action"]))
        assert reader.task(e) == theirs[e, "task"]
    reader.close()


def test_ranges_equal_the_whole_episode_in_any_order(datasets):
    reader = DatasetReader(datasets["agg"])
    whole = {e: reader.frames(e, CAMS[1]) for e in reader.episodes}
    for e, start, stop in [(4, 5, 12), (0, 0, 3), (3, 20, 26), (4, 0, 1), (2, 10, 21)]:
        np.testing.assert_array_equal(reader.frames(e, CAMS[1], start, stop), whole[e][start:stop])
    reader.close()


def test_frames_follow_the_source_episode(datasets):
    """Not only equal to lerobot: close to the frames that were written (AV1 is lossy)."""
    reader = DatasetReader(datasets["agg"])
    for e in (0, 3):
        truth = datasets["episodes"][e].features[CAMS[0]]
        got = reader.frames(e, CAMS[0]).astype(float)
        err = np.abs(got - truth).mean(axis=(1, 2, 3))
        shifted = np.abs(got[1:] - truth[:-1]).mean(axis=(1, 2, 3))
        assert err.max() < 12 and err.mean() < shifted.mean()


def test_reads_v21_with_the_same_rule(tmp_path):
    truth = write_lerobot_v21(tmp_path / "v21", n_episodes=2, T=10, size=32)
    reader = DatasetReader(tmp_path / "v21")
    assert reader.version == "v2.1" and reader.lengths() == {0: 10, 1: 11}
    for e in (0, 1):
        frames = reader.frames(e, "observation.images.image")
        assert frames.shape == (10 + e, 32, 32, 3)
        assert np.abs(frames.astype(float) - truth[e]["agentview"]).mean() < 12
        np.testing.assert_allclose(reader.vectors(e, "observation.state"), truth[e]["state"], atol=1e-6)
        assert reader.task(e) == truth[e]["task"]


def test_a_video_that_ends_early_names_file_key_and_episode(datasets, tmp_path):
    import shutil
    import pyarrow as pa
    import pyarrow.parquet as pq
    ds = tmp_path / "ds"
    shutil.copytree(datasets["one"], ds)
    meta = next((ds / "meta/episodes").glob("*/*.parquet"))
    t = pq.read_table(meta)
    col = f"videos/{CAMS[0]}/to_timestamp"
    to = t.column(col).to_pylist()
    to[2] -= 0.25                                   # 5 frames at 20 fps
    pq.write_table(t.set_column(t.schema.get_field_index(col), col, pa.array(to)), meta)
    reader = DatasetReader(ds)
    assert len(reader.frames(2, CAMS[0], strict=False)) == reader.length(2) - 5
    with pytest.raises(SourceError, match=rf"{CAMS[0]}.*episode 2.*metadata says {reader.length(2)}"):
        reader.frames(2, CAMS[0])


def test_a_v21_video_longer_than_its_episode_is_refused(tmp_path):
    """v2.x: the file is the episode, so a frame past its length is a mismatch, not ignored."""
    from support.factories import _encode_mp4
    truth = write_lerobot_v21(tmp_path / "v21", n_episodes=2, T=10, size=32)
    video = tmp_path / "v21/videos/chunk-000/observation.images.image/episode_000001.mp4"
    _encode_mp4(video, np.concatenate([truth[1]["agentview"], truth[1]["agentview"][-1:]]), 20)
    reader = DatasetReader(tmp_path / "v21")
    assert len(reader.frames(1, "observation.images.image", strict=False)) == 12
    with pytest.raises(SourceError, match="episode_000001.mp4.*episode 1.*holds 12 frames"):
        reader.frames(1, "observation.images.image")
    assert len(reader.frames(1, "observation.images.image", 2, 10)) == 8    # a range inside it reads
