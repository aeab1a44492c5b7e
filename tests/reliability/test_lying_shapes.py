"""A LeRobot dataset whose info.json shapes lie about its data (issue 25 item 6): the reader
refuses it, naming file, feature and both shapes, so the stages after validate (shards,
precompute, train, `wam train`) exit 2 instead of crashing on a matrix product."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from reliability.common import REPO  # noqa: F401  (puts tests/ on the path for the factories)
from wp_data.cli import main
from wp_data.lerobot.reader import DatasetReader
from wp_data.core.episode import SourceError


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    from support.factories import write_lerobot_v30
    root = tmp_path_factory.mktemp("honest") / "ds"
    write_lerobot_v30(root, n_episodes=2, T=12, size=32)
    return root


def _copy(dataset: Path, tmp: Path) -> Path:
    out = tmp / "lying"
    shutil.copytree(dataset, out)
    return out


def _refused(ds: Path, tmp: Path, capsys, key: str) -> tuple[str, str]:
    """The reader's message for `key` and what `shards build` printed (it exits 2, writes nothing)."""
    with pytest.raises(SourceError) as e:
        DatasetReader(ds).vectors(0, key)
    message = str(e.value)
    assert "data/chunk-000/file-000.parquet" in message and key in message
    capsys.readouterr()
    assert main(["shards", "build", str(ds), "--out", str(tmp / "shards"), "--horizon", "4"]) == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err
    assert not (tmp / "shards").exists()
    return message, err


def test_the_honest_dataset_reads(dataset):
    assert DatasetReader(dataset).vectors(0, "observation.state").shape == (12, 8)


def test_a_9d_state_declared_for_8d_data_is_refused(dataset, tmp_path, capsys):
    ds = _copy(dataset, tmp_path)
    info = json.loads((ds / "meta/info.json").read_text())
    info["features"]["observation.state"]["shape"] = [9]
    (ds / "meta/info.json").write_text(json.dumps(info, indent=4))
    message, err = _refused(ds, tmp_path, capsys, "observation.state")
    assert "declares shape [9]" in message and "holds [8]" in message, message
    assert "[9]" in err and "[8]" in err, err


def test_an_action_column_narrower_than_info_json_is_refused(dataset, tmp_path, capsys):
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq
    ds = _copy(dataset, tmp_path)
    path = ds / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    i = table.column_names.index("action")
    narrow = pa.array([row[:6] for row in table.column("action").to_pylist()], pa.list_(pa.float32()))
    assert pc.all(pc.equal(pc.list_value_length(narrow), 6)).as_py()
    pq.write_table(table.set_column(i, "action", narrow), path)
    message, err = _refused(ds, tmp_path, capsys, "action")
    assert "declares shape [7]" in message and "holds [6]" in message, message
    assert "[7]" in err and "[6]" in err, err
