"""Files that ship with the package: pipeline files and recording profiles (`pipelines/`),
JSON Schemas (`schemas/`) and training recipes (`train/`).

They live at the checkout's top level, where the product layout puts them. `wp_data/share/`
holds one link to each of those folders, so `importlib.resources` reaches the same files
in a checkout and in an installed wheel (hatchling copies what the links point to into
the wheel).
"""
from __future__ import annotations

from importlib.resources import files
from pathlib import Path

FOLDERS = ("pipelines", "schemas", "train")


def folder(name: str) -> Path:
    """The shipped folder `name` (one of FOLDERS) on disk."""
    if name not in FOLDERS:
        raise ValueError(f"no shipped folder {name!r}; have {FOLDERS}")
    # a wheel installs unpacked, so the package's resources are plain files
    return Path(str(files("wp_data") / "share" / name))


def find(path: str | Path, name: str) -> Path:
    """`path` when it exists; else the shipped file it names in folder `name`.

    So `demo`, `demo.yaml` and `pipelines/demo.yaml` reach the shipped demo pipeline from
    any directory. A path that names neither comes back unchanged, for the caller's
    "no such file" error."""
    path = Path(path)
    if path.exists() or path.parent not in (Path("."), Path(name)):
        return path
    candidate = folder(name) / (path.name if path.suffix else f"{path.name}.yaml")
    return candidate if candidate.is_file() else path
