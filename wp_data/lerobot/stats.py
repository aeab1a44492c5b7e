"""meta/stats.json of the numeric features, computed exactly.

lerobot's definition of a feature's std is the population std over every frame (ddof 0;
`np.std` in `_compute_basic_stats`). Its running estimator computes it as
sqrt(E[x^2] - E[x]^2) in float32, which cancels when a dimension's mean is large against
its spread: a roll angle near pi with std 5e-3 comes out 6-12% off, and our own validate
then reports STATS_MISMATCH on a fresh ingest. The stats were wrong, not the check: we
recompute min / max / mean / std of every numeric feature in float64 from the data files
(same definition), keep lerobot's counts, quantiles and image stats, and write the file
with sorted keys, so two identical runs give the same bytes. The quantiles of the columns a
merge renumbers (index, episode_index, task_index) are recomputed from the data too.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from wp_data.core import outputs

EXACT = ("min", "max", "mean", "std")
RENUMBERED = ("index", "episode_index", "task_index")
QUANTILE = re.compile(r"q\d\d")


def feature_columns(root: Path, keys: list[str]) -> dict[str, np.ndarray]:
    """float64 [frames, dims] per numeric feature, over every data file in order."""
    import pyarrow.parquet as pq
    import pyarrow.types as pt
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    table = pq.read_table(files, columns=keys) if files else None
    out = {}
    for k in keys:
        col = table.column(k).combine_chunks()
        flat = col.flatten() if pt.is_list(col.type) or pt.is_fixed_size_list(col.type) else col
        out[k] = np.asarray(flat.to_numpy(zero_copy_only=False), np.float64).reshape(len(col), -1)
    return out


def rewrite_exact_stats(root: str | Path) -> None:
    """Replace lerobot's float32 min/max/mean/std of numeric features in meta/stats.json."""
    root = Path(root)
    path = root / "meta" / "stats.json"
    stats = json.loads(path.read_text())
    features = json.loads((root / "meta" / "info.json").read_text())["features"]
    keys = [k for k, f in features.items() if k in stats and f["dtype"] not in ("image", "video", "string")]
    for k, x in feature_columns(root, keys).items():
        if not len(x):
            continue
        for name, value in zip(EXACT, (x.min(0), x.max(0), x.mean(0), x.std(0))):
            if name in stats[k]:
                stats[k][name] = value.reshape(np.shape(stats[k][name])).tolist()
        # a merge renumbers these, but lerobot's aggregate averages each segment's own quantiles
        # (episode_index q99 ~0 in a merge of one-episode segments): taken from the merged data
        for name in (q for q in stats[k] if k in RENUMBERED and QUANTILE.fullmatch(q)):
            value = np.quantile(x, int(name[1:]) / 100, axis=0)
            stats[k][name] = value.reshape(np.shape(stats[k][name])).tolist()
    outputs.write_json(path, stats, indent=4)
