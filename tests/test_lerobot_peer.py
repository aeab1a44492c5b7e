"""The LIBERO demo's LeRobot peer (wp_data.examples.lerobot_peer): the seconds per step it reads
from lerobot-train's own log line, our run's budget, and bad inputs refused before anything runs.
The whole stage (probe, budgeted run, evaluation, the summary's fifth column) runs in
tests/test_libero_demo.py."""
from __future__ import annotations

import json

import pytest

from wp_data.core.errors import UserError
from wp_data.examples.lerobot_peer import mean_seconds_per_step, our_training, train_lerobot_peer, window_seconds


def lerobot_log_line(step: int, update_s: float, data_s: float) -> str:
    """The line lerobot-train logs every log_freq steps, made by LeRobot's own MetricsTracker
    with the meters lerobot_train.py declares."""
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker
    meters = {"loss": AverageMeter("loss", ":.3f"), "grad_norm": AverageMeter("grdn", ":.3f"),
              "lr": AverageMeter("lr", ":0.1e"), "update_s": AverageMeter("updt_s", ":.3f"),
              "dataloading_s": AverageMeter("data_s", ":.3f"), "samples_per_s": AverageMeter("smp/s", ":.0f")}
    tracker = MetricsTracker(8, 640, 5, meters, initial_step=step - 1)
    tracker.step()
    tracker.loss, tracker.grad_norm, tracker.lr = 1.5, 3.0, 1e-5
    tracker.update_s, tracker.dataloading_s = update_s, data_s
    tracker.samples_per_s = 8 / (update_s + data_s)
    return f"INFO 2026-12-23 19:00:00 ot_train.py:640 {tracker}"


def test_seconds_per_step_come_from_lerobots_own_log_line_warm_up_left_out():
    log = "\n".join(["Start offline training", lerobot_log_line(1, 2.5, 0.5), "Training: 50%",
                     lerobot_log_line(2, 0.25, 0.05), lerobot_log_line(1500, 0.35, 0.05)])
    windows = window_seconds(log)
    assert windows == pytest.approx([3.0, 0.3, 0.4])
    assert mean_seconds_per_step(windows, skip_first=True) == pytest.approx(0.35)
    assert mean_seconds_per_step(windows[:1], skip_first=True) == pytest.approx(3.0)   # nothing else to take
    assert window_seconds("no metrics here") == []


def test_our_budget_is_the_training_stages_seconds_and_the_runs_steps(tmp_path):
    run = tmp_path / "runs" / "both"
    run.mkdir(parents=True)
    (run / "metrics.jsonl").write_text("".join(json.dumps({"step": s, "loss": 1.0}) + "\n" for s in (25, 50, 40)))
    (tmp_path / "train_both.json").write_text(json.dumps({"stage": "train_both", "seconds": 12.5}))
    assert our_training(run, tmp_path / "train_both.json") == {"run": str(run), "steps": 50, "seconds": 12.5,
                                                               "steps_per_s": 4.0}
    with pytest.raises(UserError, match="cannot read our run's training time.*run the training stage first"):
        our_training(run, tmp_path / "train_none.json")


def test_bad_inputs_are_refused_before_lerobot_train_runs(tmp_path):
    (tmp_path / "dataset" / "meta").mkdir(parents=True)
    (tmp_path / "dataset" / "meta" / "info.json").write_text("{}")
    common = dict(ours_run=tmp_path / "run", ours_record=tmp_path / "rec.json")
    with pytest.raises(UserError, match="is not a LeRobot dataset"):
        train_lerobot_peer(tmp_path / "nothing", tmp_path / "out", **common)
    with pytest.raises(UserError, match=r"must be KEY=VALUE.*\['chunk_size'\]"):
        train_lerobot_peer(tmp_path / "dataset", tmp_path / "out", policy=["chunk_size"], **common)
    with pytest.raises(UserError, match="probe_steps must be at least 2"):
        train_lerobot_peer(tmp_path / "dataset", tmp_path / "out", probe_steps=1, **common)
    with pytest.raises(UserError, match="cannot read our run's training time"):
        train_lerobot_peer(tmp_path / "dataset", tmp_path / "out", **common)
    assert not (tmp_path / "out").exists()
