"""Video encoder settings on the MCAP benchmark's frames: seconds, MB and decode error.

The frames are the ones `wp-data ingest` would write (the MCAP benchmark's recording, read
and resized to 224x224 by the shipped Panda profile), read once before any timing. Each
setting encodes every camera of every episode with PyAV alone (no LeRobot, no reading;
the cameras of an episode in parallel threads, as lerobot's streaming encoder does), with
the codec options lerobot derives from the same settings. Error: the decoded frames
against the frames fed in (mean absolute error in 0-255 levels, and PSNR).

`encode_episode` is also the pure-encode anchor of benchmarks/ingest.py and ingest_mcap.py.

    .venv/bin/python benchmarks/encoders.py --minutes 1     # the table in benchmarks/results/encoders.json
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from fractions import Fraction
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

SETTINGS = [   # (label, settings); {} is LeRobot's default
    ("libsvtav1 preset 12 (default)", {}),
    ("libsvtav1 preset 13", {"preset": 13}),
    ("libsvtav1 preset 10", {"preset": 10}),
    ("libsvtav1 preset 8", {"preset": 8}),
    ("libsvtav1 preset 12 gop 10", {"g": 10}),
    ("h264 veryfast crf 23", {"vcodec": "h264", "preset": "veryfast", "crf": 23}),
    ("h264 ultrafast crf 23", {"vcodec": "h264", "preset": "ultrafast", "crf": 23}),
    ("hevc ultrafast crf 28", {"vcodec": "hevc", "preset": "ultrafast", "crf": 28}),
]


def _encode_one(frames: np.ndarray, path: Path, fps: int, options: dict, pix_fmt: str, vcodec: str) -> None:
    import av
    with av.open(str(path), "w") as container:
        stream = container.add_stream(vcodec, fps, options=options)
        stream.pix_fmt, stream.width, stream.height = pix_fmt, frames.shape[2], frames.shape[1]
        stream.time_base = Fraction(1, fps)
        for i, frame in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(frame, format="rgb24")
            vf.pts, vf.time_base = i, Fraction(1, fps)
            container.mux(stream.encode(vf))
        container.mux(stream.encode())


def encode_episode(cameras: dict[str, np.ndarray], out_dir: Path, fps: int, settings: dict | None = None) -> float:
    """Encode each camera's frames (T, H, W, 3 uint8) to out_dir/<key>.mp4, cameras in parallel
    threads (libav releases the GIL); returns the wall seconds."""
    from wp_data.lerobot.writer import video_encoder
    enc = video_encoder(settings)
    options = enc.get_codec_options(as_strings=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    threads = [threading.Thread(target=_encode_one, args=(frames, out_dir / f"{key}.mp4", fps, options,
                                                          enc.pix_fmt, enc.vcodec))
               for key, frames in cameras.items()]
    t = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    return time.perf_counter() - t


def decode_error(path: Path, frames: np.ndarray) -> tuple[float, float]:
    """(mean absolute error, PSNR dB) of the decoded video against `frames`."""
    import av
    with av.open(str(path)) as c:
        decoded = np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])
    if decoded.shape != frames.shape:
        raise RuntimeError(f"{path}: decoded {decoded.shape}, fed {frames.shape}")
    diff = decoded.astype(np.float32) - frames.astype(np.float32)
    mse = float(np.mean(diff ** 2))
    return float(np.mean(np.abs(diff))), 10 * np.log10(255 ** 2 / max(mse, 1e-12))


def pure_encode(sources: list[Path], profile_path: Path, out: Path, settings: dict) -> tuple[float, float, int]:
    """The anchor: (wall s, CPU s, frames) to encode every camera of every episode ingest
    writes from `sources`, read first with ingest's own reader and filters (untimed)."""
    from wp_data.lerobot.writer import lerobot_fps
    from wp_data.ingest.run import _list_jobs, read_job
    from wp_data.core.profile import load_profile
    from wp_data.sources import expand_sources
    profile = load_profile(profile_path)
    jobs, _ = _list_jobs(expand_sources([str(s) for s in sources]), profile)
    wall = cpu = 0.0
    frames = 0
    for job in jobs:
        ep, _ = read_job(job, profile)
        if ep is None:   # quarantined or filtered: ingest writes nothing either
            continue
        cams = camera_arrays(ep)
        c = time.process_time()
        wall += encode_episode(cams, out / str(job.index), lerobot_fps(ep.fps), settings)
        cpu += time.process_time() - c
        frames += ep.length
    return wall, cpu, frames


def camera_arrays(ep) -> dict[str, np.ndarray]:
    return {k: v for k, v in ep.features.items() if v.ndim == 4 and v.dtype == np.uint8}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=1.0, help="length of the MCAP benchmark recording")
    args = ap.parse_args()
    from ingest_mcap import EPISODE_S, FPS, make_recording
    from wp_data.core.profile import load_profile
    from wp_data.sources import recording

    with tempfile.TemporaryDirectory(prefix="wp_bench_enc_") as work:
        work = Path(work)
        rec, truth, episodes = make_recording(work, args.minutes)
        recorded_s = (truth["episodes"][-1][1] - truth["episodes"][0][0]) / 1e9
        profile = load_profile(ROOT / "pipelines" / "teleop_ros2_panda.yaml")
        eps = [camera_arrays(recording.read_episode(rec, str(i), profile)) for i in range(episodes)]
        frames = sum(len(v) for ep in eps for v in ep.values())
        rows = []
        for label, settings in SETTINGS:
            seconds, size, errors = 0.0, 0, []
            for i, cams in enumerate(eps):
                d = work / "enc" / label.replace(" ", "_") / str(i)
                seconds += encode_episode(cams, d, FPS, settings)
                for key, arr in cams.items():
                    size += (d / f"{key}.mp4").stat().st_size
                    errors.append(decode_error(d / f"{key}.mp4", arr))
            row = {"setting": label, "settings": settings, "encode_s": round(seconds, 2),
                   "x_realtime": round(recorded_s / seconds, 2), "mb": round(size / 1e6, 2),
                   "mb_per_recorded_min": round(size / 1e6 / (recorded_s / 60), 2),
                   "mean_abs_error": round(float(np.mean([e[0] for e in errors])), 2),
                   "psnr_db": round(float(np.mean([e[1] for e in errors])), 2),
                   "load_average_1min": round(os.getloadavg()[0], 2)}
            rows.append(row)
            print(f"{label:<32}{row['encode_s']:>8.1f} s {row['x_realtime']:>7.1f}x rt {row['mb']:>7.2f} MB "
                  f"MAE {row['mean_abs_error']:>5.2f} PSNR {row['psnr_db']:>5.1f} dB  load {row['load_average_1min']}")
    result = {"case": "mcap_teleop encode only", "recording_s": recorded_s, "episodes": episodes,
              "frames_encoded": frames, "out_size": [224, 224], "fps": FPS, "episode_s": EPISODE_S,
              "cpu_count": os.cpu_count(), "rows": rows}
    out = ROOT / "benchmarks" / "results" / "encoders.json"
    out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
