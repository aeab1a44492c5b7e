"""Every number a user types is bounded in one place, and a test enumerates them.

Profile fields: every numeric field of every section of `wp_data.profile.Profile`, found by
walking the pydantic models (a new field is enumerated without a line here), is fed NaN, inf,
1e12 and a string longer than any profile string may be; each must be refused by `load_profile`
as a `ProfileError` that names the field, never accepted and never a traceback. A 10 MB profile
is refused before it is parsed (yaml_files.MAX_YAML_BYTES, for recipes and pipelines too).
"""
from __future__ import annotations

import typing
from pathlib import Path

import pytest
import yaml
from pydantic import BaseModel

from wp_data.profile import MAX_STRING, Profile, ProfileError, load_profile

BAD = {"nan": ".nan", "inf": ".inf", "huge": "1.0e12", "string": None}


def _model(annotation) -> type[BaseModel] | None:
    for a in [annotation, *typing.get_args(annotation)]:
        for b in [a, *typing.get_args(a)]:
            if isinstance(b, type) and issubclass(b, BaseModel):
                return b
    return None


def _numeric(annotation) -> bool:
    flat = [annotation, *typing.get_args(annotation)]
    flat += [c for a in flat for c in typing.get_args(a)]
    return any(a in (int, float) for a in flat) and not any(a is bool for a in flat[:1])


def numeric_fields(model: type[BaseModel] = Profile, path: tuple = ()) -> list[tuple]:
    """(path of keys, annotation) of every numeric field, through every nested section; a list
    of sections is entered at its first item."""
    out = []
    for name, f in model.model_fields.items():
        key = f.alias or name
        sub = _model(f.annotation)
        if sub is not None and sub is not model:
            inner = path + ((key, 0) if typing.get_origin(f.annotation) is list
                            or list in typing.get_args(f.annotation) else (key,))
            out += numeric_fields(sub, inner)
        elif _numeric(f.annotation) and name != "validate_":
            out.append((path + (key,), f.annotation))
    return out


def _minimal(path: tuple) -> dict:
    """The smallest profile that reaches `path` (required keys of the sections on the way)."""
    doc: dict = {"cameras": [{"name": "front", "topic": "/front"}], "state": [{"topic": "/joint_states"}],
                 "gripper": {"topic": "/gripper", "open": 0.04, "closed": 0.0},
                 "action": {"from": "command", "topic": "/cmd"},
                 "depth": {"cameras": [{"name": "depth", "topic": "/depth"}]},
                 "align": {"overrides": {"front": {"policy": "hold"}}}}
    if path[0] == "action" and "also" in path:
        doc["action"]["also"] = [{"topic": "/cmd_vel"}]
    return doc


def _set(doc: dict, path: tuple, value) -> None:
    node = doc
    for k in path[:-1]:
        if isinstance(k, int):
            node = node[k]
            continue
        node = node.setdefault(k, {} if not isinstance(node, list) else None)
    node[path[-1]] = value


FIELDS = numeric_fields()


def test_the_walk_finds_the_fields_it_must():
    paths = {".".join(map(str, p)) for p, _ in FIELDS}
    for expected in ("fps", "gripper.open", "cameras.0.latency_ms", "align.tolerance_ms",
                     "action.gripper_open", "filters.noops.arm_dims", "depth.max"):
        assert expected in paths, sorted(paths)


@pytest.mark.parametrize("bad", list(BAD))
@pytest.mark.parametrize("path", [p for p, _ in FIELDS], ids=lambda p: ".".join(map(str, p)))
def test_every_profile_number_refuses_what_no_rig_has(path, bad, tmp_path):
    doc = _minimal(path)
    _set(doc, path, "x" * (MAX_STRING + 1) if bad == "string" else "@@")
    text = yaml.safe_dump(doc, sort_keys=False)
    if bad != "string":
        text = text.replace("'@@'", BAD[bad])
    f = tmp_path / "p.yaml"
    f.write_text(text)
    with pytest.raises(ProfileError) as e:
        load_profile(f)
    msg = str(e.value)
    assert len(msg) < 2000, msg[:300]
    assert "Traceback" not in msg
    assert str(path[-1]) in msg, msg


def test_a_good_profile_still_loads(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text(yaml.safe_dump(_minimal(("fps",)) | {"fps": 30}))
    assert load_profile(f).fps == 30


def test_two_cameras_of_one_name_are_refused(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text(yaml.safe_dump({"cameras": [{"name": "front", "topic": "/a"}, {"name": "front", "topic": "/b"}]}))
    with pytest.raises(ProfileError, match="front"):
        load_profile(f)


def test_a_10mb_profile_is_refused_before_it_is_parsed(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("task:\n  text: " + "x" * 10_000_000 + "\n")
    with pytest.raises(ProfileError, match="over the 1 MB"):
        load_profile(f)


def test_a_string_longer_than_any_profile_string_is_refused(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text(yaml.safe_dump({"task": {"text": "x" * (MAX_STRING + 1)}}))
    with pytest.raises(ProfileError, match="task.text"):
        load_profile(f)
