"""docs/extending.md's examples, run as written: a new check reports, a new source ingests.

Each `# extending: NAME` block of the page is executed as the module the page says to save
it as; the check then runs in `validate` (and a profile tunes it by ID), the source reads
`.npz` episodes through `ingest` into a dataset that opens, and the WAM backend answers with
the shapes its spec declares. The registries are restored after each test.
"""
from __future__ import annotations

import re
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from support.factories import write_lerobot_v30

REPO = Path(__file__).resolve().parents[1]


def example(name: str) -> str:
    """The code of the `# extending: NAME` block of docs/extending.md."""
    text = (REPO / "docs" / "extending.md").read_text()
    blocks = re.findall(rf"```python\n(# extending: {name}\n.*?)```", text, re.S)
    assert len(blocks) == 1, f"docs/extending.md: expected one '# extending: {name}' block"
    return blocks[0]


def load_example(name: str, module: str) -> types.ModuleType:
    mod = types.ModuleType(module)
    mod.__file__ = f"<docs/extending.md: {name}>"
    sys.modules[module] = mod
    exec(compile(example(name), mod.__file__, "exec"), mod.__dict__)
    return mod


@pytest.fixture
def registries():
    """The check and source registries as they were, whatever the example adds (restored in
    place: other modules hold these very objects)."""
    from wp_data import sources
    from wp_data.validate import findings
    saved = [(r, r.copy()) for r in (findings.CHECKS, findings.FUNCTIONS, sources.SOURCE_MODULES)]
    yield
    for registry, before in saved:
        registry.clear()
        registry.update(before) if isinstance(registry, dict) else registry.extend(before)
    for module in ("wp_data.validate.state_range", "wp_data.sources.npz_episodes"):
        sys.modules.pop(module, None)


def test_the_added_check_reports_in_validate_and_a_profile_tunes_it(tmp_path, registries):
    from wp_data.core.profile import Profile
    from wp_data.validate import validate
    load_example("check", "wp_data.validate.state_range")
    root = tmp_path / "ds"
    write_lerobot_v30(root, n_episodes=2, T=20)

    report = validate(root, progress=False).report
    assert "STATE_OUT_OF_RANGE" in {c.id for c in report.checks}
    assert not [f for f in report.findings if f.check == "STATE_OUT_OF_RANGE"]   # the default bound holds

    strict = Profile.model_validate({"validate": {"STATE_OUT_OF_RANGE": {"bound": 1e-6, "severity": "error"}}})
    found = [f for f in validate(root, strict, progress=False).report.findings if f.check == "STATE_OUT_OF_RANGE"]
    assert found and all(f.severity == "error" and f.episode is not None and f.frame_start is not None
                         and f.threshold == 1e-6 for f in found)

    off = Profile.model_validate({"validate": {"STATE_OUT_OF_RANGE": {"enabled": False, "bound": 1e-6}}})
    assert not [f for f in validate(root, off, progress=False).report.findings if f.check == "STATE_OUT_OF_RANGE"]


def write_npz_episode(path: Path, T: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    np.savez(path, fps=10.0, task="push the block",
             front=rng.integers(0, 255, (T, 32, 32, 3), dtype=np.uint8),
             state=np.cumsum(rng.normal(0, 0.01, (T, 6)), axis=0), action=rng.normal(0, 0.1, (T, 7)))


def test_the_added_source_ingests_npz_episodes_into_a_dataset(tmp_path, registries):
    from wp_data import sources
    from wp_data.ingest.run import ingest
    from wp_data.lerobot.reader import DatasetReader
    load_example("source", "wp_data.sources.npz_episodes")
    sources.SOURCE_MODULES["npz"] = "wp_data.sources.npz_episodes"    # the one line the page says to add
    (tmp_path / "episodes").mkdir()
    for i in range(2):
        write_npz_episode(tmp_path / "episodes" / f"ep{i}.npz", T=12, seed=i)
    np.savez(tmp_path / "episodes" / "broken.npz", fps=10.0, task="x")  # no arrays: quarantined, named

    report = ingest([str(tmp_path / "episodes" / "*.npz")], tmp_path / "data", progress=False,
                    use_videos=False)
    assert "broken.npz" in str(report)
    reader = DatasetReader(tmp_path / "data")
    assert len(reader.episodes) == 2
    assert reader.info["features"]["observation.state"]["shape"] == [6]
    assert reader.info["features"]["action"]["shape"] == [7]


def test_the_wam_backend_answers_with_the_shapes_its_spec_declares():
    from wp_data.wam.interface import WamBatch, check_wam_output
    still = load_example("wam", "wp_data_example_wam")
    try:
        with still.StillWam() as wam:
            batch = WamBatch({"wrist": np.zeros((3, 32, 32, 3), np.uint8), "primary": np.zeros((3, 32, 32, 3), np.uint8)},
                             ["pick up the cube"] * 3)
            out = check_wam_output(wam.spec, wam.predict(batch), 3, "StillWam")
            assert out.latents.shape == (3, *wam.spec.latent_shape)
            assert out.trajectory.shape == (3, wam.spec.horizon, wam.spec.action_dim)
    finally:
        sys.modules.pop("wp_data_example_wam", None)


def test_the_added_robot_is_a_valid_embodiment(tmp_path):
    """The page's robot file validates as an embodiment, and the loader names it by its file."""
    import yaml
    from wp_data.core.yaml_files import read_mapping, validated
    from wp_data.embodiments import Embodiment
    path = tmp_path / "my_arm.yaml"
    path.write_text(load_example("robot", "example_robot").ROBOT_YAML)
    e = validated(Embodiment, {**read_mapping(path, "embodiment"), "name": path.stem}, path, "embodiment")
    assert (e.robot_type, e.gripper.open, e.sim, e.source) == ("my_arm", 100, None, "wp_data/embodiments/my_arm.yaml")
    bad = yaml.safe_load(path.read_text()) | {"conventions": {"action": "sideways", "gripper_action": "absolute"}}
    path.write_text(yaml.safe_dump(bad))
    with pytest.raises(Exception, match="action"):
        validated(Embodiment, read_mapping(path, "embodiment"), path, "embodiment")
