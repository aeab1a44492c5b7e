"""Where a stage's per-item work runs: here, in a process pool, or on Ray.

A stage states its work once, as `fn(*item)` over a list of items (segments, episodes,
files, trials), and takes an `Executor` from its caller (the CLI's --engine/--workers, a
pipeline stage's `executor:` mapping); the executor decides where each call runs. It
promises:

- **Item order.** `Executor.map` yields results in item order on every engine, so a stage
  merges them as its serial loop would and its output is byte-identical across engines
  (tests/test_ray_engines.py, the resume tests).
- **One error type.** A `UserError` raised by `fn` anywhere (a pool child, a Ray worker)
  comes back as data and is raised here with its own message and exit code.
- **Per-worker resources.** A stage whose items share something costly (a simulator, a
  policy, a WAM, a dataset reader) names it as a `PerWorker`: opened once in each process
  that runs items, and passed to every item as `fn(resource, *item)`. The caller's own,
  already open (`here`), serves the items this process runs. On Ray a resource makes the
  workers an actor pool, one GPU per actor where the cluster has GPUs.
- **Bounded workers.** A pool never has more processes than min(workers, items, CPUs),
  logged once when capped; one item, or one worker, runs here with no pool at all.
- **Children die with their parent**, kill -9 included: each pool child watches a pipe
  that only the parent holds open, and the forkserver (when a stage preloads into one)
  gets PR_SET_PDEATHSIG.

Engines: `local` (here, or a pool started with `spawn` or `forkserver`, as the stage
needs) and `ray` (the cluster named by RAY_ADDRESS, else a local Ray on this machine's
cores). On a cluster, every node needs wp-data and the stage's inputs and output's parent
at the same path (a shared file system).

`prefetch` is the one read-ahead helper: a thread reads the next items while the caller
works on this one (ingest reads episodes while it encodes; precompute decodes while the
WAM infers).
"""
from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import signal
import sys
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass

from wp_data.core.errors import UserError

log = logging.getLogger(__name__)
ENGINES = ("local", "ray")
_CAPPED: set[tuple[int, int]] = set()   # (asked, given) already logged


@dataclass(frozen=True)
class PerWorker:
    """What each worker opens once and runs all its items with: `open(*args)`.

    `here`: that resource already open in the caller's process (the reader it verified, the
    WAM it loaded). With `here`, the local engine runs every item in this process with it
    and opens nothing, whatever `workers` says (a stage's `workers` then means threads
    inside the resource). A resource with `stream(items)` runs this process's items itself,
    in order (precompute decodes the next episodes in threads while the WAM infers this one);
    one with `close()` is closed when its items are done, unless it is the caller's `here`.
    """

    open: Callable[..., object]
    args: tuple = ()
    here: object = None


