"""Reading the YAML files users write (profiles, pipeline files, recipes): safe_load only,
and every problem as one UserError that names the file and the field."""
from __future__ import annotations

from pathlib import Path

import yaml
from pydantic import BaseModel, ValidationError

from wp_data.core.errors import UserError


MAX_YAML_BYTES = 1 << 20   # a profile, recipe or pipeline file is a page or two, never megabytes


def read_mapping(path: Path, what: str, error: type[UserError] = UserError) -> dict:
    """The file's top-level mapping (an empty file is {}); a file over MAX_YAML_BYTES is refused
    before it is parsed."""
    try:
        if (size := Path(path).stat().st_size) > MAX_YAML_BYTES:
            raise error(f"{what} {path}: {size / 1e6:.1f} MB, over the {MAX_YAML_BYTES >> 20} MB a {what} "
                        "may be: not read")
        data = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise error(f"{what} {path}: cannot read: {e}") from None
    if not isinstance(data, dict):
        raise error(f"{what} {path}: expected a mapping at the top, got {type(data).__name__}")
    return data


def validated(model: type[BaseModel], data: dict, path: Path, what: str, error: type[UserError] = UserError):
    """`model` built from `data`, or one error listing every invalid field."""
    try:
        return model.model_validate(data)
    except ValidationError as e:
        lines = [f"  {'.'.join(map(str, err['loc']))}: {err['msg']}" for err in e.errors()]
        raise error(f"{what} {path}: invalid:\n" + "\n".join(lines)) from None
