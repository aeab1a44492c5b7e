"""The segment merge (`wp_data.lerobot.merge`) gives the dataset lerobot's aggregate_datasets
gives, file numbering aside: the same frames through LeRobotDataset, the same info, tasks,
stats and episode table; new chunks every `chunks_size` files; incomplete segments refused."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest

from support.blob_episodes import blob_episode
from wp_data.lerobot.merge import merge_segments
from wp_data.lerobot.writer import SegmentWriter
from wp_data.core.errors import UserError

# where the two merges may differ: which file an episode lives in and its offset in it
FILE_COLUMNS = ("data/file_index", "data/chunk_index", "meta/episodes/file_index", "meta/episodes/chunk_index")


@pytest.fixture(scope="module")
def staged(tmp_path_factory):
    root = tmp_path_factory.mktemp("merge")
    segments, seed = [], 0
    for s, n in enumerate([2, 3, 1]):   # blob tasks cycle, so segments share some tasks and not others
        w = SegmentWriter(root / f"segment_{s:06d}")
        for _ in range(n):
            w.add(blob_episode(seed, length=9 + seed, size=32))
            seed += 1
        assert w.close()
        segments.append(w.dest)
    return root, segments


def _frames(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    ds = LeRobotDataset("local/m", root=root)
    return [ds[i] for i in range(len(ds))]


def _episodes(root):
    return pd.concat([pd.read_parquet(p) for p in sorted((root / "meta/episodes").rglob("*.parquet"))],
                     ignore_index=True)


def test_the_merge_equals_lerobots_aggregate(staged, tmp_path):
    from lerobot.datasets.aggregate import aggregate_datasets
    _, segments = staged
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    merge_segments(segments, ours)
    aggregate_datasets(["local/s"] * len(segments), "local/m", roots=segments, aggr_root=theirs)
    assert json.loads((ours / "meta/info.json").read_text()) == json.loads((theirs / "meta/info.json").read_text())
    assert pd.read_parquet(ours / "meta/tasks.parquet").equals(pd.read_parquet(theirs / "meta/tasks.parquet"))
    a, b = (json.loads((r / "meta/stats.json").read_text()) for r in (ours, theirs))
    assert a.keys() == b.keys()
    for k in a:
        for s in a[k]:
            np.testing.assert_allclose(a[k][s], b[k][s], rtol=1e-12, err_msg=f"{k}/{s}")
    ea, eb = _episodes(ours), _episodes(theirs)
    assert list(ea.columns) == list(eb.columns) and len(ea) == 6
    for c in ea.columns:
        if c in FILE_COLUMNS or c.startswith("videos/"):
            continue
        for x, y in zip(ea[c], eb[c]):
            assert np.array_equal(np.asarray(x), np.asarray(y)), c
    # one video file per segment: episode offsets restart at each segment's first episode
    assert ea["videos/observation.images.agentview/file_index"].tolist() == [0, 0, 1, 1, 1, 2]
    assert (ea["videos/observation.images.agentview/from_timestamp"][[0, 2, 5]] == 0).all()
    fa, fb = _frames(ours), _frames(theirs)
    assert len(fa) == len(fb) == sum(9 + s for s in range(6))
    for x, y in zip(fa, fb):
        assert x.keys() == y.keys()
        for k in x:
            assert (x[k] == y[k]).all() if hasattr(x[k], "shape") else x[k] == y[k], k


def test_files_roll_into_a_new_chunk_every_chunks_size_files(staged, tmp_path):
    root, segments = staged
    copies = []
    for seg in segments:
        copies.append(shutil.copytree(seg, tmp_path / seg.name))
        info = json.loads((copies[-1] / "meta/info.json").read_text())
        (copies[-1] / "meta/info.json").write_text(json.dumps(dict(info, chunks_size=2)))
    merge_segments(copies, tmp_path / "out")
    names = sorted(str(p.relative_to(tmp_path / "out")) for p in (tmp_path / "out/data").rglob("*.parquet"))
    assert names == ["data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet",
                     "data/chunk-001/file-000.parquet"]
    assert len(_frames(tmp_path / "out")) == sum(9 + s for s in range(6))


def test_an_incomplete_segment_is_refused_before_anything_is_written(staged, tmp_path):
    _, segments = staged
    broken = shutil.copytree(segments[1], tmp_path / "segment_000001")
    (broken / "meta/stats.json").unlink()
    with pytest.raises(UserError, match=r"segment_000001: staged segment is incomplete, missing meta/stats.json"):
        merge_segments([segments[0], broken], tmp_path / "out")
    assert not (tmp_path / "out").exists()
