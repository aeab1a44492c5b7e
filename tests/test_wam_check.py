"""The WAM's held-out error per axis and per LIBERO-Plus category (wp_data.sim.evaluation.wam_check);
its full runs are in tests/test_libero_demo.py."""
from __future__ import annotations

import types

import numpy as np
import pytest

from wp_data.core.errors import UserError
from wp_data.sim.evaluation import wam_check


def test_a_non_finite_wam_error_stops_the_check_naming_the_task(monkeypatch):
    """Non-finite values never pass a stage: a WAM whose error is NaN stops the score."""
    monkeypatch.setattr(wam_check, "_frames", lambda task, run, rows: {})
    monkeypatch.setattr(wam_check, "_errors", lambda *a: (float("nan"), 1.0, 4))
    task = types.SimpleNamespace(suite_name="libero_object", task_id=3, name="pick_up_the_ketchup", instruction="x")
    run = types.SimpleNamespace(actions=np.zeros((20, 7)), init_index=40)
    model = types.SimpleNamespace(spec=types.SimpleNamespace(horizon=8))
    with pytest.raises(UserError, match=r"WAM error on libero_object task 3 \(pick_up_the_ketchup\), init state 40: "
                                        r"1 non-finite"):
        wam_check._score(model, task, run, 8)
