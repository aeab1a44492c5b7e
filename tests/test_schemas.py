"""The shipped files: schemas/ is generated from the models by the one registry and is
current; every shipped profile and pipeline file loads, and every pipeline stage names a
library function with arguments it takes."""
import json
from pathlib import Path

import pytest

from wp_data.core import shipped
from wp_data.pipeline.schemas import SCHEMAS, render, write_schemas

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("file", sorted(SCHEMAS))
def test_committed_schema_is_current(file):
    assert (REPO / "schemas" / file).read_text() == render(file), \
        f"schemas/{file} is stale: run `.venv/bin/python -m wp_data.pipeline.schemas`"


def test_registry_covers_every_committed_schema_and_writes_them(tmp_path):
    assert {p.name for p in (REPO / "schemas").glob("*.json")} == set(SCHEMAS)
    written = write_schemas(tmp_path)
    assert sorted(p.name for p in written) == sorted(SCHEMAS)
    report = json.loads((tmp_path / "report.schema.json").read_text())
    assert report["title"] == "Report" and "findings" in report["properties"]


def test_no_other_module_generates_schemas():
    # one registry: nothing in the library but wp_data/pipeline/schemas.py renders a model's schema
    hits = [p for p in (REPO / "wp_data").rglob("*.py")
            if "model_json_schema" in p.read_text() and p.name != "schemas.py"]
    assert hits == []


def test_package_data_reaches_the_top_level_folders():
    for name in shipped.FOLDERS:
        assert shipped.folder(name).resolve() == (REPO / name).resolve()
    assert shipped.find("demo", "pipelines").resolve() == (REPO / "pipelines" / "demo.yaml").resolve()
    assert shipped.find("pipelines/libero.yaml", "pipelines").name == "libero.yaml"
    assert shipped.find("elsewhere/demo.yaml", "pipelines") == Path("elsewhere/demo.yaml")


def _pipeline_files():
    return sorted(p for p in (REPO / "pipelines").glob("*.yaml") if "stages:" in p.read_text())


def test_shipped_profiles_validate():
    from wp_data.core.profile import load_profile
    profiles = [p for p in sorted((REPO / "pipelines").glob("*.yaml")) if p not in _pipeline_files()]
    assert profiles
    for path in profiles:
        load_profile(path)


@pytest.mark.parametrize("path", _pipeline_files(), ids=lambda p: p.name)
def test_shipped_pipeline_stages_name_library_functions_and_their_arguments(path):
    from wp_data.pipeline.run import bind_stage, expand, load_pipeline, variables
    spec = load_pipeline(path)
    for preset in [None, *spec.presets]:
        env = variables(spec, path, None, preset, None)
        for stage in spec.stages:
            assert stage.call.startswith("wp_data."), f"{path.name}: {stage.name}"
            bind_stage(stage, expand(stage.args, env))   # raises on an argument the function does not take



def test_committed_profile_reference_is_current(tmp_path):
    from wp_data.pipeline.schemas import profile_reference, write_profile_reference
    assert (REPO / "docs" / "profile.md").read_text() == profile_reference(), \
        "docs/profile.md is stale: run `.venv/bin/python -m wp_data.pipeline.schemas`"
    text = write_profile_reference(tmp_path / "profile.md").read_text()
    for field in ("`gripper`", "`open`", "`closed`", "`overrides`", "`tolerance_ms`", "## GripperSpec"):
        assert field in text
    assert "```yaml" in text      # a whole profile as the example
