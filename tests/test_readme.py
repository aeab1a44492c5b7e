"""The README's "One example per command" and "A custom rig" blocks, run as a newcomer runs them.

Every line of the block, in order, from a folder that is not the checkout, with the
README's relative paths, on data this test makes (teleop recordings, LIBERO HDF5 files,
a Hub dataset in a local HF cache). Only two things are changed, both through documented
flags: sizes are made tiny by flags appended to a line (argparse keeps the last value),
and the servers' ports are swapped for free ones. A README example that stops working
fails here; editing the block changes what runs.
"""
from __future__ import annotations

import os
import re
import shlex
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from support.factories import write_lerobot_v21, write_libero_hdf5
from support.recording_factory import write_teleop_recording
from support.rigs import write_episode_bags

pytestmark = pytest.mark.slow   # minutes on 2 cores: `./wp test --fast` leaves it out


ROOT = Path(__file__).resolve().parents[1]
HUB_REPO = "IPEC-COMMUNITY/libero_10_no_noops_1.0.0_lerobot"
MODEL = ["model.d_model=32", "model.n_heads=2", "model.conv_channels=[8,16]", "model.prior_hidden=64",
         "train.batch_size=8", "train.log_every=1", "train.warmup_steps=2"]

# Flags appended to the lines these patterns match (after "wp-data "): tiny sizes, nothing else.
TINY = {
    r"wam train ": ["--steps", "20", "--batch-size", "8", "--width", "8"],
    r"train (?!.*--smoke)": ["train.steps=4", *MODEL],
    r"train .*--smoke": ["--smoke-steps", "60", *MODEL],
    r"sim record ": ["--episodes", "1"],
    r"eval ": ["--episodes", "1", "--levels", "1", "--horizon", "4"],
}
# Lines this test does not run, each with where it is tested instead.
NOT_HERE = {
    r"run pipelines/demo.yaml": "the demo pipeline: tests/test_demo.py runs it (--quick)",
}


def readme_block(section: str = "One example per command") -> list[str]:
    """The command lines of the first code block under a README section."""
    text = (ROOT / "README.md").read_text()
    block = re.search(rf"## {re.escape(section)}\n.*?```\n(.*?)```", text, re.S)
    assert block, f"README.md: no '{section}' block"
    return [line for line in block.group(1).splitlines() if line.strip() and not line.startswith("#")]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, server: subprocess.Popen, log: Path, timeout: float = 120) -> None:
    end = time.time() + timeout
    while time.time() < end:
        if server.poll() is not None:
            pytest.fail(f"server exited {server.returncode}: {log.read_text()[-2000:]}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.3)
    pytest.fail(f"server on port {port} did not start in {timeout:.0f} s: {log.read_text()[-2000:]}")


def make_newcomer_data(here: Path) -> dict:
    """What a newcomer has before the block: rig recordings, LIBERO files, a cached Hub dataset."""
    (here / "rec").mkdir()
    for i in (1, 2):
        write_teleop_recording(here / "rec" / f"session_0{i}.mcap", "mcap", seconds=2.0, episodes=2, seed=i)
    (here / "libero_10").mkdir()
    for i in (1, 2):
        write_libero_hdf5(here / "libero_10" / f"task_{i}_demo.hdf5", n_demos=2, T=20, seed=i)
    hub = here / "hf_cache" / "hub"
    write_lerobot_v21(hub / f"datasets--{HUB_REPO.replace('/', '--')}" / "snapshots" / "0123abcd", n_episodes=2, T=16)
    return {"HF_HUB_CACHE": str(hub), "HF_LEROBOT_HOME": str(here / "hf_cache" / "lerobot"),
            "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
            "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}


def test_the_readme_block_names_what_this_test_adapts():
    lines = readme_block()
    assert lines and all(line.startswith("wp-data ") for line in lines), lines
    for pattern in [*TINY, *NOT_HERE]:               # a stale adaptation fails, too
        assert sum(bool(re.match(pattern, line.removeprefix("wp-data "))) for line in lines) == 1, pattern


def test_help_shows_defaults():
    out = subprocess.run([sys.executable, "-m", "wp_data.cli", "shards", "build", "--help"],
                         capture_output=True, text=True, check=True).stdout
    assert "default: 64" in " ".join(out.split()) and "(default: 10)" in out


def run_block(lines: list[str], here: Path, env: dict, ports: dict[str, str]) -> list[str]:
    """Every line in order from `here`: tiny sizes appended (TINY), ports swapped, servers
    left running until the block is done; returns the lines run."""
    servers: list[tuple[str, subprocess.Popen]] = []
    ran = []
    try:
        for line in lines:
            words = line.removeprefix("wp-data ")
            if any(re.match(p, words) for p in NOT_HERE):
                continue
            for old, new in ports.items():
                line = line.replace(old, new)
            argv = shlex.split(line, comments=True)
            argv += next((extra for p, extra in TINY.items() if re.match(p, words)), [])
            if argv[1] == "serve":
                log = here / f"serve_{argv[2]}.log"
                with open(log, "w") as f:
                    servers.append((argv[2], subprocess.Popen(argv, cwd=here, env=env, stdout=f,
                                                              stderr=subprocess.STDOUT)))
                wait_for_port(int(argv[argv.index("--port") + 1]), servers[-1][1], log)
                ran.append(line)
                continue
            p = subprocess.run(argv, cwd=here, env=env, capture_output=True, text=True, timeout=300)
            output = p.stdout + p.stderr
            assert p.returncode == 0, f"README line failed (exit {p.returncode}): {line}\n{output[-3000:]}"
            assert "Traceback" not in output and "non-writable" not in output, f"{line}\n{output[-3000:]}"
            ran.append(line)
    finally:
        for _, s in servers:
            s.terminate()
            s.wait(timeout=30)
    for name, _ in servers:
        text = (here / f"serve_{name}.log").read_text()
        assert "Traceback" not in text and "non-writable" not in text, text[-3000:]
    return ran


@pytest.mark.libero
def test_every_readme_example_runs_as_written(tmp_path):
    here = tmp_path / "newcomer"                     # not the checkout: relative paths start here
    here.mkdir()
    env = {**os.environ, **make_newcomer_data(here)}
    ports = {"8100": str(free_port()), "8200": str(free_port())}
    ran = run_block(readme_block(), here, env, ports)
    assert len(ran) == len(readme_block()) - len(NOT_HERE)
    assert (here / "pipelines" / "my_rig.yaml").exists() and (here / "runs" / "panda" / "eval.json").exists()


def test_the_custom_rig_walkthrough_runs_as_written(tmp_path):
    """"A custom rig, start to finish", on tests/support/rigs.py's arm6: three ROS 2 bags, one per
    episode, and the starter profile as inspect writes it (the walk-through says no edit is
    needed for this rig)."""
    here = tmp_path / "newcomer"
    here.mkdir()
    (here / "pipelines").mkdir()
    write_episode_bags(here / "rec", "arm6", n=3, seconds=3.0)
    env = {**os.environ, "HF_LEROBOT_HOME": str(here / "hf_cache" / "lerobot"), "HF_HUB_OFFLINE": "1",
           "OMP_NUM_THREADS": "1", "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    lines = readme_block("A custom rig, start to finish")
    ran = run_block(lines, here, env, {"8300": str(free_port())})
    assert len(ran) == len(lines)
    assert (here / "pipelines" / "arm6.yaml").exists() and (here / "runs" / "arm6").is_dir()
