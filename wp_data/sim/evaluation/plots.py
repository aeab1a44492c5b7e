"""The results plot: success rate against level, one panel per perturbation axis, a line per task."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from wp_data.core.outputs import staged_file


def plot_results(summary: dict, path: Path) -> None:
    """results.png: rate with its 95% interval against level, a panel per axis (level 0 is `none`)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    axes = sorted({c["axis"] for c in summary["cells"]} - {"none"}) or ["none"]
    fig, panels = plt.subplots(1, len(axes), figsize=(2.6 * len(axes), 2.6), squeeze=False, sharey=True)
    for ax, name in zip(panels[0], axes):
        for task in sorted({c["task"] for c in summary["cells"]}):
            cells = sorted((c for c in summary["cells"] if c["task"] == task and c["axis"] in (name, "none")),
                           key=lambda c: c["level"])
            if cells:
                lv = [c["level"] for c in cells]
                rate = np.array([c["rate"] for c in cells])
                err = np.array([[c["rate"] - c["ci95"][0], c["ci95"][1] - c["rate"]] for c in cells]).T
                ax.errorbar(lv, rate, yerr=err, marker="o", capsize=2, label=task)
        ax.set_title(name)
        ax.set_xlabel("level")
        ax.set_ylim(-0.05, 1.05)
    panels[0][0].set_ylabel("success rate")
    panels[0][-1].legend(fontsize=7)
    fig.tight_layout()
    with staged_file(path) as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)
