"""The house plan, checked on the import graph (every module, package `__init__`s included).

Rooms in layers, lowest first; a module may import its own layer and the ones below, never
above, and no two folders import each other even through modules that each point down: the
core (errors, the episode model, the output rule, the executor, profiles), the wire and the
robots as data; the LeRobot format; reading and aligning sources; the data stages (validate,
ingest and inspect); the WAM; the prior cache; training shards; training; the simulator's
environments; policies (what the evaluator and the servers run); recording; evaluation;
serving and the Hub; pipelines and the examples; the CLI. The package root holds only rooms.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "wp_data"

LAYERS = [
    ["wp_data", "wp_data.core", "wp_data.wire", "wp_data.embodiments"],
    ["wp_data.lerobot"],
    ["wp_data.sources"],
    ["wp_data.validate", "wp_data.ingest"],
    ["wp_data.wam"],
    ["wp_data.cache"],
    ["wp_data.shards"],
    ["wp_data.train"],
    ["wp_data.sim", "wp_data.sim.envs"],
    ["wp_data.policies"],
    ["wp_data.sim.recording"],
    ["wp_data.sim.evaluation"],
    ["wp_data.serving", "wp_data.hub"],
    ["wp_data.pipeline", "wp_data.examples"],
    ["wp_data.cli"],
]
DATA_STAGES = ("wp_data.lerobot", "wp_data.sources", "wp_data.validate", "wp_data.ingest", "wp_data.wam", "wp_data.cache",
               "wp_data.shards")
# the package root holds only these; everything else lives in a room named for one idea
ROOT_ENTRIES = {"__init__.py", "__main__.py", "cli", "share"}
# only the executor starts processes or Ray
PROCESS_MODULES = {"multiprocessing", "ray", "concurrent.futures.ProcessPoolExecutor"}


def module_name(f: Path) -> str:
    parts = f.relative_to(PACKAGE).with_suffix("").parts
    return ".".join(("wp_data",) + (parts[:-1] if parts[-1] == "__init__" else parts))


def imports(path: Path, importer: str = "") -> set[str]:
    """Every module `path` imports, at any depth (a function-level import still ties modules).
    `from pkg import mod` inside `pkg` ties only `mod`: the package an importer lives in is
    already initialised before the importer runs, so that edge closes no cycle."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            if not (importer + ".").startswith(node.module + "."):
                out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
    return out


MODULES = {module_name(f): f for f in PACKAGE.rglob("*.py") if "share" not in f.relative_to(PACKAGE).parts}
GRAPH = {m: imports(f, m) & set(MODULES) for m, f in MODULES.items()}


def layer(mod: str) -> int:
    """The layer of the longest prefix that names `mod` or a package above it."""
    best = (-1, -1)
    for i, names in enumerate(LAYERS):
        for name in names:
            prefix = name != "wp_data"   # the root package is itself, not everything under it
            if (mod == name or (prefix and mod.startswith(name + "."))) and len(name) > best[0]:
                best = (len(name), i)
    assert best[1] >= 0, f"{mod} is in no layer of tests/test_structure.py: give it one"
    return best[1]


def in_package(mod: str, packages: tuple[str, ...]) -> bool:
    return any(mod == p or mod.startswith(p + ".") for p in packages)


def test_the_graph_sees_every_module_and_package():
    assert {"wp_data.validate", "wp_data.lerobot.reader", "wp_data.sim.envs.libero_env", "wp_data.core.executor"} <= set(GRAPH)
    assert "wp_data.validate.run" in GRAPH["wp_data.validate"]   # an __init__'s own imports count


def test_no_import_cycles():
    def reaches(start: str, target: str, seen: set[str]) -> bool:
        return any(n == target or (n not in seen and not seen.add(n) and reaches(n, target, seen))
                   for n in GRAPH[start])

    cycles = sorted(m for m in GRAPH if reaches(m, m, set()))
    assert cycles == [], f"modules on an import cycle: {cycles}"


def folder(mod: str) -> str:
    """The package a module's file sits in (a package's `__init__` is its own folder)."""
    return mod if (PACKAGE.parent / mod.replace(".", "/")).is_dir() else mod.rsplit(".", 1)[0]


def test_no_folder_loop():
    """Folders (packages) import each other without a loop, even where every module-level edge
    points down: serving -> sim -> serving was one."""
    edges = {}
    for m, deps in GRAPH.items():
        edges.setdefault(folder(m), set()).update(folder(n) for n in deps if folder(n) != folder(m))
    def below(start: str, seen: set[str]) -> set[str]:
        for n in edges.get(start, ()):
            if n not in seen:
                seen.add(n)
                below(n, seen)
        return seen
    loops = sorted(f for f in edges if f in below(f, set()))
    assert loops == [], f"folders on an import loop: {loops}"


