"""A LeRobot peer for the LIBERO demo: `lerobot-train` on the same dataset as our policies,
given the same wall-clock training budget as one of them.

`train_lerobot_peer` runs LeRobot's own trainer (`lerobot-train`, a subprocess of this
environment, offline: no pretrained backbone): a probe of a few steps that measures its
seconds per step as LeRobot itself logs them (`updt_s` + `data_s`, the time its `smp/s`
comes from), then the real run with as many steps as fit the budget, the seconds our run's
training stage took (its pipeline record), at that rate (at most `max_steps`; when that is
the probe's own step count, the probe is the run). It writes OUT/peer.json
(both sides' steps, seconds and steps per second, the commands) and OUT/train, the LeRobot
output folder whose `checkpoints/last/pretrained_model` `wp-data eval --policy lerobot:DIR`
evaluates. The LIBERO demo's `train_lerobot` stage (pipelines/libero_demo.yaml).
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

from wp_data.core.errors import UserError
from wp_data.core.outputs import claim_output, staged_dir, write_json

COMMAND = "lerobot_peer"
CHECKPOINT = Path("train") / "checkpoints" / "last" / "pretrained_model"
# lerobot's MetricsTracker line, once every log_freq steps: "step:20 smpl:640 ep:5 epch:1.00
# loss:1.234 grdn:5.678 lr:1.0e-05 updt_s:0.123 data_s:0.004 smp/s:250" (means over the window)
_LOG = re.compile(r"\bstep:\S+ smpl:.*?updt_s:([\d.]+) data_s:([\d.]+)")


def checkpoint(out: str | Path) -> Path:
    """The pretrained-policy folder a peer run in `out` leaves (for `--policy lerobot:DIR`)."""
    return Path(out) / CHECKPOINT


def window_seconds(log: str) -> list[float]:
    """Seconds per step of each window lerobot-train logged (every `log_freq` steps, so all
    windows are equally long): the window's mean update plus data-loading seconds, what
    LeRobot computes its own throughput (smp/s) from."""
    return [float(m[1]) + float(m[2]) for m in _LOG.finditer(log)]


def mean_seconds_per_step(windows: list[float], skip_first: bool) -> float:
    """The mean over the windows; the first (the first step's warm-up) left out when asked and
    there are others."""
    if skip_first and len(windows) > 1:
        windows = windows[1:]
    return sum(windows) / len(windows)


def our_training(run: str | Path, record: str | Path) -> dict:
    """Our policy's training: its steps (the run's last logged step) and seconds (the pipeline
    stage record that trained it)."""
    metrics, rec = Path(run) / "metrics.jsonl", Path(record)
    try:
        steps = max(json.loads(line)["step"] for line in metrics.read_text().splitlines() if line.strip())
        seconds = float(json.loads(rec.read_text())["seconds"])
    except (OSError, ValueError, KeyError) as e:
        raise UserError(f"lerobot peer: cannot read our run's training time from {metrics} and {rec} ({e}); "
                        "run the training stage first") from None
    return {"run": str(run), "steps": steps, "seconds": seconds, "steps_per_s": round(steps / seconds, 3)}


def lerobot_train_command(dataset: Path, output_dir: Path, policy_type: str, policy: dict[str, str], steps: int,
                          batch_size: int, seed: int, log_freq: int, save: bool) -> list[str]:
    """The `lerobot-train` command line: offline (no pretrained backbone, no hub, no wandb)."""
    exe = Path(sys.executable).parent / "lerobot-train"
    return [str(exe), f"--policy.type={policy_type}", "--policy.device=cpu", "--policy.push_to_hub=false",
            *(["--policy.pretrained_backbone_weights=null"] if policy_type == "act" else []),
            *[f"--policy.{k}={v}" for k, v in policy.items()],
            f"--dataset.repo_id=local/{dataset.name}", f"--dataset.root={dataset}", "--dataset.video_backend=pyav",
            f"--output_dir={output_dir}", "--wandb.enable=false", f"--steps={steps}", f"--batch_size={batch_size}",
            "--num_workers=0", f"--seed={seed}", f"--log_freq={log_freq}", f"--save_checkpoint={str(save).lower()}",
            f"--save_freq={steps}"]


def _run(cmd: list[str], threads: int | None, timeout: float, what: str) -> tuple[str, float]:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    if threads:   # the thread count our recipe trains with, for the same machine share
        env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    start = time.perf_counter()
    try:
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    except FileNotFoundError:
        raise UserError(f"lerobot peer: {cmd[0]} not found; install the lerobot-train extra "
                        "(pip install 'wp-data[lerobot-train]')") from None
    except subprocess.TimeoutExpired:
        raise UserError(f"lerobot peer: {what} ran past {timeout:.0f} s") from None
    wall = time.perf_counter() - start
    if r.returncode != 0:
        raise UserError(f"lerobot peer: {what} failed (exit {r.returncode}):\n{r.stderr[-3000:]}")
    return r.stdout + r.stderr, wall


def train_lerobot_peer(dataset: str | Path, out: str | Path, ours_run: str | Path, ours_record: str | Path,
                       policy_type: str = "act", policy: list[str] = (), batch_size: int = 32,
                       probe_steps: int = 10, max_steps: int = 100_000, seed: int = 0, threads: int | None = None,
                       overwrite: bool = False) -> dict:
    """Train a LeRobot policy with `lerobot-train` on `dataset` for the wall-clock seconds our
    run `ours_run` trained (`ours_record`: its pipeline stage record), into `out`; returns (and
    writes to OUT/peer.json) both sides' steps, seconds and steps per second. `policy`: the
    policy's options as KEY=VALUE (`--policy.KEY=VALUE`, e.g. ACT's chunk_size=8); the step count is what fits the budget at
    the rate a `probe_steps`-step probe measured, at least 1 and at most `max_steps`."""
    dataset = Path(dataset)
    if bad := [o for o in policy if "=" not in o or not o.split("=", 1)[0].strip()]:
        raise UserError(f"lerobot peer: policy options must be KEY=VALUE (lerobot-train's --policy.KEY=VALUE), got {bad}")
    policy = dict(o.split("=", 1) for o in policy)
    if not (dataset / "meta" / "info.json").is_file():
        raise UserError(f"lerobot peer: {dataset} is not a LeRobot dataset (no meta/info.json)")
    if probe_steps < 2 or max_steps < 1 or batch_size < 1:
        raise UserError(f"lerobot peer: probe_steps must be at least 2 (the first step warms up), max_steps and "
                        f"batch_size at least 1; got {probe_steps}, {max_steps}, {batch_size}")
    ours = our_training(ours_run, ours_record)
    budget = ours["seconds"]
    timeout = 10 * budget + 1800   # a stuck trainer stops; startup alone takes a minute on a loaded box
    with claim_output(out, COMMAND, inputs=[dataset, ours_run], overwrite=overwrite) as out, \
            staged_dir(out, COMMAND) as tmp:
        tmp.mkdir()
        # the probe is a run of its own (its checkpoint kept): when the budget fits exactly its
        # steps (a small max_steps), it is the peer, and lerobot-train starts only once
        probe_cmd = lerobot_train_command(dataset, tmp / "train", policy_type, policy, probe_steps, batch_size,
                                          seed, log_freq=1, save=True)
        log, probe_wall = _run(probe_cmd, threads, timeout, "the probe run")
        windows = window_seconds(log)
        if not windows:
            raise UserError(f"lerobot peer: the probe's log has no step timings (updt_s, data_s); its end:\n{log[-2000:]}")
        per_step = max(mean_seconds_per_step(windows, skip_first=True), 1e-3)   # logged to the millisecond
        fit = math.floor(budget / per_step)
        steps = max(1, min(max_steps, fit))
        cmd, wall = probe_cmd, probe_wall
        if steps != probe_steps:
            shutil.rmtree(tmp / "train")
            cmd = lerobot_train_command(dataset, tmp / "train", policy_type, policy, steps, batch_size, seed,
                                        log_freq=max(1, steps // 20), save=True)
            log, wall = _run(cmd, threads, timeout, "the training run")
        windows = window_seconds(log)
        rate = mean_seconds_per_step(windows, skip_first=False) if windows else per_step
        (tmp / "train.log").write_text(log)
        result = {"policy_type": policy_type, "policy": policy, "batch_size": batch_size, "dataset": str(dataset),
                  "budget_s": budget, "ours": ours,
                  "probe": {"steps": probe_steps, "seconds_per_step": round(per_step, 4), "wall_s": round(probe_wall, 1),
                            "is_the_run": cmd is probe_cmd},
                  "steps": steps, "steps_that_fit": fit, "capped_by_max_steps": fit > max_steps,
                  "seconds_per_step": round(rate, 4), "steps_per_s": round(1 / rate, 3),
                  "train_loop_s": round(steps * rate, 1), "wall_s": round(wall, 1),
                  "checkpoint": str(checkpoint(out)),
                  "command": ["lerobot-train", *(a.replace(str(tmp), str(out)) for a in cmd[1:])]}
        write_json(tmp / "peer.json", result)
    return result
