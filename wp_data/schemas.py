"""JSON Schemas for every file a user writes or a tool reads, generated from the models.

`python -m wp_data.schemas` rewrites `schemas/`; a test fails when a file there is stale.
"""
from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

# schema file -> "module:Model"; modules that are not built yet are skipped.
SCHEMAS = {
    "profile.schema.json": "wp_data.profile:Profile",
    "pipeline.schema.json": "wp_data.pipeline:PipelineFile",
    "recipe.schema.json": "wp_data.train.recipe:Recipe",
    "shards_manifest.schema.json": "wp_data.shards:ShardManifest",
}

SCHEMA_DIR = Path(__file__).resolve().parents[1] / "schemas"


def render(target: str) -> str:
    module, name = target.split(":")
    model = getattr(importlib.import_module(module), name)
    schema = model.model_json_schema(by_alias=True)
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return json.dumps(schema, indent=2, sort_keys=True) + "\n"


def main() -> int:
    SCHEMA_DIR.mkdir(exist_ok=True)
    for file, target in SCHEMAS.items():
        (SCHEMA_DIR / file).write_text(render(target))
        print(f"wrote schemas/{file}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
