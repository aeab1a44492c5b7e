"""The package as users get it: the built wheel installed into a fresh venv, run outside the
checkout; and `./wp ARGS` as `wp-data ARGS` from any directory."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow   # minutes on 2 cores: `./wp test --fast` leaves it out


REPO = Path(__file__).resolve().parents[1]

TINY = """
name: tiny
out: out
stages:
  - name: record
    call: wp_data.sim.recording.recorder:record
    args: {task: lift, episodes: 1, out: "{out}/rec", image_size: 32}
    outputs: ["{out}/rec/truth.json"]
  - name: ingest
    call: wp_data.ingest.run:ingest
    args: {sources: ["{out}/rec"], profile_path: pipelines/sim_mcap.yaml, out: "{out}/ds", progress: false}
    outputs: ["{out}/ds/meta/info.json"]
  - name: validate
    call: wp_data.validate.run:validate_to_files
    args: {target: "{out}/ds", profile: sim_mcap, json: "{out}/report.json", progress: false}
    outputs: ["{out}/report.json"]
"""


def _run(cmd: list, cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.update(HF_HUB_OFFLINE="1", MUJOCO_GL=env.get("MUJOCO_GL", "egl"))
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{cmd} exited {r.returncode}:\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}"
    return r


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A venv holding only the built wheel; its dependencies come from the project's
    environment through a .pth line (no download, and not the checkout's editable hook)."""
    uv = shutil.which("uv")
    assert uv, "uv is needed to build the wheel (./wp installs it)"
    tmp = tmp_path_factory.mktemp("install")
    _run([uv, "build", "--wheel", "--offline", "--python", sys.executable, "-o", tmp / "dist", REPO], cwd=tmp)
    wheel = next((tmp / "dist").glob("wp_data-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    for shipped in ("wp_data/share/pipelines/demo.yaml", "wp_data/share/pipelines/sim_mcap.yaml",
                    "wp_data/share/schemas/pipeline.schema.json", "wp_data/share/train/tiny_cpu.yaml"):
        assert shipped in names, f"{shipped} is not in the wheel"
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=tmp)
    site = Path(sysconfig.get_path("purelib", vars={"base": str(venv), "platbase": str(venv)}))
    (site / "project_deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    _run([uv, "pip", "install", "--offline", "--no-deps", "--python", venv / "bin" / "python", wheel], cwd=tmp)
    return venv


def test_the_installed_wheel_runs_help_and_a_tiny_pipeline_outside_the_checkout(installed, tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    where = _run([installed / "bin" / "python", "-c", "import wp_data; print(wp_data.__file__)"], cwd=work)
    assert Path(where.stdout.strip()).is_relative_to(installed), "wp_data came from the checkout, not the wheel"
    helped = _run([installed / "bin" / "wp-data", "--help"], cwd=work)
    assert "run a pipeline file" in helped.stdout and "precompute" in helped.stdout

    # relative paths, a shipped profile by name: nothing from the checkout
    (work / "tiny.yaml").write_text(TINY)
    _run([installed / "bin" / "wp-data", "run", "tiny.yaml", "--out", "out"], cwd=work)
    info = json.loads((work / "out" / "ds" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 1
    report = json.loads((work / "out" / "report.json").read_text())
    assert report["episodes"] == 1 and report["kind"] == "lerobot"

    # the shipped demo pipeline by name, from the wheel's package data
    _run([installed / "bin" / "wp-data", "run", "demo", "--out", "demo_out", "--only", "summary"], cwd=work)
    assert "# wp_data demo summary" in (work / "demo_out" / "summary.md").read_text()


def test_wp_keeps_the_callers_working_directory(tmp_path):
    (tmp_path / "recording.bin").write_bytes(bytes(100))
    (tmp_path / "cut.yaml").write_text("""
name: cut
stages:
  - name: cut
    call: wp_data.examples.demo:truncate
    args: {file: recording.bin, keep_fraction: 0.25}
""")
    r = _run([REPO / "wp", "run", "cut.yaml", "--out", "out"], cwd=tmp_path)
    assert "1 stage(s) ran" in r.stdout
    assert (tmp_path / "recording.bin").stat().st_size == 25
    assert (tmp_path / "out" / ".pipeline" / "cut.json").is_file()
    assert not (REPO / "out" / ".pipeline" / "cut.json").exists()
