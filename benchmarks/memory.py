"""Bounded memory: validate and ingest a long MCAP recording, peak RSS as it streams.

The recording is the teleop rig of benchmarks/ingest_mcap.py (tests/support/recording_factory.py,
mcap_ros2 Writer): 2 cameras at 30 Hz, 480x640 JPEG with texture, 7 joints at 200 Hz,
gripper, twist commands, 30 s episodes between start/stop markers. Each length runs
`wp_data.validate.validate` (raw-stream checks over the whole file, then the aligned
checks per episode) and `wp_data.ingest.run.ingest` (--workers, default 1 as the CLI's) with the shipped Panda
profile, each in a fresh interpreter, with the memory of its whole process tree (workers
included; PSS, so pages the workers share are counted once) sampled every 0.1 s: the
highest seen by 25/50/75/100% of the run (the form of benchmarks/validate.py), and the
largest single process's RSS. Flat figures across the run and across lengths show
memory does not grow with the recording.

    .venv/bin/python benchmarks/memory.py                 # 10 and 30 minutes (~5 GB file)
    .venv/bin/python benchmarks/memory.py --minutes 1     # a quick look

The recordings are generated once under --data (default /tmp/wp_data_bench/memory).
Writes benchmarks/results/memory.json.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "memory.json"
PROFILE = ROOT / "pipelines" / "teleop_ros2_panda.yaml"
EPISODE_S = 30.0
LIMIT_MB = 1536


def recording(data: Path, minutes: float) -> Path:
    """The recording of that length, written once (to a temp name, renamed when complete)."""
    path = data / f"teleop_{minutes:g}min.mcap"
    if path.exists():
        return path
    sys.path.insert(0, str(ROOT / "tests"))
    from support.recording_factory import write_teleop_recording
    data.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.mcap")
    tmp.unlink(missing_ok=True)
    t = time.perf_counter()
    write_teleop_recording(tmp, "mcap", seconds=EPISODE_S, episodes=max(1, round(minutes * 60 / EPISODE_S)),
                           size=(480, 640), texture=True, wrist_jpeg=True, unique_frames=60, jpeg_quality=90)
    os.replace(tmp, path)
    print(f"{path}: {path.stat().st_size / 1e9:.2f} GB written in {time.perf_counter() - t:.0f} s",
          file=sys.stderr)
    return path


def _tree_memory_mb(pid: int) -> tuple[float, float]:
    """(PSS summed over a process and all its descendants, largest single RSS), MB.

    PSS splits pages shared between processes (the forkserver's preloaded lerobot, forked
    into each ingest worker) among them, so the sum is the tree's real footprint; a plain
    RSS sum would count those pages once per worker."""
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d))
    pss = rss = 0
    todo = [pid]
    while todo:
        p = todo.pop()
        todo += children.get(p, [])
        try:
            with open(f"/proc/{p}/smaps_rollup") as f:
                fields = {k: int(v.split()[0]) for k, v in (line.split(":", 1) for line in f if ":" in line)
                          if v.strip().endswith("kB")}
        except (OSError, ValueError):
            continue
        pss += fields.get("Pss", 0)
        rss = max(rss, fields.get("Rss", 0))
    return pss / 1024, rss / 1024


def measured(stage: str, path: Path, workers: int = 1) -> dict:
    """Run one stage in a fresh interpreter, sampling its tree's memory every 0.1 s."""
    proc = subprocess.Popen([sys.executable, __file__, "--_stage", stage, str(path), "--workers", str(workers)],
                            stdout=subprocess.PIPE, text=True)
    samples: list[tuple[float, float, float]] = []
    t0 = time.perf_counter()

    def sample() -> None:
        while proc.poll() is None:
            samples.append((time.perf_counter() - t0, *_tree_memory_mb(proc.pid)))
            time.sleep(0.1)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    out = proc.communicate()[0]
    sampler.join()
    wall = time.perf_counter() - t0
    if proc.returncode:
        raise SystemExit(f"{stage} of {path} failed (exit {proc.returncode})")

    def peak_by(share: float, col: int = 1) -> float:   # highest seen in the first `share` of the run
        return round(max([x[col] for x in samples if x[0] <= share * wall] or [samples[0][col]]), 1)

    shares = (0.25, 0.5, 0.75, 1.0)
    pss, rss = {s: peak_by(s) for s in shares}, {s: peak_by(s, 2) for s in shares}
    # the goal is on peak RSS: the largest process's (PSS splits pages shared with other processes)
    return {"seconds": round(wall, 1), "pss_peak_mb_by_share_of_run": pss, "pss_peak_mb": pss[1.0],
            "largest_process_rss_mb_by_share_of_run": rss, "largest_process_rss_peak_mb": rss[1.0],
            "under_limit": max(pss[1.0], rss[1.0]) < LIMIT_MB,
            **json.loads(out.strip().splitlines()[-1])}


