"""A local dataset never touches the network, whatever the environment says (issue 14 item 4).

Run as a real process with HF_HUB_OFFLINE unset and HF_ENDPOINT pointing at a closed port.
Segments are written through lerobot (inside `wp_data.core.offline.local_only`), and merging a
staged segment with a missing meta file is refused with the file's name: lerobot's
metadata load would instead ask the Hub which versions exist (`get_safe_version` ->
`list_repo_refs`); the merge (`wp_data.lerobot.merge`) reads the files itself."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from reliability.common import REPO

SCRIPT = r"""
import sys
from pathlib import Path
import numpy as np
sys.path.insert(0, "tests")
from support.train_synthetic import make_episode
from wp_data.lerobot.writer import SegmentWriter, aggregate
from wp_data.core.errors import UserError
import huggingface_hub.constants as c
assert not c.HF_HUB_OFFLINE, "the environment must leave the Hub online for this test"
root = Path(sys.argv[1])
rng = np.random.default_rng(0)
for i in range(2):
    w = SegmentWriter(root / f"segment_{i}")
    w.add(make_episode(rng, size=32, length=4))
    w.close()
(root / "segment_1" / "meta" / "tasks.parquet").unlink()     # a segment lost a metadata file
try:
    aggregate([root / "segment_0", root / "segment_1"], root / "out")
except UserError as e:
    print("refused:", e)
"""


@pytest.mark.slow
def test_an_incomplete_local_dataset_never_asks_the_hub(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("HF_HUB_OFFLINE", "HF_DATASETS_OFFLINE",
                                                               "TRANSFORMERS_OFFLINE")}
    env.update(HF_ENDPOINT="http://127.0.0.1:9", HF_HOME=str(tmp_path / "hf"), PYTHONPATH=str(REPO))
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], capture_output=True, text=True, cwd=REPO,
                       env=env, timeout=300)
    out = r.stdout + r.stderr
    assert r.returncode == 0 and "Traceback" not in out, out
    assert "refused:" in r.stdout and "segment_1: staged segment is incomplete, missing meta/tasks.parquet" in r.stdout, out
    assert "ConnectError" not in out and "huggingface.co" not in out, out
    assert not (tmp_path / "out").exists() and not (tmp_path / ".out.wp_tmp").exists()
