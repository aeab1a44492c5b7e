"""`--engine ray` on ingest, validate and shards build gives what the local engine gives.

One local Ray (2 CPUs) serves the whole module; the stages find it initialised and use it.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from support.factories import write_libero_hdf5
from support.recording_factory import write_teleop_recording
from support.train_synthetic import cached_demo
from wp_data.cli import main
from wp_data.ingest.run import ingest
from wp_data.core.profile import load_profile
from wp_data.validate.run import RunOptions, validate
from wp_data.core.executor import Executor

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.slow   # minutes on 2 cores: `./wp test --fast` leaves it out


ROOT = Path(__file__).resolve().parents[1]
LIBERO_PROFILE = ROOT / "pipelines" / "libero_hdf5.yaml"


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    for attempt in (1, 2):   # Ray gives its raylet a fixed 30 s to register: an overloaded box can miss it
        try:
            ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
            break
        except Exception:
            ray.shutdown()
            if attempt == 2:
                raise
    yield
    ray.shutdown()


def files_under(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def ingested(tmp_path_factory):
    src = tmp_path_factory.mktemp("src")
    write_libero_hdf5(src / "a_demo.hdf5", 2, T=14, seed=1)
    write_libero_hdf5(src / "b_demo.hdf5", 1, T=12, seed=2, noop_steps=2)
    out = tmp_path_factory.mktemp("ingest")
    reports = {engine: ingest([str(src)], out / engine, LIBERO_PROFILE, progress=False, segment_size=1,
                              executor=Executor(engine)) for engine in ("local", "ray")}
    return out / "local", out / "ray", reports


@pytest.mark.ray
def test_ingest_equals_local_byte_for_byte(ingested):
    local, remote, reports = ingested
    a, b = files_under(local), files_under(remote)
    assert a.keys() == b.keys() and any(k.startswith("videos/") for k in a)
    for name in a:
        if name != "ingest_report.json":           # it names its own output folder
            assert a[name] == b[name], name
    ra, rb = (json.loads((d / "ingest_report.json").read_text()) for d in (local, remote))
    assert ra.pop("out") != rb.pop("out") and ra == rb
    assert reports["ray"]["totals"]["episodes_written"] == 3


@pytest.mark.ray
def test_validate_equals_local(ingested, tmp_path):
    dataset = ingested[0]
    local, remote = validate(dataset, progress=False), validate(dataset, progress=False, options=RunOptions(executor=Executor("ray")))
    assert local.report.model_dump() == remote.report.model_dump()
    assert local.report.episodes == 3 and local.report.findings      # the toys trip some checks
    for field in ("lengths", "thumbs", "action_names"):
        assert getattr(local.evidence, field) == getattr(remote.evidence, field), field
    assert [g[0] for g in local.evidence.gripper] == [g[0] for g in remote.evidence.gripper]
    for x, y in zip(local.evidence.actions, remote.evidence.actions, strict=True):
        np.testing.assert_array_equal(x, y)
    rc = [main(["validate", str(dataset), "--json", str(tmp_path / f"{e}.json"), "--engine", e,
                "--fail-on", "error", "--no-progress"]) for e in ("local", "ray")]
    assert rc[0] == rc[1] and (tmp_path / "local.json").read_bytes() == (tmp_path / "ray.json").read_bytes()


@pytest.mark.ray
def test_validate_recordings_equals_local(tmp_path):
    """A folder of recordings: one Ray task per file, the dataset-wide checks over all of them."""
    for i, defects in enumerate([{"drop_frames": 0.05}, {}]):
        write_teleop_recording(tmp_path / f"teleop{i}.mcap", "mcap", seconds=2.0, episodes=2, size=(24, 32),
                               texture=True, defects=defects, seed=3 + i)
    profile = load_profile(ROOT / "pipelines" / "teleop_ros2_panda.yaml")
    local, remote = (validate(tmp_path, profile, progress=False, options=RunOptions(executor=Executor(e))) for e in ("local", "ray"))
    assert local.report.model_dump() == remote.report.model_dump()
    assert local.report.episodes == 4 and {f.check for f in local.report.findings} >= {"FRAME_DROP"}
    assert local.evidence.skew_ms.keys() == remote.evidence.skew_ms.keys() and local.evidence.gaps.keys()
    for pair in local.evidence.skew_ms:
        np.testing.assert_array_equal(local.evidence.skew_ms[pair], remote.evidence.skew_ms[pair])
    assert local.evidence.thumbs == remote.evidence.thumbs and local.evidence.lengths == remote.evidence.lengths
    assert [g[0] for g in local.evidence.gripper] == [g[0] for g in remote.evidence.gripper]


@pytest.mark.ray
def test_shards_equal_local_byte_for_byte(tmp_path_factory, tmp_path):
    ds, cache = cached_demo(tmp_path_factory, name="ray", episodes=3, length=20)
    for e in ("local", "ray"):
        assert main(["shards", "build", str(ds), "--cache", str(cache), "--out", str(tmp_path / e),
                     "--image-size", "16", "--horizon", "4", "--rows-per-shard", "25", "--engine", e]) == 0
    a, b = files_under(tmp_path / "local"), files_under(tmp_path / "ray")
    assert a == b and len([k for k in a if k.startswith("shard-")]) > 2


@pytest.mark.ray
def test_an_error_on_a_worker_reaches_the_user_as_one_line(tmp_path_factory, tmp_path, capsys):
    from test_shards import _cache_with_nan
    ds, cache = cached_demo(tmp_path_factory, name="ray", episodes=3, length=20)
    bad = _cache_with_nan(cache, tmp_path / "cache", episode=2, frame=5)
    capsys.readouterr()
    rc = main(["shards", "build", str(ds), "--cache", str(bad), "--out", str(tmp_path / "s"),
               "--image-size", "16", "--horizon", "4", "--engine", "ray"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and "episode 2: latents, frame 5" in err
    assert not (tmp_path / "s").exists()


@pytest.mark.ray
def test_the_cli_joins_the_cluster_named_by_ray_address(tmp_path_factory, tmp_path):
    """A second process with RAY_ADDRESS set joins this module's Ray (it would fail, not start
    its own, if it could not reach it) and builds the same shards."""
    import os
    import subprocess
    import sys
    ds, cache = cached_demo(tmp_path_factory, name="ray", episodes=3, length=20)
    args = [str(ds), "--cache", str(cache), "--image-size", "16", "--horizon", "4", "--rows-per-shard", "25"]
    assert main(["shards", "build", *args, "--out", str(tmp_path / "local")]) == 0
    env = {**os.environ, "RAY_ADDRESS": ray.get_runtime_context().gcs_address}
    subprocess.run([sys.executable, "-m", "wp_data.cli", "shards", "build", *args, "--out", str(tmp_path / "joined"),
                    "--engine", "ray"], env=env, check=True, capture_output=True, timeout=300)
    assert files_under(tmp_path / "local") == files_under(tmp_path / "joined")
