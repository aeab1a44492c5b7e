"""Issue 25 (round two) items that are more than a corpus row: library users get the same
range checks as the CLI, image payloads are checked before decode, paths are taken
literally, and the servers cap requests before reading them."""
from __future__ import annotations

import pytest

from wp_data.errors import UserError


# ---------------------------------------------------------------- item 10: library arguments

def test_library_functions_range_check_what_a_caller_passes(tmp_path):
    from wp_data.cache.episode_worker import PrecomputeOptions
    from wp_data.ingest import ingest
    from wp_data.shards import build_shards
    from wp_data.wam.training import TrainOptions
    with pytest.raises(UserError, match=r"shard rows 0 is out of range: expected >= 1"):
        PrecomputeOptions(shard_rows=0)
    with pytest.raises(UserError, match=r"batch size 0 is out of range"):
        TrainOptions(batch_size=0)
    with pytest.raises(UserError, match=r"horizon -2 is out of range: expected >= 1"):
        build_shards(tmp_path, tmp_path / "o", horizon=-2)
    with pytest.raises(UserError, match=r"image size 4096 is out of range: expected 8..1024"):
        build_shards(tmp_path, tmp_path / "o", image_size=4096)
    with pytest.raises(UserError, match=r"segment size -1 is out of range"):
        ingest([str(tmp_path)], tmp_path / "o", segment_size=-1)
    assert not (tmp_path / "o").exists()
