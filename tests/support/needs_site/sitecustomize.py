"""Which test imported MuJoCo, LIBERO or Ray, in every Python process the tests start.

conftest loads this module into the pytest process and puts its folder first on PYTHONPATH,
so each Python the tests start (a CLI subprocess, a spawned pool worker, a Ray worker) loads it
too. Each `import` statement that names one of the packages below appends one line, the test
that was running (pytest's PYTEST_CURRENT_TEST, which children inherit) and what it needs, to
the file named by WP_NEEDS_LOG; conftest then checks that test's markers. An import statement
is seen each time it runs, imported before or not, and the library imports these packages
inside the functions that use them, so a test is seen when it runs the simulator, not when a
module happens to be loaded.
"""
from __future__ import annotations

import builtins
import os

# the top-level packages that mean MuJoCo or Ray runs; LIBERO by the parts that build or list
# its scenes (robosuite's compatibility patch and LIBERO's config paths, which every robosuite
# task imports, are not LIBERO)
RUNS = {"mujoco": "mujoco", "robosuite": "mujoco", "ray": "ray"}
LIBERO = ("libero.libero.envs", "libero.libero.benchmark", "libero.libero.get_libero_path", "liberoplus")


def need_of(name: str, fromlist) -> str | None:
    top = name.partition(".")[0]
    if top in RUNS:
        return RUNS[top]
    if top in ("libero", "liberoplus"):
        names = [f"{name}.{item}" for item in fromlist or ()] or [name]
        if any(n == p or n.startswith(p + ".") for n in names for p in LIBERO):
            return "libero"
    return None


_real_import = builtins.__import__
_written: set[tuple[str, str]] = set()


def _import(name, globals=None, locals=None, fromlist=(), level=0):
    need = need_of(name, fromlist) if level == 0 else None
    if need is not None:
        # a child given an environment copied before the test began has no PYTEST_CURRENT_TEST:
        # "?" stands for whichever test its pytest process is running
        log, test = os.environ.get("WP_NEEDS_LOG"), os.environ.get("PYTEST_CURRENT_TEST", "? (?)")
        if log and (test, need) not in _written:
            _written.add((test, need))
            with open(log, "a") as f:       # one short line per write: appends do not interleave
                f.write(f"{test.rpartition(' (')[0]}\t{need}\n")
    return _real_import(name, globals, locals, fromlist, level)


_import._wp_needs = True
if not getattr(builtins.__import__, "_wp_needs", False):     # once, loaded by conftest or at startup
    builtins.__import__ = _import
