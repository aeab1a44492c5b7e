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