@dataclass(frozen=True)
class Executor:
    """How a stage runs its items: `engine` local or ray, up to `workers` at a time."""

    engine: str = "local"
    workers: int = 1
    # a pipeline stage's `executor:` mapping: a misspelt key is an error, not the default
    __pydantic_config__ = {"extra": "forbid"}

    def __post_init__(self):
        if self.engine not in ENGINES:
            raise UserError(f"--engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if int(self.workers) < 1:
            raise UserError(f"--workers must be at least 1, got {self.workers}")
        object.__setattr__(self, "workers", int(self.workers))

    def map(self, fn: Callable, items: Iterable[tuple], *, worker: PerWorker | None = None,
            start: str = "spawn", preload: Sequence[str] = (), parent_works: bool = False,
            on_done: Callable[[int], None] | None = None) -> Iterator:
        """`fn(*item)`, or `fn(resource, *item)` with a `worker`, for every item, yielded in item order.

        `start`, `preload`: how pool children start (spawn, or forkserver with modules imported
        once for all children). `parent_works`: this process runs items too while the pool
        starts (it takes them from the back; the pool from the front). `on_done(i)`: called
        here as soon as item i is done, in whatever order items finish (a progress bar that
        moves while results still wait for their turn).
        """
        items = list(items)
        if not items:
            return iter(())
        n = self.processes(len(items))
        here = worker is not None and worker.here is not None
        if self.engine == "local" and n > 1 and not here:
            return _pool_map(fn, items, worker, n, start, preload, parent_works, on_done)
        if self.engine == "ray":
            results = _ray_map(fn, items, worker, self.workers)
        else:
            results = _here(fn, items, worker)
        return results if on_done is None else _reporting(results, on_done)

    def processes(self, n_items: int) -> int:
        """Processes for `n_items` items: min(workers, items, CPUs), logged when capped."""
        n = min(self.workers, n_items, os.cpu_count() or 1)
        if n < self.workers and (self.workers, n) not in _CAPPED:   # a stage may map batch after batch
            _CAPPED.add((self.workers, n))
            log.info("--workers %d capped to %d (%d item(s), %d CPU(s))", self.workers, n, n_items,
                     os.cpu_count() or 1)
        return max(1, n)


# ----------------------------------------------------------------------------- item results

def _call(fn: Callable, item: tuple) -> tuple[str, object]:
    """One item anywhere. A UserError comes back as data: raised by the driver with its own
    message and exit code, not wrapped in a pool's or Ray's error."""
    try:
        return "ok", fn(*item)
    except UserError as e:
        return "error", (str(e), e.exit_code)


def _value(out: tuple[str, object]):
    status, value = out
    if status == "error":
        raise UserError(value[0], exit_code=value[1])
    return value


def _reporting(results: Iterator, on_done: Callable[[int], None]) -> Iterator:
    for i, value in enumerate(results):
        on_done(i)
        yield value


class _Opened:
    """A worker's resource in this process: the caller's `here`, or opened now (and closed by `close`)."""

    def __init__(self, worker: PerWorker | None):
        self.owned = worker is not None and worker.here is None
        self.resource = None if worker is None else worker.here if not self.owned else worker.open(*worker.args)
        self.worker = worker

    def item(self, item: tuple) -> tuple:
        return item if self.worker is None else (self.resource, *item)

    def close(self) -> None:
        if self.owned and hasattr(self.resource, "close"):
            self.resource.close()
        self.resource = None


def _here(fn: Callable, items: list, worker: PerWorker | None) -> Iterator:
    mine = _Opened(worker)
    try:
        if hasattr(mine.resource, "stream"):
            yield from mine.resource.stream(items)
        else:
            for item in items:
                yield fn(*mine.item(item))
    finally:
        mine.close()


# ----------------------------------------------------------------------------- process pool

_CHILD: _Opened | None = None   # a pool child's resource, opened by _child_start


def _pool_map(fn, items: list, worker: PerWorker | None, n: int, start: str, preload: Sequence[str],
              parent_works: bool, on_done: Callable[[int], None] | None = None) -> Iterator:
    ctx = multiprocessing.get_context(start)
    if start == "forkserver":
        # this module too: the forkserver imports it first and so dies with this process
        ctx.set_forkserver_preload([__name__, *preload])
    # before the pool starts: a resource that cannot open (a policy that cannot load) fails once, here
    mine = _Opened(worker) if parent_works else None
    alive_r, alive_w = ctx.Pipe(duplex=False)   # only this process holds alive_w
    pool = ProcessPoolExecutor(n - 1 if parent_works else n, mp_context=ctx, initializer=_child_start,
                               initargs=(alive_r, worker))
    try:
        futures = [pool.submit(_child_call, fn, item) for item in items]
        if on_done is not None:   # runs on the pool's result thread, as each child's item ends
            for i, fut in enumerate(futures):
                fut.add_done_callback(lambda f, i=i: f.cancelled() or on_done(i))
        done = _work_from_back(fn, items, futures, mine, on_done) if parent_works else {}
        for i, fut in enumerate(futures):
            yield _value(done.pop(i) if i in done else fut.result())
        pool.shutdown(wait=True)
    finally:
        _stop(pool)
        alive_w.close()
        alive_r.close()
        if mine is not None:
            mine.close()


def _child_call(fn: Callable, item: tuple) -> tuple[str, object]:
    return _call(fn, _CHILD.item(item))


def _work_from_back(fn, items: list, futures: list, mine: _Opened,
                    on_done: Callable[[int], None] | None = None) -> dict[int, tuple]:
    """This process as one more worker: items the pool has not started yet, from the back
    (a queued future can still be cancelled), while the pool's children start (seconds)."""
    done = {}
    for i in reversed(range(len(items))):
        if futures[i].cancel():
            done[i] = _call(fn, mine.item(items[i]))
            if on_done is not None:
                on_done(i)
    return done


def _stop(pool: ProcessPoolExecutor) -> None:
    """End the pool now (an error, or the caller stopped reading): queued items are dropped and
    running children killed, not waited for."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        if p.is_alive():
            p.kill()
    for p in processes:
        p.join(timeout=5)


def _child_start(alive, worker: PerWorker | None) -> None:
    """Pool child initializer: die with the parent, then open this child's resource (it lives
    as long as the child)."""
    global _CHILD
    threading.Thread(target=_exit_on_eof, args=(alive,), daemon=True, name="parent-watch").start()
    _CHILD = _Opened(worker)


def _exit_on_eof(alive) -> None:
    # the parent holds the only write end: EOF means it is gone (kill -9 included);
    # os._exit because the main thread may be deep in an item
    try:
        alive.recv()
    except (EOFError, OSError):
        pass
    os._exit(1)


def _die_with_parent() -> None:
    """Linux: SIGKILL this process when its parent dies (PR_SET_PDEATHSIG)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)   # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() == 1:   # the parent died before prctl took effect
        os._exit(1)


