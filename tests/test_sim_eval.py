"""The closed-loop evaluator: the harness solves Lift with the expert, zero fails, a real
websocket policy server drives the loop, and the outputs a person reads are written."""
from __future__ import annotations

import json
import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from support.servers import serve_policy_in_thread
from wp_data.cli import main
from wp_data.sim.evaluation.plan import plan_trials
from wp_data.sim.evaluation.stats import summarize, wilson
from wp_data.sim.envs.tasks import TASKS


def _results(out) -> dict:
    return json.loads((out / "results.json").read_text())


@pytest.mark.mujoco
def test_expert_solves_lift_nominal(tmp_path):
    out = tmp_path / "expert"
    assert main(["eval", "--policy", "expert", "--tasks", "lift", "--axes", "none",
                 "--episodes", "5", "--out", str(out)]) == 0
    res = _results(out)
    cell = res["cells"][0]
    assert (cell["task"], cell["axis"], cell["level"], cell["trials"]) == ("lift", "none", 0, 5)
    assert cell["rate"] >= 0.9
    assert res["total"]["trials"] == 5 and res["env_steps"] > 0
    assert "| lift | none | 0 | " in (out / "results.md").read_text()


@pytest.mark.libero
def test_zero_policy_fails_with_two_workers_and_a_video(tmp_path):
    out = tmp_path / "zero"
    assert main(["eval", "--policy", "zero", "--tasks", "lift", "--axes", "none,light", "--levels", "5",
                 "--episodes", "1", "--horizon", "12", "--workers", "2", "--video", "1",
                 "--out", str(out)]) == 0
    res = _results(out)
    assert res["total"] == {"successes": 0, "trials": 2, "rate": 0.0, "ci95": [0.0, pytest.approx(0.6576, abs=1e-3)]}
    assert {(c["axis"], c["level"]) for c in res["cells"]} == {("none", 0), ("light", 5)}
    assert res["workers"] == 2
    (video,) = res["videos"]
    assert (out / video).stat().st_size > 1000 and video.endswith("_fail.mp4")
    import av
    with av.open(str(out / video)) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == 13 and frames[0].shape == (64, 128, 3)   # reset + 12 steps, agentview|wrist
    assert (out / "results.png").stat().st_size > 1000


@pytest.mark.mujoco
def test_websocket_policy_server_drives_the_loop(tmp_path):
    out = tmp_path / "ws"
    assert main(["eval", "--policy", serve_policy_in_thread("zero"), "--tasks", "lift", "--axes", "language",
                 "--levels", "3", "--episodes", "1", "--horizon", "10", "--replan", "4", "--out", str(out)]) == 0
    (trial,) = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    assert trial["steps"] == 10 and trial["queries"] == 3      # 4 + 4 + 2 steps of 8-step chunks
    assert trial["instruction"] != TASKS["lift"].instruction     # the paraphrase reached the policy
    assert _results(out)["total"]["successes"] == 0


def test_wilson_interval_and_weighted_total():
    assert wilson(0, 0) == (0.0, 0.0)
    lo, hi = wilson(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-3) and hi == pytest.approx(0.7634, abs=1e-3)
    assert wilson(10, 10)[1] == 1.0
    recs = [{"task": "lift", "axis": "none", "level": 0, "success": True}] * 3 + \
           [{"task": "lift", "axis": "camera", "level": 5, "success": False}] * 1
    s = summarize(recs)
    assert s["total"]["successes"] == 3 and s["total"]["trials"] == 4 and s["total"]["rate"] == 0.75
    assert s["by_axis"]["camera"]["rate"] == 0.0


def test_plan_pairs_seeds_across_axes_and_spreads_videos():
    trials = plan_trials(["lift", "stack"], ["none", "camera"], [1, 5], 2, videos=3)
    assert len(trials) == 2 * (1 + 2) * 2
    lift = {(t.axis, t.level): [x.seed for x in trials if (x.task, x.axis, x.level) == ("lift", t.axis, t.level)]
            for t in trials if t.task == "lift"}
    assert len({tuple(v) for v in lift.values()}) == 1          # same initial states in every cell
    assert sum(t.video for t in trials) == 3


def test_bad_arguments_are_one_line_errors(capsys, tmp_path):
    x = str(tmp_path / "x")
    assert main(["eval", "--policy", "nonsense", "--out", x]) == 2
    assert "--policy 'nonsense'" in capsys.readouterr().err
    assert main(["eval", "--policy", "zero", "--axes", "weather", "--out", x]) == 2
    assert main(["eval", "--policy", "zero", "--levels", "2-9", "--out", x]) == 2
    assert main(["eval", "--policy", "zero", "--tasks", "juggle", "--out", x]) == 2


def test_frames_render_at_the_size_a_run_folders_policy_consumes(tmp_path):
    from wp_data.policies.adapters import render_size
    (tmp_path / "policy_config.json").write_text(json.dumps({"image_size": 48}))
    assert render_size(str(tmp_path), 128) == 48
    assert render_size("ws://127.0.0.1:1", 128) == 128 and render_size("expert", 64) == 64


@pytest.mark.libero
def test_progress_moves_as_trials_end(monkeypatch):
    """With workers, records come back in trial order and this process's own trials (taken
    from the back) all at the end; the bar still counts each trial as it ends, not only when
    its record's turn comes (a 120-trial LIBERO-Plus run showed 0/120 for minutes)."""
    import tqdm
    from wp_data.sim.evaluation.evaluate import run_trials
    from wp_data.sim.evaluation.plan import EvalConfig
    from wp_data.core.executor import Executor
    calls = []

    class Bar:
        def __init__(self, *a, **k):
            pass

        def update(self, n=1):
            calls.append("update")

        def set_postfix(self, **k):
            calls.append("postfix")

        def close(self):
            pass

    monkeypatch.setattr(tqdm, "tqdm", Bar)
    trials = plan_trials(["lift"], ["none"], [0], 3)
    records, _ = run_trials(EvalConfig(policy="zero", horizon=3), trials, Executor(workers=2))
    assert [r["episode"] for r in records] == [0, 1, 2]
    assert calls.count("update") == 3
    # the parent's trial (the last) ends before any record is handed on in order
    assert calls[0] == "update", calls


@pytest.mark.mujoco
def test_cameras_are_drawn_at_once_only_where_a_core_is_spare():
    """With a process per core (the evaluator's workers) the camera threads gain nothing: the
    Runner opens them only when its process has two cores or more to itself."""
    import threading
    from wp_data.sim.evaluation.plan import EvalConfig
    from wp_data.sim.evaluation.runner import Runner

    def camera_threads() -> int:
        return sum(t.name.startswith("camera") for t in threading.enumerate())
    (trial,) = plan_trials(["lift"], ["none"], [0], 1)
    for cores, opened in ((1, 0), (2, 1)):
        runner = Runner(EvalConfig(policy="random", render_all=True, horizon=4), cores=cores)
        try:
            assert runner.run(trial)["steps"] == 4
            assert camera_threads() == opened, cores
        finally:
            runner.close()
        assert camera_threads() == 0
