"""Merging staged segments into one LeRobot v3.0 dataset: wp_data's merge vs lerobot's
`aggregate_datasets` (the anchor, what ingest used before), on the same segments.

Segments of 5 episodes (2 x 128 px cameras, 100 frames each) are written once with
`SegmentWriter`; each round merges copies of them both ways, in alternating order, and
checks that LeRobotDataset reads the same frame count from both. Median of the rounds, in
wall seconds and in CPU seconds of this process (both merges run in it; the CPU figure
holds up on a shared machine, the wall figure does not).

    uv run python benchmarks/merge.py                 # 8 and 32 segments, 5 rounds
    uv run python benchmarks/merge.py --segments 8 --rounds 3
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))


def stage(root: Path, segments: int, per_segment: int = 5, length: int = 100, size: int = 128) -> list[Path]:
    from support.blob_episodes import blob_episode
    from wp_data.lerobot.writer import SegmentWriter
    staged = []
    for s in range(segments):
        w = SegmentWriter(root / f"segment_{s:06d}")
        for e in range(per_segment):
            w.add(blob_episode(s * per_segment + e, length=length, size=size))
        w.close()
        staged.append(w.dest)
    return staged


def lerobot_merge(staged: list[Path], out: Path) -> None:
    from lerobot.datasets.aggregate import aggregate_datasets
    aggregate_datasets(["bench/staged"] * len(staged), "bench/merged", roots=staged, aggr_root=out)


def wp_merge(staged: list[Path], out: Path) -> None:
    from wp_data.lerobot.merge import merge_segments
    merge_segments(staged, out)


def frames(root: Path) -> int:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    return len(LeRobotDataset("bench/merged", root=root))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--segments", type=int, nargs="+", default=[8, 32])
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    import logging
    logging.disable(logging.INFO)   # aggregate_datasets logs each step
    work = Path(tempfile.mkdtemp(prefix="wp_bench_merge_"))
    cases = []
    try:
        for n in args.segments:
            staged = stage(work / f"staged{n}", n)
            times = {"lerobot": [], "wp_data": []}
            cpu = {"lerobot": [], "wp_data": []}
            for r in range(args.rounds):
                order = [("lerobot", lerobot_merge), ("wp_data", wp_merge)]
                for name, fn in order if r % 2 == 0 else order[::-1]:
                    out = work / f"out_{name}"
                    shutil.rmtree(out, ignore_errors=True)
                    t, c = time.perf_counter(), time.process_time()
                    fn(staged, out)
                    times[name].append(time.perf_counter() - t)
                    cpu[name].append(time.process_time() - c)
            count = {name: frames(work / f"out_{name}") for name in times}
            assert count["lerobot"] == count["wp_data"] == n * 5 * 100, count
            med = {k: statistics.median(v) for k, v in times.items()}
            med_cpu = {k: statistics.median(v) for k, v in cpu.items()}
            cases.append({"segments": n, "episodes": n * 5, "frames": count["wp_data"],
                          "lerobot_aggregate_s": med["lerobot"], "wp_data_merge_s": med["wp_data"],
                          "speedup": med["lerobot"] / med["wp_data"],
                          "lerobot_aggregate_cpu_s": med_cpu["lerobot"], "wp_data_merge_cpu_s": med_cpu["wp_data"],
                          "cpu_speedup": med_cpu["lerobot"] / med_cpu["wp_data"], "rounds_s": times,
                          "rounds_cpu_s": cpu, "load_average_1min": os.getloadavg()[0]})
            shutil.rmtree(work / f"staged{n}", ignore_errors=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"{'segments':>9}{'episodes':>10}{'aggregate_datasets s (CPU)':>28}{'wp_data merge s (CPU)':>24}"
          f"{'speedup (CPU)':>16}")
    for c in cases:
        print(f"{c['segments']:>9}{c['episodes']:>10}{c['lerobot_aggregate_s']:>19.2f} ({c['lerobot_aggregate_cpu_s']:.2f})"
              f"{c['wp_data_merge_s']:>16.3f} ({c['wp_data_merge_cpu_s']:.3f}){c['speedup']:>8.1f}x ({c['cpu_speedup']:.1f}x)")
    out = ROOT / "benchmarks" / "results" / "merge.json"
    out.write_text(json.dumps({"cases": cases, "cameras": 2, "image_size": 128, "frames_per_episode": 100,
                               "episodes_per_segment": 5, "cpu_count": os.cpu_count()}, indent=2))


if __name__ == "__main__":
    main()