# the forkserver runs `python -c "from multiprocessing.forkserver import main; ..."` and
# imports its preloads (this module first) before serving: bind its life to the parent's
if sys.argv == ["-c"] and "multiprocessing.forkserver" in sys.modules and multiprocessing.parent_process() is None:
    _die_with_parent()


# ----------------------------------------------------------------------------- Ray

@contextmanager
def ray_session():
    """Join RAY_ADDRESS's cluster or start a local Ray on this machine's cores; a Ray already
    initialised (tests start one per module) is left alone."""
    try:
        import ray
    except ImportError:
        raise UserError("--engine ray needs Ray: install wp-data[ray]") from None
    started = not ray.is_initialized()
    if started:
        quiet = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
        if os.environ.get("RAY_ADDRESS"):   # an existing cluster brings its own resources
            ray.init(**quiet)
        else:
            ray.init(num_cpus=os.cpu_count() or 2, **quiet)
    # Ray Data logs a progress table every few seconds; the stages have their own bars
    logging.getLogger("ray.data").setLevel(logging.WARNING)
    ray.data.DataContext.get_current().enable_progress_bars = False
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def _run_row(row: dict, fn: Callable) -> dict:
    return {"i": row["i"], "out": _call(fn, row["item"])}


class _Actor:
    """One Ray actor: its resource opened once, then its items (the WAM stays open between them)."""

    def __init__(self, fn: Callable, worker: PerWorker):
        self.mine = _Opened(worker)
        self.fn = fn

    def __call__(self, row: dict) -> dict:
        return {"i": row["i"], "out": _call(self.fn, self.mine.item(row["item"]))}


def _ray_map(fn, items: list, worker: PerWorker | None, workers: int) -> Iterator:
    """Items as rows of a Ray dataset: tasks of one CPU each, or (with a resource) an actor
    pool of min(workers, items) actors, one GPU each where the cluster has GPUs."""
    # items and results are Python objects (paths, profiles, findings, arrays): Ray Data keeps
    # such a column as Python objects and moves it with Ray's own serializer
    rows = [{"i": i, "item": item} for i, item in enumerate(items)]
    if worker is not None and worker.here is not None:   # the caller's own stays with the caller
        worker = PerWorker(worker.open, worker.args)
    with ray_session() as ray:
        ds = ray.data.from_items(rows, override_num_blocks=len(rows))
        if worker is None:
            ds = ds.map(_run_row, fn_kwargs={"fn": fn}, num_cpus=1)
        else:
            gpus = int(ray.cluster_resources().get("GPU", 0))
            size = min(workers, len(rows), gpus) if gpus else min(workers, len(rows))
            ds = ds.map(_Actor, fn_constructor_args=(fn, worker), concurrency=max(1, size),
                        num_cpus=1, num_gpus=1 if gpus else 0)
        yield from _in_order((int(r["i"]), r["out"]) for r in ds.iter_rows())


def _in_order(pairs: Iterable[tuple[int, tuple]]) -> Iterator:
    """Ray does not keep order: hold each result until its turn."""
    done: dict[int, tuple] = {}
    nxt = 0
    for i, out in pairs:
        done[i] = out
        while nxt in done:
            yield _value(done.pop(nxt))
            nxt += 1


# ----------------------------------------------------------------------------- read-ahead

def prefetch(fn: Callable, items: Sequence, ahead: int = 1, threads: int = 1) -> Iterator:
    """`fn(item)` for every item, in order, computed `ahead` items ahead in `threads` threads
    while the caller works on the current one. Worth it when `fn` releases the GIL (decoding,
    file reads); at most `ahead` results wait besides the one the caller holds."""
    items = list(items)
    with ThreadPoolExecutor(max(1, threads), thread_name_prefix="prefetch") as pool:
        window = deque(pool.submit(fn, it) for it in items[:max(1, ahead)])
        nxt = len(window)
        try:
            while window:
                fut = window.popleft()
                value = fut.result()
                del fut   # the caller, not this frame, decides how long a result lives
                if nxt < len(items):
                    window.append(pool.submit(fn, items[nxt]))
                    nxt += 1
                yield value
                del value
        finally:
            for fut in window:
                fut.cancel()
