"""`--engine ray` for ingest, validate, shards build (and precompute): one way to reach Ray.

`ray_session` joins the cluster named by `RAY_ADDRESS`, or starts a local Ray on this
machine's cores, and leaves an already initialised Ray alone (tests start one per module).
`map_ordered` is the one mapping the stages share (each stage keeps its own worker function,
so this module imports no stage): the work items become rows of a Ray
dataset, Ray Data runs `fn(*item)` on them in parallel, and the driver gets the results back
in item order, so every stage merges them exactly as its local loop does: ingest merges
its staged segments, validate merges per-episode findings into one report, shards build
writes shards by row range. The outputs equal the local engine's (tests/test_ray_engines.py).

On a cluster, every node needs wp-data installed and the sources and the output's parent
folder at the same path (a shared file system): ingest workers write their segments next
to the output, as the local workers do.
"""
from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager

from wp_data.errors import UserError


@contextmanager
def ray_session():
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
    """One work item on a Ray worker. A UserError comes back as data: the driver raises it
    with its own message and exit code, not wrapped in Ray's task error."""
    try:
        out = ("ok", fn(*row["item"]))
    except UserError as e:
        out = ("error", (str(e), e.exit_code))
    return {"i": row["i"], "out": out}


def map_ordered(fn: Callable, items: Iterable[tuple]) -> Iterator:
    """`fn(*item)` for every item on Ray workers (one CPU each), yielded in item order."""
    # items and results are Python objects (paths, profiles, findings, arrays): Ray Data keeps
    # such a column as Python objects and moves it with Ray's own serializer
    rows = [{"i": i, "item": item} for i, item in enumerate(items)]
    if not rows:
        return
    with ray_session() as ray:
        ds = ray.data.from_items(rows, override_num_blocks=len(rows))
        ds = ds.map(_run_row, fn_kwargs={"fn": fn}, num_cpus=1)
        done: dict[int, tuple] = {}
        nxt = 0
        for row in ds.iter_rows():   # Ray does not keep order: hold results until their turn
            done[int(row["i"])] = row["out"]
            while nxt in done:
                status, value = done.pop(nxt)
                if status == "error":
                    raise UserError(value[0], exit_code=value[1])
                yield value
                nxt += 1
