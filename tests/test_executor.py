"""The executor: a stage's items run here or in a pool, come back in item order, a UserError
keeps its message and exit code, every process opens the stage's per-worker resource once
(the caller's own serves this process), workers are capped by the work and the machine, and
pool children die with their parent (kill -9)."""
from __future__ import annotations

import ast
import logging
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from wp_data.core.errors import UserError
from wp_data.core import executor
from wp_data.core.executor import Executor, PerWorker, prefetch

PACKAGE = Path(__file__).resolve().parents[1] / "wp_data"


def _slow_square(i: int, delay: float) -> int:
    time.sleep(delay)
    return i * i


def _refuse(i: int) -> int:
    if i == 2:
        raise UserError(f"item {i} refused", exit_code=3)
    return i


class _Resource:
    """A stage's per-worker resource: its `tag`, one file per process that opened one, and
    whether it was closed."""

    def __init__(self, folder: str, tag: str):
        self.tag, self.closed = tag, False
        Path(folder, f"setup_{os.getpid()}").touch()

    def close(self) -> None:
        self.closed = True


def _mark(folder: str, tag: str) -> PerWorker:
    return PerWorker(_Resource, (folder, tag))


def _tagged(resource: _Resource, i: int) -> tuple[int, str, int]:
    assert not resource.closed
    return i, resource.tag, os.getpid()


def _started(folder: Path) -> set[int]:
    return {int(p.name.split("_")[1]) for p in folder.glob("setup_*")}


def test_results_come_back_in_item_order_from_a_pool():
    # later items finish first: the pool must still yield in item order
    items = [(i, 0.3 if i == 0 else 0.0) for i in range(6)]
    assert list(Executor(workers=2).map(_slow_square, items)) == [i * i for i in range(6)]
    assert list(Executor().map(_slow_square, items)) == [i * i for i in range(6)]


@pytest.mark.parametrize("workers", [1, 2])
def test_a_user_error_keeps_its_message_and_exit_code(workers):
    with pytest.raises(UserError, match="item 2 refused") as e:
        list(Executor(workers=workers).map(_refuse, [(i,) for i in range(4)]))
    assert e.value.exit_code == 3


def test_the_resource_opens_once_in_every_process_that_runs_items(tmp_path):
    got = list(Executor(workers=2).map(_tagged, [(i,) for i in range(5)], worker=_mark(str(tmp_path), "wam")))
    assert [g[:2] for g in got] == [(i, "wam") for i in range(5)]
    assert {pid for _, _, pid in got} <= _started(tmp_path)
    assert os.getpid() not in _started(tmp_path)   # the pool's children, not this process


def test_the_parent_works_too_and_opens_its_resource_first(tmp_path):
    got = list(Executor(workers=2).map(_tagged, [(i,) for i in range(6)], worker=_mark(str(tmp_path), "policy"),
                                       parent_works=True))
    assert [g[:2] for g in got] == [(i, "policy") for i in range(6)]
    assert os.getpid() in _started(tmp_path) and len(_started(tmp_path)) == 2   # here + one child


def test_workers_are_capped_by_the_work_and_the_machine(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="wp_data.core.executor")
    executor._CAPPED.clear()
    one = tmp_path / "one"
    one.mkdir()
    # eval --workers 6 --episodes 1: no pool at all, the item runs here
    got = list(Executor(workers=6).map(_tagged, [(0,)], worker=_mark(str(one), "sim")))
    assert got == [(0, "sim", os.getpid())] and _started(one) == {os.getpid()}
    list(Executor(workers=6).map(_tagged, [(1,)], worker=_mark(str(one), "sim")))
    assert sum("capped to 1" in r.message for r in caplog.records) == 1   # once, however many batches
    two = tmp_path / "two"
    two.mkdir()
    list(Executor(workers=6).map(_tagged, [(0,), (1,)], worker=_mark(str(two), "sim")))
    assert 1 <= len(_started(two)) <= min(2, os.cpu_count() or 1)
    assert Executor(workers=6).processes(3) == min(3, os.cpu_count() or 1)


def test_bad_options_are_refused():
    with pytest.raises(UserError, match="--workers must be at least 1"):
        Executor(workers=0)
    with pytest.raises(UserError, match="--engine must be one of local, ray"):
        Executor(engine="slurm")


def test_the_callers_own_resource_serves_every_item_here_and_stays_open(tmp_path):
    mine = _Resource(str(tmp_path), "reader")
    got = list(Executor(workers=4).map(_tagged, [(i,) for i in range(3)],
                                       worker=PerWorker(_Resource, (str(tmp_path), "other"), here=mine)))
    assert got == [(i, "reader", os.getpid()) for i in range(3)]
    assert not mine.closed and _started(tmp_path) == {os.getpid()}   # no pool, nothing else opened


