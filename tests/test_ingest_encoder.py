"""`wp-data ingest --vcodec --preset --crf --gop`: the settings reach the videos and the
metadata, lerobot loads the result, and bad settings fail before any work."""
from __future__ import annotations

import json

import av
import numpy as np
import pyarrow.parquet as pq
import pytest

from support.factories import write_libero_hdf5
from test_ingest import CODEC_TOL, LIBERO_PROFILE, as_hwc_uint8, frames_of, load
from wp_data.cli import main
from wp_data.core.errors import UserError
from wp_data.ingest.run import ingest
from wp_data.core.executor import Executor


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    d = tmp_path_factory.mktemp("libero")
    demos = write_libero_hdf5(d / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5", 3, T=16, seed=3)
    return d, demos


def test_h264_settings_reach_the_videos_and_lerobot_loads_them(src, tmp_path, capsys):
    d, demos = src
    out = tmp_path / "h264"
    # 3 segments over 2 workers: the parent writes one, the pool the others
    assert main(["ingest", str(d), "--profile", str(LIBERO_PROFILE), "--out", str(out), "--workers", "2",
                 "--segment-size", "1", "--vcodec", "h264", "--preset", "ultrafast", "--crf", "18",
                 "--gop", "4"]) == 0
    assert "wrote 3 episodes" in capsys.readouterr().out
    info = json.loads((out / "meta" / "info.json").read_text())["features"]["observation.images.image"]["info"]
    assert (info["video.codec"], info["video.g"], info["video.crf"], info["video.preset"]) == ("h264", 4, 18,
                                                                                                "ultrafast")
    video = next((out / "videos" / "observation.images.image").rglob("*.mp4"))
    with av.open(str(video)) as c:
        assert c.streams.video[0].codec_context.name == "h264"
        keys = [p.is_keyframe for p in c.demux(video=0) if p.size]
    assert keys[:8] == [True, False, False, False, True, False, False, False]   # gop 4
    ds = load(out)
    assert ds.num_episodes == 3
    for e, demo in enumerate(demos):
        img = as_hwc_uint8(frames_of(ds, e, "observation.images.image"))
        assert len(img) == len(demo["actions"])
        assert np.abs(img.astype(float) - demo["agentview"]).mean() < CODEC_TOL
        np.testing.assert_array_equal(frames_of(ds, e, "action"), demo["actions"])


def test_parent_and_pool_write_the_same_data_as_one_worker(src, tmp_path):
    d, _ = src
    one = tmp_path / "one"
    two = tmp_path / "two"
    ingest([str(d)], one, LIBERO_PROFILE, progress=False, segment_size=1)
    ingest([str(d)], two, LIBERO_PROFILE, executor=Executor(workers=2), progress=False, segment_size=1)
    for rel in ("data/chunk-000/file-000.parquet", "meta/tasks.parquet"):
        assert pq.read_table(one / rel).equals(pq.read_table(two / rel)), rel
    assert (one / "meta" / "stats.json").read_text() == (two / "meta" / "stats.json").read_text()


@pytest.mark.parametrize("settings, message", [
    ({"vcodec": "h264", "preset": "warp"}, "--preset 'warp' for h264"),
    ({"preset": 99}, "out of range"),
    ({"vcodec": "vp9"}, "--vcodec 'vp9'"),
])
def test_bad_encoder_settings_fail_before_any_output(src, tmp_path, settings, message):
    d, _ = src
    with pytest.raises(UserError, match=message):
        ingest([str(d)], tmp_path / "out", LIBERO_PROFILE, progress=False, encoder=settings)
    assert not any(tmp_path.iterdir())
