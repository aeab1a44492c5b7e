"""Scripted LIBERO experts: the goal read from each task's BDDL, and one real episode per
suite solved from the suite's own init state, judged by the env's own predicate."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from wp_data.cli import main
from wp_data.sim.envs.libero_experts import Goal, expert_tasks, parse_goal

pytestmark = pytest.mark.slow   # minutes on 2 cores: `./wp test --fast` leaves it out


SUITES = ("libero_object", "libero_spatial")


@pytest.mark.libero
@pytest.mark.parametrize("suite", SUITES)
def test_every_task_goal_names_an_object_and_target_of_its_instruction(suite):
    from wp_data.sim.envs.libero_env import get_suite
    s = get_suite(suite)
    for i in range(s.get_num_tasks()):
        goal = parse_goal(Path(s.get_task_bddl_file_path(i)).read_text())
        words = s.get_task(i).language
        assert goal.relation == ("In" if suite == "libero_object" else "On")
        assert goal.obj.rsplit("_", 1)[0].replace("_", " ").split()[-1] in words   # "akita_black_bowl_1" -> bowl
        assert goal.target.rsplit("_", 1)[0] in words                              # basket / plate


def test_goal_parser_refuses_a_goal_that_is_not_one_pick_and_place():
    text = "(define (problem p) (:goal (And (Open wooden_cabinet_1_top_region) (On a_1 b_1))))"
    with pytest.raises(ValueError):
        parse_goal("(define (problem p) (:goal (And (Open wooden_cabinet_1_top_region))))")
    assert parse_goal(text.replace("(Open wooden_cabinet_1_top_region) ", "")) == Goal("On", "a_1", "b_1")


@pytest.mark.libero
def test_record_refuses_libero_tasks_the_expert_does_not_cover(tmp_path, capsys):
    assert expert_tasks("libero_goal") == [1, 2, 4, 6, 8, 9]
    with pytest.raises(ValueError, match=r"\[0, 7\] have no scripted expert"):
        expert_tasks("libero_goal", [0, 1, 7])
    code = main(["sim", "record", "--suite", "libero_goal", "--tasks", "0", "--episodes", "1",
                 "--out", str(tmp_path / "out")])
    assert code != 0 and "no scripted expert" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.libero
@pytest.mark.parametrize("suite,task_id", [("libero_object", 7), ("libero_spatial", 4), ("libero_goal", 2)])
def test_expert_solves_an_episode_from_the_suites_init_state(suite, task_id):
    # milk (a tall carton), the bowl in the cabinet drawer, the wine bottle onto the cabinet
    # (a region target): the cases a naive expert fails
    from wp_data.sim.envs.libero_env import LiberoTask, max_steps
    from wp_data.sim.recording.libero_record import rollout
    task = LiberoTask(suite, task_id, cameras=())
    try:
        run = rollout(task, init_index=0)
    finally:
        task.close()
    assert run.success, f"{suite} task {task_id} failed from init state 0"
    assert len(run.actions) <= max_steps(suite)
    assert run.actions.shape[1] == 7 and abs(run.actions).max() <= 1.0
    assert set(run.actions[:, 6]) == {-1.0, 1.0}          # opened, closed, opened


@pytest.mark.libero
def test_eval_with_the_expert_policy_solves_a_libero_task(tmp_path):
    # `--policy expert` on a suite binds wp_data.sim.envs.libero_experts.LiberoExpert per episode
    out = tmp_path / "eval"
    assert main(["eval", "--policy", "expert", "--suite", "libero_object", "--tasks", "5", "--episodes", "1",
                 "--image-size", "64", "--out", str(out)]) == 0
    total = json.loads((out / "results.json").read_text())["total"]
    assert (total["successes"], total["trials"]) == (1, 1)