def test_the_package_root_holds_only_rooms():
    loose = sorted(p.name for p in PACKAGE.iterdir() if p.name not in ROOT_ENTRIES and p.name != "__pycache__"
                   and not (p.is_dir() and (p / "__init__.py").exists()))
    assert loose == [], f"loose at the package root (give each a room): {loose}"


def test_no_module_imports_a_higher_layer():
    upward = sorted(f"{m} (layer {layer(m)}) imports {n} (layer {layer(n)})"
                    for m, deps in GRAPH.items() for n in deps if layer(n) > layer(m))
    assert upward == [], "\n".join(upward)


def test_data_stages_import_no_sim_train_or_serving():
    bad = sorted(f"{m} imports {n}" for m, deps in GRAPH.items() if in_package(m, DATA_STAGES)
                 for n in deps if in_package(n, ("wp_data.sim", "wp_data.train", "wp_data.serving"))
                 )
    assert bad == [], bad


def test_the_format_package_imports_no_stage():
    core = tuple(p for p in LAYERS[0] if p != "wp_data")
    bad = sorted(f"{m} imports {n}" for m, deps in GRAPH.items() if in_package(m, ("wp_data.lerobot",))
                 for n in deps if not in_package(n, ("wp_data.lerobot", *core)))
    assert bad == [], bad


def test_only_the_executor_starts_processes_or_ray():
    bad = sorted(f"{m} imports {sorted(imports(f) & PROCESS_MODULES)}" for m, f in MODULES.items()
                 if m != "wp_data.core.executor" and imports(f) & PROCESS_MODULES)
    assert bad == [], bad


def test_the_library_never_imports_the_cli():
    bad = sorted(f"{m} imports {n}" for m, deps in GRAPH.items() if not in_package(m, ("wp_data.cli",))
                 for n in deps if in_package(n, ("wp_data.cli",)))
    assert bad == [], bad


def test_both_servers_share_the_protocols_lock_and_envelope():
    for f in ("wam_server.py", "policy_server.py"):
        text = (PACKAGE / "serving" / f).read_text()
        assert "import threading" not in text and 'return {"status": "ok"' not in text, f
        assert "ComputeLock" in text and "ok_response" in text, f


# a robot's names: its cameras, its MuJoCo names, its type, its proprio map
ROBOT_LITERAL = re.compile(r"agentview|eye_in_hand|\bpanda|Panda\b|libero_8_to_9|^wrist$|^wrist_image$")
# where such a name is not a robot's: Cosmos's and World Pilot's own view names (the WAM
# contract) and openpi's LIBERO request keys (its protocol)
NOT_A_ROBOT = {"wp_data.wam.interface": {"wrist"}, "wp_data.cache.worldpilot_npz": {"wrist"},
               "wp_data.wire.openpi": {"observation/wrist_image"}}


def robot_literals(path: Path) -> list[tuple[int, str]]:
    """String constants naming a robot, but docstrings and the name given to `simulated(...)`
    (how an env picks its robot's file)."""
    tree = ast.parse(path.read_text())
    skip = {id(n.body[0].value) for n in ast.walk(tree)
            if isinstance(n, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
            and n.body and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
    skip |= {id(a) for n in ast.walk(tree) if isinstance(n, ast.Call)
             and getattr(n.func, "id", getattr(n.func, "attr", None)) == "simulated" for a in n.args}
    return [(n.lineno, n.value) for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)
            and id(n) not in skip and ROBOT_LITERAL.search(n.value)]


def test_no_robot_literal_outside_the_embodiments():
    """Robots are data (wp_data/embodiments/): adding one to the simulator is a file, not a grep."""
    hits = sorted(f"{f.relative_to(PACKAGE.parent)}:{line}: {text[:60]!r}" for m, f in MODULES.items()
                  if not in_package(m, ("wp_data.embodiments",))
                  for line, text in robot_literals(f) if text not in NOT_A_ROBOT.get(m, ()))
    assert hits == [], "robot names written in code (put them in wp_data/embodiments/):\n" + "\n".join(hits)


def test_the_robot_literal_check_sees_one():
    probe = PACKAGE.parent / "tests" / "test_structure.py"   # this file names them, in strings
    assert any(text == "wrist" for _, text in robot_literals(probe))
