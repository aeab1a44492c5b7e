"""Image resizing for recordings as they become a dataset (sources and align): OpenCV, area
averaging for large shrinks, bilinear otherwise, nearest for depth. (Training shards resize
with PIL bilinear: `shards.build.resize_square_bilinear`, which the runtime shares.)"""
from __future__ import annotations

import cv2
import numpy as np


def resize_area_linear(img: np.ndarray, size: tuple[int, int], nearest: bool = False) -> np.ndarray:
    """Resize to (height, width): area averaging for large shrinks, bilinear otherwise (as
    good below 2x and several times faster); `nearest` for depth."""
    h, w = size
    if nearest:
        return cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST)
    big_shrink = img.shape[0] >= 2 * h or img.shape[1] >= 2 * w
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if big_shrink else cv2.INTER_LINEAR)
