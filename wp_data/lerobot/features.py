"""What a dataset's features say about its embodiment: vector sizes and per-dim names.

The sizes of state and action and which dims are a gripper come from `meta/info.json`,
never from a robot's constants (a 7-D arm, a 14-D bimanual rig and a mobile base all read
the same way)."""
from __future__ import annotations

import numpy as np

from wp_data.core.errors import UserError


def vector_dim(features: dict, key: str) -> int:
    """Floats per frame of the vector feature `key`."""
    if key not in features:
        raise UserError(f"dataset has no feature {key!r} (has {', '.join(sorted(features))})")
    return int(np.prod(features[key]["shape"]))


def vector_names(features: dict, key: str) -> list[str] | None:
    """Per-dim names of `key`: a list (v3.0), or the one list under a dict such as
    {"motors": [...]} (v2.1); None when the dataset names none."""
    names = features.get(key, {}).get("names")
    if isinstance(names, dict):
        lists = [v for v in names.values() if isinstance(v, list)]
        names = [str(n) for v in lists for n in v] if lists else None
    if not isinstance(names, list) or len(names) != vector_dim(features, key):
        return None
    return [str(n) for n in names]


def gripper_dims(features: dict, key: str) -> list[int]:
    """Dims of `key` whose name says gripper (empty when none does, or no names)."""
    return [i for i, n in enumerate(vector_names(features, key) or []) if "gripper" in n.lower()]
