"""Schemas in schemas/ are generated from the config models and must be current."""
import pytest

from wp_data.schemas import SCHEMA_DIR, SCHEMAS, render


@pytest.mark.parametrize("file", sorted(SCHEMAS))
def test_schema_is_current(file):
    assert (SCHEMA_DIR / file).read_text() == render(SCHEMAS[file]), \
        f"schemas/{file} is stale: run `uv run python -m wp_data.schemas`"


def test_shipped_profiles_validate():
    from pathlib import Path
    from wp_data.profile import load_profile
    for path in sorted((Path(__file__).resolve().parents[1] / "pipelines").glob("*.yaml")):
        text = path.read_text()
        if "stages:" in text:   # pipeline files have their own schema
            continue
        load_profile(path)


def test_shipped_pipeline_files_load_and_name_known_commands():
    from pathlib import Path
    import shlex
    from wp_data.cli import build_parser
    from wp_data.pipeline import load_pipeline
    commands = set(build_parser()._subparsers._group_actions[0].choices)
    for path in sorted((Path(__file__).resolve().parents[1] / "pipelines").glob("*.yaml")):
        if "stages:" not in path.read_text():
            continue
        spec = load_pipeline(path)
        for stage in spec.stages:
            if stage.run:
                assert shlex.split(stage.run)[0] in commands, f"{path.name}: {stage.name}: {stage.run}"
