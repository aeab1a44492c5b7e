"""CAMERA_LATENCY accuracy: measured camera latency vs the recorder's truth.

    .venv/bin/python benchmarks/camera_latency.py [--episodes N] [--fps 10,20,30] [--lags 0,5,15,35,60]

Per fps, the same N scripted Lift episodes (seeds 0..N-1, 64 px) are written once per lag
by the recorder's rig (both cameras lagged alike, so pairwise CAMERA_SKEW sees nothing),
then `validate` with pipelines/sim_mcap.yaml measures each camera against the arm
(/eef_state + gripper). Each row: truth, measured (pooled over the episodes), error, and
whether CAMERA_LATENCY flagged it (threshold 20 ms), plus the nearest-frame skew the old
reading would alias it to. Writes benchmarks/results/camera_latency.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

ROOT = Path(__file__).resolve().parents[1]


def measure(fps: int, lags: list[float], episodes: int, work: Path) -> list[dict]:
    from wp_data.core.profile import load_profile
    from wp_data.sim.recording.bag_writers import write_mcap
    from wp_data.sim.recording.recorder import EPOCH_NS, Knobs, rig_messages, simulate
    from wp_data.sim.envs.tasks import SimTask
    from wp_data.validate.run import validate
    task = SimTask("lift", 64, control_hz=fps)
    logs = [simulate(task, seed) for seed in range(episodes)]
    task.close()
    profile = load_profile(ROOT / "pipelines" / "sim_mcap.yaml")
    period = 1000.0 / fps
    rows = []
    for lag in lags:
        folder = work / f"fps{fps}_lag{lag:g}"
        folder.mkdir()
        knobs = Knobs(camera_lag_ms={"agentview": lag, "wrist": lag})
        for i, log in enumerate(logs):
            msgs, _ = rig_messages(log, task.instruction, knobs, EPOCH_NS + i * 100 * 10**9)
            write_mcap(folder / f"episode_{i:04d}.mcap", msgs)
        result = validate(folder, profile, progress=False)
        flagged = {f.stream for f in result.report.findings if f.check == "CAMERA_LATENCY"}
        for cam in ("agentview", "wrist"):
            m = result.evidence.latency.get(cam, {})
            got = m.get("latency_ms")
            aliased = min(lag % period, period - lag % period)
            rows.append({"fps": fps, "camera": cam, "truth_ms": lag, "measured_ms": got,
                         "error_ms": None if got is None else round(got - lag, 2), "fit": m.get("fit"),
                         "frames": m.get("frames"), "episodes": len(logs),
                         "successes": sum(log.success for log in logs), "flagged": cam in flagged,
                         "nearest_frame_skew_ms": round(aliased, 2)})
            print(rows[-1], file=sys.stderr)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--fps", default="10,20,30")
    ap.add_argument("--lags", default="0,5,15,35,60")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "camera_latency.json"))
    args = ap.parse_args(argv)
    lags = [float(x) for x in args.lags.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for fps in (int(x) for x in args.fps.split(",")):
            rows += measure(fps, lags, args.episodes, Path(tmp))
    errors = [abs(r["error_ms"]) for r in rows if r["error_ms"] is not None]
    result = {"task": "lift", "image_size": 64, "episodes_per_fps": args.episodes, "threshold_ms": 20.0,
              "profile": "pipelines/sim_mcap.yaml", "rows": rows,
              "max_abs_error_ms": round(max(errors), 2) if errors else None,
              "wrong_verdicts": [r for r in rows if r["flagged"] != (r["truth_ms"] > 20.0)]}
    from wp_data.core.outputs import write_bytes
    write_bytes(Path(args.out), (json.dumps(result, indent=2) + "\n").encode())
    print("| fps | camera | truth ms | measured ms | error ms | flagged | nearest-frame skew ms |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['fps']} | {r['camera']} | {r['truth_ms']:g} | {r['measured_ms']} | {r['error_ms']} | "
              f"{'yes' if r['flagged'] else 'no'} | {r['nearest_frame_skew_ms']:g} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