def test_a_resource_opened_here_is_closed_when_its_items_are_done(tmp_path):
    opened = []

    class Kept(_Resource):
        def __init__(self, *args):
            super().__init__(*args)
            opened.append(self)

    assert [g[1] for g in Executor().map(_tagged, [(0,), (1,)], worker=PerWorker(Kept, (str(tmp_path), "sim")))] == ["sim"] * 2
    assert len(opened) == 1 and opened[0].closed


def test_a_resource_that_streams_runs_this_processs_items_itself(tmp_path):
    class Streaming(_Resource):
        def stream(self, items):   # e.g. decode ahead in threads while the WAM infers
            return iter([(i, "streamed") for i, in items])

    got = Executor(workers=4).map(_tagged, [(0,), (1,)], worker=PerWorker(_Resource, (), here=Streaming(str(tmp_path), "x")))
    assert list(got) == [(0, "streamed"), (1, "streamed")]


def test_prefetch_keeps_order_and_bounds_the_read_ahead():
    running, most, lock = [0], [0], threading.Lock()

    def read(i):
        with lock:
            running[0] += 1
            most[0] = max(most[0], running[0])
        time.sleep(0.01 * (i % 3))
        with lock:
            running[0] -= 1
        return i

    got = []
    for i in prefetch(read, range(12), ahead=3, threads=2):
        got.append(i)
        time.sleep(0.005)
    assert got == list(range(12)) and most[0] <= 2


def test_prefetch_raises_the_items_error_in_order():
    def read(i):
        if i == 3:
            raise UserError("episode 3 unreadable")
        return i

    got = []
    with pytest.raises(UserError, match="episode 3"):
        for i in prefetch(read, range(6), ahead=2):
            got.append(i)
    assert got == [0, 1, 2]


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"   # an unreaped zombie runs nothing


DRIVER = textwrap.dedent("""
    import os, sys, time
    from pathlib import Path
    from wp_data.core.executor import Executor, PerWorker

    def opened(folder):
        Path(folder, f"child_{os.getpid()}").touch()

    def slow(resource, i):
        time.sleep(600)

    if __name__ == "__main__":
        folder, start = sys.argv[1], sys.argv[2]
        for _ in Executor(workers=2).map(slow, [(0,), (1,)], worker=PerWorker(opened, (folder,)), start=start):
            pass
""")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc and PR_SET_PDEATHSIG are Linux's")
@pytest.mark.parametrize("start", ["forkserver", "spawn"])
def test_pool_children_die_with_their_parent_on_kill_9(tmp_path, start):
    script = tmp_path / "driver.py"
    script.write_text(DRIVER)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path), start], cwd=tmp_path)
    deadline = time.time() + 120
    while len(list(tmp_path.glob("child_*"))) < 2 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    children = {int(p.name.split("_")[1]) for p in tmp_path.glob("child_*")}
    # the forkserver (if any) is the parent of the pool's children
    servers = {int(Path(f"/proc/{c}/stat").read_text().rsplit(")", 1)[1].split()[1]) for c in children} - {proc.pid}
    assert len(children) == 2, "the pool never started"
    assert all(_alive(p) for p in children | servers)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    while any(_alive(p) for p in children | servers) and time.time() < deadline:
        time.sleep(0.1)
    left = [p for p in children | servers if _alive(p)]
    for p in left:   # do not leak them into the rest of the suite
        os.kill(p, signal.SIGKILL)
    assert not left, f"survived their parent: {left} (children {children}, servers {servers})"


def test_only_the_executor_starts_processes_or_ray():
    banned = {"multiprocessing", "ray", "concurrent.futures"}
    for f in PACKAGE.rglob("*.py"):
        if f.name == "executor.py":
            continue
        for node in ast.walk(ast.parse(f.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            hit = {n for n in names if n.split(".")[0] in banned or n in banned}
            if f.relative_to(PACKAGE).as_posix() in ("sources/image_decode.py", "sim/envs/rendering.py"):
                # decode threads, and a thread per camera holding its GL context: no stage's executor (see there)
                hit -= {"concurrent.futures"}
            assert not hit, f"{f}: imports {hit}"


def test_on_done_reports_each_item_as_it_ends_in_any_engine_path(tmp_path):
    """A progress bar moves as items finish, not only when their turn in the output comes."""
    for ex, kw in [(Executor(), {}), (Executor(workers=2), {"parent_works": True}), (Executor(workers=2), {})]:
        seen = []
        assert list(ex.map(_slow_square, [(i, 0.01) for i in range(5)], on_done=seen.append, **kw)) == [i * i for i in range(5)]
        assert sorted(seen) == list(range(5))
