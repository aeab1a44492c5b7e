"""Success rates with 95% Wilson intervals: per (task, axis, level) cell, per axis, per task, in total."""
from __future__ import annotations

import math


def wilson(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval for a success rate."""
    if trials == 0:
        return 0.0, 0.0
    p, n = successes / trials, trials
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def rate_cell(successes: int, trials: int) -> dict:
    """One cell of a results table: successes, trials, rate and its 95% Wilson interval."""
    lo, hi = wilson(successes, trials)
    return {"successes": successes, "trials": trials, "rate": successes / trials if trials else 0.0,
            "ci95": [round(lo, 4), round(hi, 4)]}


def summarize(records: list[dict]) -> dict:
    """Per (task, axis, level) cells, per axis and per task totals, and the trial-weighted total."""
    def group(key) -> dict:
        out: dict = {}
        for r in records:
            k = key(r)
            s, n = out.get(k, (0, 0))
            out[k] = (s + r["success"], n + 1)
        return out

    cells = [{"task": t, "axis": a, "level": lv, **rate_cell(s, n)}
             for (t, a, lv), (s, n) in group(lambda r: (r["task"], r["axis"], r["level"])).items()]
    return {
        "cells": cells,
        "by_axis": {a: rate_cell(s, n) for a, (s, n) in group(lambda r: r["axis"]).items()},
        "by_task": {t: rate_cell(s, n) for t, (s, n) in group(lambda r: r["task"]).items()},
        "total": rate_cell(sum(r["success"] for r in records), len(records)),
    }
