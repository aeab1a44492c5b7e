"""The markers for what a test needs, kept truthful: `mujoco` (it runs the MuJoCo simulator),
`libero` (it uses LIBERO, LIBERO-PRO or LIBERO-Plus: their scenes, benchmark or asset paths;
these run on MuJoCo, so a `libero` test is a `mujoco` test too) and `ray` (it starts Ray).

needs_site/sitecustomize.py notes each import of those packages, in the pytest process and in
every Python it starts, against the test that was running. A test that imported one without
its marker fails at teardown, naming the marker to add; so a run with `-m "not libero"` is one
that never needed LIBERO. (A module fixture's work is seen in the test that set it up: a run
with `-m "not X"` sets it up in a test without the marker, which then fails. A child started
with an environment copied before its test began is noted as "?", the test its pytest process
is running when the note is read.)
"""
from __future__ import annotations

import importlib.util
import os
import tempfile
from collections import defaultdict
from pathlib import Path

import pytest

SITE = Path(__file__).parent / "needs_site"
MARKERS = ("mujoco", "libero", "ray")


def install() -> tuple[Path, bool]:
    """Note imports here and in every child process; returns the file they go to (an xdist
    worker's own, so a "?" line in it is from its test) and whether it is a temporary one."""
    if not os.environ.get("WP_NEEDS_LOG"):                # WP_NEEDS_LOG=FILE keeps the notes
        fd, name = tempfile.mkstemp(prefix="wp_needs_", suffix=".tsv")
        os.close(fd)
        os.environ.update(WP_NEEDS_LOG=name, WP_NEEDS_TEMPORARY="1")
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    log = Path(os.environ["WP_NEEDS_LOG"] + (f".{worker}" if worker else ""))
    log.touch()
    os.environ["WP_NEEDS_LOG"] = str(log)
    os.environ["PYTHONPATH"] = os.pathsep.join([str(SITE), *filter(None, [os.environ.get("PYTHONPATH")])])
    spec = importlib.util.spec_from_file_location("wp_needs_site", SITE / "sitecustomize.py")
    spec.loader.exec_module(importlib.util.module_from_spec(spec))
    return log, bool(os.environ.get("WP_NEEDS_TEMPORARY"))


class Needs:
    """What each test was seen to need, read from the log as it grows."""

    def __init__(self, log: Path):
        self.log, self.offset, self.seen = log, 0, defaultdict(set)

    def of(self, nodeid: str) -> set[str]:
        with open(self.log, "rb") as f:
            f.seek(self.offset)
            data = f.read()
        whole = data[:data.rfind(b"\n") + 1]          # a line still being written waits
        self.offset += len(whole)
        for line in whole.decode().splitlines():
            test, _, need = line.partition("\t")
            if test == "?" and need == "ray":     # Ray's own worker processes, still up from an earlier test
                continue
            self.seen[nodeid if test == "?" else test].add(need)
        return self.seen.get(nodeid, set())


_NEEDS: Needs | None = None
_MADE: Path | None = None


def configure(config) -> None:
    global _NEEDS, _MADE
    registered = {line.partition(":")[0] for line in config.getini("markers")}
    assert set(MARKERS) <= registered, f"pyproject.toml [tool.pytest.ini_options] markers: register {MARKERS}"
    log, made = install()
    _NEEDS, _MADE = Needs(log), (log if made else None)


def unconfigure() -> None:
    if _MADE is not None:
        _MADE.unlink(missing_ok=True)


def add_implied_markers(items: list) -> None:
    """A libero test is a mujoco test too."""
    for item in items:
        if item.get_closest_marker("libero") and not item.get_closest_marker("mujoco"):
            item.add_marker("mujoco")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if call.when != "teardown" or _NEEDS is None or not report.passed:
        return
    missing = sorted(_NEEDS.of(item.nodeid) - {m for m in MARKERS if item.get_closest_marker(m)})
    if missing:
        report.outcome = "failed"
        report.longrepr = (f"{item.nodeid} imported {', '.join(missing)} without its marker: add "
                           + " and ".join(f"@pytest.mark.{m}" for m in missing)
                           + " (tests/support/needs.py; a whole file: pytestmark)")
