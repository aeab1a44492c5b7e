"""Perturbation axes: level 0 is the nominal scene, level 5 visibly (or measurably) changes
it, the same seed gives the same scene, and the strip a person looks at gets written."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from wp_data.core.errors import UserError
from wp_data.sim.envs.perturb import AXES, Perturbation, parse_levels
from wp_data.sim.envs.strip import perturbation_images, perturbation_strip


@pytest.fixture(scope="module")
def images():
    return perturbation_images("lift", size=48, seed=3)


def _same(a: dict, b: dict) -> bool:
    return (np.array_equal(a["agentview"], b["agentview"]) and np.array_equal(a["state"], b["state"])
            and a["instruction"] == b["instruction"])


@pytest.mark.libero
def test_level_zero_is_nominal_and_level_five_changes_every_axis(images):
    nominal = images["camera", 0]
    for axis in AXES:
        assert _same(images[axis, 0], nominal), f"{axis} level 0 differs from the nominal scene"
        hi = images[axis, 5]
        changed_image = np.abs(hi["agentview"].astype(int) - nominal["agentview"]).mean()
        changed_state = np.abs(hi["state"] - nominal["state"]).max()
        changed_text = hi["instruction"] != nominal["instruction"]
        assert changed_image > 0.5 or changed_state > 1e-3 or changed_text, axis
    # what each axis is meant to touch
    assert images["language", 5]["instruction"] != nominal["instruction"]
    assert np.abs(images["robot", 5]["state"] - nominal["state"]).max() > 0.01       # eef moved
    for axis in ("camera", "light", "background", "noise", "layout"):
        assert np.abs(images[axis, 5]["agentview"].astype(int) - nominal["agentview"]).mean() > 2, axis
    for axis in ("camera", "light", "background", "noise"):
        assert np.array_equal(images[axis, 5]["state"], nominal["state"]), f"{axis} should not move the robot"


@pytest.mark.libero
def test_levels_grow_for_the_camera_axis(images):
    nominal = images["camera", 0]["agentview"].astype(int)
    diffs = [np.abs(images["camera", lv]["agentview"].astype(int) - nominal).mean() for lv in range(6)]
    assert diffs[0] == 0 and diffs[5] > diffs[1] > 0


@pytest.mark.mujoco
def test_same_seed_same_scene():
    from wp_data.sim.envs.tasks import SimTask
    task = SimTask("lift", 32, cameras=("agentview",))
    p = Perturbation("background", 4, seed=11)
    a, b = task.reset(11, p), task.reset(11, p)
    c = task.reset(12, Perturbation("background", 4, seed=12))
    nominal = task.reset(11)
    assert np.array_equal(a["agentview"], b["agentview"]) and not np.array_equal(a["agentview"], c["agentview"])
    assert not np.array_equal(a["agentview"], nominal["agentview"])   # and the reset restored it
    assert np.array_equal(nominal["agentview"], task.reset(11, Perturbation("none", 0, 11))["agentview"])


@pytest.mark.libero
def test_strip_is_written(images, tmp_path):
    folder = Path(os.environ.get("WP_TEST_ARTIFACTS", tmp_path))
    path = perturbation_strip("lift", folder / "perturbation_strip.png", images=images)
    from PIL import Image
    img = Image.open(path)
    assert img.size[0] > 6 * 48 and img.size[1] > len(AXES) * 48


def test_bad_levels_and_axes():
    assert parse_levels("1-5") == [1, 2, 3, 4, 5] and parse_levels("0,3") == [0, 3]
    for bad in ("2-9", "x", ""):
        with pytest.raises(UserError):
            parse_levels(bad)
    with pytest.raises(UserError):
        Perturbation("weather", 1)
