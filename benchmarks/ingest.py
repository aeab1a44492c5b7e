"""HDF5 (LIBERO layout) -> LeRobot v3.0: wp_data ingest vs the plain lerobot loop.

The anchor is what a LeRobot user writes by hand: LeRobotDataset.create with default
settings, then add_frame per step, save_episode per demo, finalize. The anchor that counts:
the pure PyAV encode of the same frames with the same encoder settings (benchmarks/encoders.py;
goal: ingest <= 1.15x it, with 1 and with 2 workers). Same files, same run.

    uv run python benchmarks/ingest.py            # 40 demos x 150+ steps, 2 x 128 px cameras
    uv run python benchmarks/ingest.py --quick    # 6 demos x 60 steps
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT))


def plain_loop(files: list[Path], out: Path) -> int:
    import h5py
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    ds = None
    frames = 0
    for path in files:
        with h5py.File(path, "r") as f:
            for name in sorted(f["data"], key=lambda n: int(n.split("_")[1])):
                g = f["data"][name]
                img, wrist = g["obs/agentview_rgb"][()], g["obs/eye_in_hand_rgb"][()]
                state = __import__("numpy").concatenate([g["obs/ee_states"][()], g["obs/gripper_states"][()]], 1)
                actions = g["actions"][()]
                if ds is None:
                    h, w = img.shape[1:3]
                    ds = LeRobotDataset.create("bench/plain", fps=20, root=out, features={
                        "observation.images.image": {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]},
                        "observation.images.wrist_image": {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]},
                        "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
                        "action": {"dtype": "float32", "shape": (7,), "names": None}})
                for t in range(len(actions)):
                    ds.add_frame({"observation.images.image": img[t, ::-1, ::-1], "observation.images.wrist_image": wrist[t, ::-1, ::-1],
                                  "observation.state": state[t].astype("float32"), "action": actions[t].astype("float32"),
                                  "task": "put the bowl on the plate"})
                ds.save_episode()
                frames += len(actions)
    ds.finalize()
    return frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    demos, steps, size = (6, 60, 128) if args.quick else (40, 150, 128)
    from support.factories import write_libero_hdf5
    from encoders import pure_encode
    from ingest_mcap import cpu_seconds
    from wp_data.ingest.run import ingest
    from wp_data.core.executor import Executor
    import lerobot.datasets.lerobot_dataset  # noqa: F401  (import time is not part of either path)

    work = Path(tempfile.mkdtemp(prefix="wp_bench_ingest_"))
    try:
        src = work / "src"
        src.mkdir()
        files = []
        for i in range(2):
            files.append(src / f"KITCHEN_SCENE{i}_put_the_bowl_on_the_plate_demo.hdf5")
            write_libero_hdf5(files[-1], demos // 2, T=steps, seed=i, size=size)
        t = time.perf_counter()
        frames = plain_loop(files, work / "plain")
        plain_s = time.perf_counter() - t
        profile = ROOT / "pipelines" / "libero_hdf5.yaml"
        plain_load = os.getloadavg()[0]
        encode_s, encode_cpu, encode_frames = pure_encode([src], profile, work / "encode", {})
        encode_load = os.getloadavg()[0]
        runs = {}
        for w in args.workers:
            t, cpu = time.perf_counter(), cpu_seconds()
            report = ingest([str(src)], work / f"ours{w}", profile, executor=Executor(workers=w), progress=False)
            ours_s, ours_cpu = time.perf_counter() - t, cpu_seconds() - cpu
            assert report["totals"]["frames_written"] == frames == encode_frames, (report["totals"], frames)
            runs[f"workers{w}"] = {"s": ours_s, "fps": frames / ours_s, "x_plain": plain_s / ours_s,
                                   "x_pure_encode": ours_s / encode_s, "cpu_s": ours_cpu if w == 1 else None,
                                   "cpu_x_pure_encode": ours_cpu / encode_cpu if w == 1 else None,
                                   "load_average_1min": os.getloadavg()[0]}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    best = min(r["s"] for r in runs.values())
    result = {"case": "libero_hdf5", "demos": demos, "frames": frames, "image_size": size, "cameras": 2,
              "encoder": "lerobot default (libsvtav1 preset 12 crf 30 g 2)",
              "plain_s": plain_s, "plain_add_frame_fps": frames / plain_s, "plain_load_average_1min": plain_load,
              "pure_encode_s": encode_s, "pure_encode_cpu_s": encode_cpu, "pure_encode_load_average_1min": encode_load,
              "ingest": runs, "wp_data_fps": frames / best, "ratio": plain_s / best,
              "goal_x_pure_encode": 1.15, "cpu_count": os.cpu_count()}
    print(f"{'path':<32}{'seconds':>9}{'frames/s':>10}{'x encode':>10}{'CPU x encode':>14}")
    print(f"{'plain LeRobotDataset.add_frame':<32}{plain_s:>9.1f}{frames / plain_s:>10.1f}{plain_s / encode_s:>10.2f}")
    print(f"{'pure PyAV encode (anchor)':<32}{encode_s:>9.1f}{frames / encode_s:>10.1f}{1:>10.2f}{1:>14.2f}")
    for w, r in runs.items():
        print(f"{'wp-data ingest (%s)' % w:<32}{r['s']:>9.1f}{r['fps']:>10.1f}{r['x_pure_encode']:>10.2f}"
              f"{r['cpu_x_pure_encode'] or float('nan'):>14.2f}   load {r['load_average_1min']:.1f}")
    print(f"ratio wp_data (best) / plain: {result['ratio']:.2f}x  ({frames} frames)")
    out = ROOT / "benchmarks" / "results" / "ingest.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
