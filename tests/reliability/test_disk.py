"""A read-only or full disk (issue 14 item 9): refused before the work starts where it can be
known, else one line and exit 2, and no temp or staging file left behind."""
from __future__ import annotations

import os
import shutil
import subprocess
from collections import namedtuple
from pathlib import Path

import pytest

from reliability.common import REPO
from wp_data.cli import main

LIBERO = REPO / "pipelines" / "libero_hdf5.yaml"


@pytest.fixture(scope="module")
def sources(tiny_dataset):
    return tiny_dataset


def tmpfs(path: Path, options: str):
    """A tmpfs at `path` (root only); yields it, unmounts after."""
    path.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
                                           capture_output=True).returncode:
        pytest.skip("needs root to mount a tmpfs")
    try:
        yield path
    finally:
        subprocess.run(["umount", str(path)], check=True)


@pytest.fixture
def read_only(tmp_path):
    yield from tmpfs(tmp_path / "ro", "size=1m,ro")


@pytest.fixture
def tiny(tmp_path):
    yield from tmpfs(tmp_path / "tiny", "size=64k")


def one_line_error(capfd) -> str:
    """The one error line (progress bars aside), and no traceback."""
    err = capfd.readouterr().err
    lines = [l[l.index("wp-data "):] for l in err.replace("\r", "\n").splitlines() if "wp-data " in l]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def no_work(monkeypatch):
    import wp_data.validate as v

    def refuse(*a, **k):
        raise AssertionError("validate ran before the report's folder was checked")
    monkeypatch.setattr(v, "validate", refuse)


@pytest.mark.parametrize("flag", ["--json", "--html"])
def test_validate_refuses_a_read_only_report_folder_before_the_work(sources, read_only, flag, capfd, monkeypatch):
    no_work(monkeypatch)
    assert main(["validate", str(sources["ds"]), "--no-progress", flag, str(read_only / "report")]) == 2
    assert "cannot write here (Read-only file system)" in one_line_error(capfd)


def test_validate_refuses_a_full_disk_before_the_work(sources, tmp_path, capfd, monkeypatch):
    no_work(monkeypatch)
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9 - 1000, 1000))
    assert main(["validate", str(sources["ds"]), "--no-progress", "--html", str(tmp_path / "r.html")]) == 2
    assert "0 MB free, this output needs about 17 MB" in one_line_error(capfd)
    assert not list(tmp_path.glob(".*"))


def test_ingest_into_a_read_only_folder_fails_at_once(sources, read_only, capfd):
    argv = ["ingest", str(sources["hdf5"]), "--profile", str(LIBERO), "--out", str(read_only / "ds")]
    assert main(argv) == 2
    assert "cannot write here (Read-only file system)" in one_line_error(capfd)


def test_ingest_onto_a_disk_that_fills_up_cleans_its_temp(sources, tiny, capfd):
    """The pre-check passes (the estimate fits), the disk fills mid-write: one line, exit 2,
    and the tmpfs is empty again (no staging, temp folder or lock)."""
    argv = ["ingest", str(sources["hdf5"]), "--profile", str(LIBERO), "--out", str(tiny / "ds")]
    assert main(argv) == 2
    assert "No space left on device" in one_line_error(capfd)
    assert list(tiny.iterdir()) == []
