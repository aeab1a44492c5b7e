"""`wp-data eval --suite ... --first-init I`: a policy evaluated on the LIBERO init states it
trained on (the LIBERO demo records its demos from init state 10), and bad picks refused."""
from __future__ import annotations

import json
import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from wp_data.cli import main
from wp_data.core.errors import UserError
from wp_data.sim.evaluation.evaluate import evaluate
from wp_data.sim.evaluation.plan import plan_trials


def test_first_init_shifts_the_episodes_to_those_init_states():
    trials = plan_trials(["0", "3"], ["none"], [0], 3, suite="libero_object", first_init=10)
    assert [(t.task, t.episode) for t in trials] == [("0", 10), ("0", 11), ("0", 12), ("3", 10), ("3", 11), ("3", 12)]
    # the seeds follow the init state, so init state 10 gets the same seed whatever the first one
    assert trials[0].seed == plan_trials(["0"], ["none"], [0], 11, suite="libero_object")[10].seed


@pytest.mark.libero
def test_init_states_past_the_suite_and_without_a_suite_are_refused(tmp_path):
    with pytest.raises(UserError, match=r"ships 50 init states \(0-49\).*asks for 48-52"):
        evaluate("zero", tmp_path / "a", tasks=["0"], episodes=5, suite="libero_object", first_init=48)
    with pytest.raises(UserError, match="needs --suite"):
        evaluate("zero", tmp_path / "b", tasks=["lift"], episodes=1, first_init=10)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


@pytest.mark.libero
@pytest.mark.timeout(600)
def test_eval_on_init_state_ten_runs_that_scene(tmp_path):
    out = tmp_path / "ev"
    assert main(["eval", "--policy", "zero", "--suite", "libero_object", "--tasks", "0", "--episodes", "1",
                 "--first-init", "10", "--horizon", "1", "--out", str(out)]) == 0
    (trial,) = [json.loads(l) for l in (out / "trials.jsonl").open()]
    assert trial["episode"] == 10 and trial["task"] == "0" and trial["steps"] == 11   # 10 settling steps + 1
