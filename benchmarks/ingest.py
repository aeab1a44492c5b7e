"""HDF5 (LIBERO layout) -> LeRobot v3.0: wp_data ingest vs the plain lerobot loop.

The anchor is what a LeRobot user writes by hand: LeRobotDataset.create with default
settings, then add_frame per step, save_episode per demo, finalize. Same files, same run.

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
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    demos, steps, size = (6, 60, 128) if args.quick else (40, 150, 128)
    from factories import write_libero_hdf5
    from wp_data.ingest import ingest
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
        t = time.perf_counter()
        report = ingest([str(src)], work / "ours", profile, workers=args.workers, progress=False)
        ours_s = time.perf_counter() - t
        assert report["totals"]["frames_written"] == frames, (report["totals"], frames)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    result = {"case": "libero_hdf5", "demos": demos, "frames": frames, "image_size": size, "cameras": 2,
              "workers": args.workers, "plain_add_frame_fps": frames / plain_s, "wp_data_fps": frames / ours_s,
              "ratio": plain_s / ours_s, "cpu_count": os.cpu_count()}
    print(f"{'path':<32}{'frames/s':>10}")
    print(f"{'plain LeRobotDataset.add_frame':<32}{result['plain_add_frame_fps']:>10.1f}")
    print(f"{'wp-data ingest (workers=%d)' % args.workers:<32}{result['wp_data_fps']:>10.1f}")
    print(f"ratio wp_data / plain: {result['ratio']:.2f}x  ({frames} frames)")
    out = ROOT / "benchmarks" / "results" / "ingest.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
