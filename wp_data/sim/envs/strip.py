"""A strip of agentview images per perturbation axis (rows) and level (columns 0-5)."""
from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

from wp_data.core.outputs import staged_file
from wp_data.sim.envs.perturb import AXES, LEVELS, Perturbation


def perturbation_images(task: str, size: int = 64, seed: int = 0, axes: list[str] | None = None,
                        levels=LEVELS) -> dict[tuple[str, int], dict]:
    """{(axis, level): observation} after a reset with that perturbation, same seed for all."""
    from wp_data.sim.envs.tasks import ROBOT, SimTask
    envs: dict[int, SimTask] = {}
    out = {}
    for axis in axes or AXES:
        for level in levels:
            p = Perturbation(axis, level, seed)
            if p.distractors not in envs:
                envs[p.distractors] = SimTask(task, size, cameras=(ROBOT.sim.scene_camera,), distractors=p.distractors)
            out[axis, level] = envs[p.distractors].reset(seed, p)
    for env in envs.values():
        env.close()
    return out


def _text_tile(text: str, size: int) -> np.ndarray:
    from PIL import Image, ImageDraw
    tile = Image.new("RGB", (size, size), (250, 250, 245))
    draw = ImageDraw.Draw(tile)
    draw.multiline_text((3, 3), "\n".join(textwrap.wrap(text, max(8, size // 6))), fill=(20, 20, 20))
    return np.asarray(tile)


def perturbation_strip(task: str, out: Path, size: int = 96, seed: int = 0,
                       images: dict[tuple[str, int], dict] | None = None) -> Path:
    """Write the grid PNG (rows: axes, columns: levels 0-5) atomically; returns its path.

    `images` (from `perturbation_images`) saves rendering them again."""
    from PIL import Image, ImageDraw
    images = images or perturbation_images(task, size, seed)
    from wp_data.sim.envs.tasks import ROBOT
    scene = ROBOT.sim.scene_camera
    size = next(iter(images.values()))[scene].shape[0]
    label_w, head_h, gap = 84, 18, 2
    width = label_w + len(LEVELS) * (size + gap)
    height = head_h + len(AXES) * (size + gap)
    canvas = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for j, level in enumerate(LEVELS):
        draw.text((label_w + j * (size + gap) + 4, 3), f"level {level}", fill=(0, 0, 0))
    for i, axis in enumerate(AXES):
        y = head_h + i * (size + gap)
        draw.text((4, y + size // 2 - 6), axis, fill=(0, 0, 0))
        for j, level in enumerate(LEVELS):
            obs = images[axis, level]
            tile = _text_tile(obs["instruction"], size) if axis == "language" else obs[scene]
            canvas.paste(Image.fromarray(tile), (label_w + j * (size + gap), y))
    with staged_file(out) as tmp:
        canvas.save(tmp)
    return Path(out)
