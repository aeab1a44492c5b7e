"""The module structure: no import cycles anywhere in wp_data (the WAM and cache modules included),
the engines share one worker module, and the library parts named here never import a CLI."""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "wp_data"


def imports(path: Path) -> set[str]:
    """wp_data modules `path` imports, at any depth (a function-level import still ties modules)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("wp_data"):
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("wp_data")}
    return out


def graph(packages: list[str] | None = None) -> dict[str, set[str]]:
    """module -> the wp_data modules it imports; `packages` None: the whole library."""
    files = ([f for pkg in packages for f in (PACKAGE / pkg).glob("*.py")] if packages is not None
             else list(PACKAGE.rglob("*.py")))
    mods = {"wp_data." + ".".join(f.relative_to(PACKAGE).with_suffix("").parts): f
            for f in files if f.stem != "__init__"}
    return {m: imports(f) & set(mods) for m, f in mods.items()}


def test_no_import_cycles_in_the_library():
    g = graph()
    assert "wp_data.wam.interface" in g and "wp_data.cache.precompute" in g and "wp_data.sim.envs.libero_env" in g

    def reaches(start: str, target: str, seen: set[str]) -> bool:
        return any(n == target or (n not in seen and not seen.add(n) and reaches(n, target, seen)) for n in g[start])

    cycles = sorted(m for m in g if reaches(m, m, set()))
    assert cycles == [], f"modules on an import cycle: {cycles}"


def test_engines_share_the_worker_and_the_library_imports_no_cli():
    g = graph(["wam", "cache"])
    for engine in ("wp_data.cache.precompute", "wp_data.cache.ray_engine"):
        assert "wp_data.cache.episode_worker" in g[engine]
    assert "wp_data.cache.precompute" not in g["wp_data.cache.ray_engine"]
    assert not imports(PACKAGE / "wam" / "interface.py") & {"wp_data.wam.client", "wp_data.wam.tiny"}
    for f in [*(PACKAGE / "wam").glob("*.py"), *(PACKAGE / "cache").glob("*.py"), PACKAGE / "train" / "runtime.py",
              PACKAGE / "serving" / "policy_server.py"]:
        if f.stem != "cli":
            assert not {m for m in imports(f) if m.endswith(".cli") or m == "wp_data.cli"}, f


def test_lower_layers_do_not_reach_up():
    """train.runtime finds checkpoints without the loop; align resizes without the sources;
    the shards import no train; both servers share the protocol's lock and envelope."""
    assert "wp_data.train.loop" not in imports(PACKAGE / "train" / "runtime.py")
    assert not {m for m in imports(PACKAGE / "align.py") if m.startswith("wp_data.sources")}
    for f in (PACKAGE / "shards").glob("*.py"):
        assert not {m for m in imports(f) if m.startswith("wp_data.train")}, f
    for f in ("wam_server.py", "policy_server.py"):
        text = (PACKAGE / "serving" / f).read_text()
        assert "import threading" not in text and 'return {"status": "ok"' not in text, f
