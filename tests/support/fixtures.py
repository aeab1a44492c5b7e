"""The suite's shared inputs, each built once per pytest process (conftest registers them).

Tests read them and never write into them: a test that edits one copies it first (a session
fixture is shared by every file the process runs).
- `tiny_recording`: a 1 s Panda teleop MCAP (tests/support/recording_factory.py);
- `tiny_dataset`: two LIBERO demos (12 frames, 32 px) as an HDF5 file and that file ingested
  with pipelines/libero_hdf5.yaml;
- `tiny_wam`: a randomly initialised tiny WAM on disk, enough for cache mechanics;
- `trained_tiny_wam`: the blob dataset and a tiny WAM trained on it (200 steps), one that
  beats the trivial baselines;
- `demo_dataset`: the trainer's learnable demos and their oracle prior cache.
"""
from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def tiny_recording(tmp_path_factory) -> Path:
    from support.recording_factory import write_teleop_recording
    path = tmp_path_factory.mktemp("tiny_recording") / "good.mcap"
    write_teleop_recording(path, "mcap", seconds=1.0)
    return path


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> dict[str, Path]:
    from support.factories import write_libero_hdf5
    from wp_data.cli import main
    root = tmp_path_factory.mktemp("tiny_dataset")
    write_libero_hdf5(root / "demo.hdf5", n_demos=2, T=12, size=32)
    assert main(["ingest", str(root / "demo.hdf5"), "--profile", str(REPO / "pipelines" / "libero_hdf5.yaml"),
                 "--out", str(root / "ds")]) == 0
    return {"hdf5": root / "demo.hdf5", "ds": root / "ds"}


@pytest.fixture(scope="session")
def tiny_wam(tmp_path_factory) -> Path:
    from support.blob_episodes import untrained_wam_dir
    return untrained_wam_dir(tmp_path_factory.mktemp("tiny_wam") / "wam")


@pytest.fixture(scope="session")
def trained_tiny_wam(tmp_path_factory) -> tuple[Path, Path]:
    """(dataset, wam)."""
    from support.blob_episodes import shared_blob_dataset
    from wp_data.cli import main
    dataset = shared_blob_dataset(tmp_path_factory)
    wam = tmp_path_factory.mktemp("trained_tiny_wam") / "tiny"
    assert main(["wam", "train", str(dataset), "--out", str(wam), "--width", "16", "--steps", "200",
                 "--batch-size", "32", "--lr", "3e-3"]) == 0
    return dataset, wam


@pytest.fixture(scope="session")
def demo_dataset(tmp_path_factory) -> tuple[Path, Path]:
    """(dataset, oracle prior cache)."""
    from support.train_synthetic import cached_demo
    return cached_demo(tmp_path_factory)
