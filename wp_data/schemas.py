"""The one registry of JSON Schemas: every file a user writes or a tool reads, generated
from its model.

`python -m wp_data.schemas [FOLDER]` rewrites them (default: the shipped `schemas/`);
`tests/test_schemas.py` fails when a committed file is stale.
"""
from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

from wp_data import shipped

# schema file -> "module:Model"
SCHEMAS = {
    "profile.schema.json": "wp_data.profile:Profile",
    "pipeline.schema.json": "wp_data.pipeline:PipelineFile",
    "recipe.schema.json": "wp_data.train.recipe:Recipe",
    "report.schema.json": "wp_data.validate.report:Report",
    "cache_manifest.schema.json": "wp_data.cache.prior_cache:CacheManifest",
    "shards_manifest.schema.json": "wp_data.shards:ShardManifest",
}


def schema(file: str) -> dict:
    """The JSON Schema registered as `file`, e.g. `report.schema.json`."""
    if file not in SCHEMAS:
        raise KeyError(f"no schema {file!r}; have {sorted(SCHEMAS)}")
    module, name = SCHEMAS[file].split(":")
    model = getattr(importlib.import_module(module), name)
    out = model.model_json_schema(by_alias=True)
    out["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return out


def render(file: str) -> str:
    """The text of schema `file` as committed: sorted keys, two-space indent."""
    return json.dumps(schema(file), indent=2, sort_keys=True) + "\n"


def write_schemas(folder: str | Path | None = None) -> list[Path]:
    """Write every registered schema into `folder` (default: the shipped `schemas/`)."""
    folder = Path(folder) if folder else shipped.folder("schemas")
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for file in SCHEMAS:
        (folder / file).write_text(render(file))
        written.append(folder / file)
    return written


if __name__ == "__main__":
    for p in write_schemas(sys.argv[1] if len(sys.argv) > 1 else None):
        print(f"wrote {p}")
