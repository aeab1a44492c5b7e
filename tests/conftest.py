import os
import subprocess
import tempfile
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

# hypothesis keeps its example database and a cache of the constants it mines from our modules
# in ./.hypothesis; the checkout is not a scratch space, so both go to a temp folder
from hypothesis import settings  # noqa: E402
from hypothesis.configuration import set_hypothesis_home_dir  # noqa: E402

set_hypothesis_home_dir(os.environ.get("HYPOTHESIS_STORAGE_DIRECTORY")
                        or tempfile.mkdtemp(prefix="wp_hypothesis_"))
settings.register_profile("wp", database=None)
settings.load_profile("wp")

REPO = Path(__file__).resolve().parents[1]

# the shared inputs (tiny recording, dataset, WAMs), built once per pytest process
from support.fixtures import demo_dataset, tiny_dataset, tiny_recording, tiny_wam, trained_tiny_wam  # noqa: E402,F401
# the markers mujoco, libero and ray, checked against what each test imported (support/needs.py),
# and the files longest first (support/order.py)
from support import needs, order  # noqa: E402
from support.needs import pytest_runtest_makereport  # noqa: E402,F401


def pytest_configure(config):
    needs.configure(config)
    order.configure(config)


def pytest_unconfigure(config):
    needs.unconfigure()


def pytest_collection_modifyitems(items):
    needs.add_implied_markers(items)
    order.longest_first(items)


def _checkout_state() -> str | None:
    """What git sees as changed or new in the checkout (None outside a git checkout)."""
    try:
        out = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--ignored", "--untracked-files=all"],
                             capture_output=True, text=True, timeout=60, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    # the environment and Python's bytecode caches are not the tests' writing
    return "\n".join(line for line in out.splitlines()
                     if "__pycache__" not in line and not line[3:].startswith((".venv/", "uv.lock")))


def pytest_sessionstart(session):
    session.config._wp_checkout = _checkout_state()


def pytest_sessionfinish(session, exitstatus):
    """Tests never write into the checkout: a run that did fails, naming the files."""
    before, after = getattr(session.config, "_wp_checkout", None), _checkout_state()
    if before is not None and after is not None and after != before:
        new = sorted(set(after.splitlines()) - set(before.splitlines()))
        if new:
            session.config.get_terminal_writer().line(
                "tests wrote into the checkout:\n  " + "\n  ".join(new), red=True)
            session.exitstatus = pytest.ExitCode.TESTS_FAILED


@pytest.fixture(autouse=True)
def normal_scheduling():
    """No test leaves its thread real-time (see scheduling.py): the rest of the suite, and
    everything this worker starts, would inherit SCHED_FIFO 99. The policy is put back either
    way, so one offender fails alone."""
    from support.scheduling import policy, restore
    before = policy()
    yield
    after = policy()
    if after != before:
        restore(before)
        pytest.fail(f"the test left its thread on scheduling policy {after} (was {before}): an AV1 "
                    "encoder opened on this thread as root (SVT-AV1 makes it SCHED_FIFO 99)?", pytrace=False)