def run_stage(stage: str, path: Path, workers: int = 1) -> dict:
    from wp_data.core.malloc import limit_arenas
    from wp_data.core.profile import load_profile
    limit_arenas()      # as `wp-data` does at start
    if stage == "validate":
        report = __import__("wp_data.validate", fromlist=["validate"]).validate(
            path, load_profile(PROFILE), progress=False).report
        return {"episodes": report.episodes, "frames": report.frames, "findings": report.counts}
    from wp_data.ingest.run import ingest
    from wp_data.core.executor import Executor
    out = Path(tempfile.mkdtemp(prefix="wp_bench_mem_")) / "ds"
    try:
        report = ingest([str(path)], out, PROFILE, executor=Executor(workers=workers), progress=False)
    finally:
        shutil.rmtree(out.parent, ignore_errors=True)
    return {"workers": workers, "episodes": report["totals"]["episodes_written"], "frames": report["totals"]["frames_written"],
            "episodes_quarantined": report["totals"]["episodes_quarantined"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[10.0, 30.0])
    ap.add_argument("--stages", nargs="+", default=["validate", "ingest"], choices=["validate", "ingest"])
    ap.add_argument("--data", type=Path, default=Path("/tmp/wp_data_bench/memory"))
    ap.add_argument("--workers", type=int, default=1, help="ingest worker processes (the CLI's default: 1)")
    ap.add_argument("--generate-only", action="store_true")
    ap.add_argument("--_stage", nargs=2, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._stage:
        print(json.dumps(run_stage(args._stage[0], Path(args._stage[1]), args.workers)))
        return
    paths = {m: recording(args.data, m) for m in args.minutes}
    if args.generate_only:
        return
    for minutes, path in paths.items():
        for stage in args.stages:
            result = measured(stage, path, args.workers)
            name = stage if stage == "validate" or args.workers == 1 else f"ingest_workers{args.workers}"
            pss = result["pss_peak_mb_by_share_of_run"]
            print(f"{minutes:g} min {name:<9} {result['seconds']:>7.0f} s  peak memory (PSS, all processes) "
                  f"after 25/50/75/100%: {' / '.join(f'{v:.0f}' for v in pss.values())} MB; largest process "
                  f"RSS {result['largest_process_rss_peak_mb']:.0f} MB", file=sys.stderr)
            # read just before writing: several lengths / stages may run side by side
            runs = json.loads(RESULTS.read_text()).get("runs", {}) if RESULTS.exists() else {}
            run = runs.setdefault(f"{minutes:g}min", {})
            run.update({"recording_s": minutes * 60, "file_gb": round(path.stat().st_size / 1e9, 2), name: result})
            RESULTS.parent.mkdir(exist_ok=True)
            RESULTS.write_text(json.dumps({"case": "mcap_teleop_memory", "limit_mb": LIMIT_MB,
                                           "cpu_count": os.cpu_count(), "camera_hz": 30, "cameras": 2,
                                           "source_size": [480, 640], "joint_hz": 200, "runs": runs},
                                          indent=2) + "\n")


if __name__ == "__main__":
    main()
