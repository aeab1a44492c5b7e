"""MCAP teleop recording -> LeRobot v3.0: wp-data ingest vs the plain add_frame loop.

The recording (tests/support/recording_factory.py, mcap_ros2 Writer): 2 cameras at 30 Hz, 480x640
JPEG with texture, 7-joint states at 200 Hz, gripper, twist commands, 30 s episodes
between start/stop markers. Both paths go from the .mcap file to a finished dataset at
20 fps with 224x224 frames, the same frames:

- plain: what a user writes with the documented libraries: mcap_ros2's decoded-message
  iterator over the file per episode, every JPEG decoded with PIL, the latest sample of
  each topic held at each 20 fps tick, LeRobotDataset.create (defaults) -> add_frame ->
  save_episode -> finalize;
- ours: `wp_data.ingest.run.ingest` with the shipped Panda profile (resize 224x224), with 1 and
  with 2 workers;
- pure encode (the anchor that counts, video encoding being most of ingest's CPU): the same
  frames (read before the clock starts), the same encoder settings, PyAV alone
  (benchmarks/encoders.py `encode_episode`). Goal: ingest <= 1.15x this, on 1 and 2 workers.

    uv run python benchmarks/ingest_mcap.py --quick     # 1 minute of recording
    uv run python benchmarks/ingest_mcap.py             # 10 minutes (the issue's case)
    ... --vcodec h264 --preset ultrafast --crf 23        # other encoder settings, same flags as ingest
"""
from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

EPISODE_S = 30.0
FPS = 20
SIZE = 224


def plain_loop(path: Path, spans: list[tuple[int, int]], out: Path) -> int:
    """The hand-written baseline (see the module docstring)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from PIL import Image

    topics = {"/cam_front/image_raw/compressed": "front", "/cam_wrist/image_raw": "wrist",
              "/joint_states": "joints", "/gripper/joint_states": "gripper", "/teleop/twist": "twist",
              "/teleop/gripper": "gripper_cmd"}
    features = {f"observation.images.{c}": {"dtype": "video", "shape": (SIZE, SIZE, 3),
                                            "names": ["height", "width", "channels"]} for c in ("front", "wrist")}
    features["observation.state"] = {"dtype": "float32", "shape": (8,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (7,), "names": None}
    ds = LeRobotDataset.create("bench/plain", fps=FPS, root=out, features=features)
    frames = 0
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for start, stop in spans:
            latest: dict[str, object] = {}
            next_tick = start
            for _, channel, message, msg in reader.iter_decoded_messages(
                    topics=list(topics), starting_at=start, ending_before=stop):
                key = topics[channel.topic]
                if key in ("front", "wrist"):
                    img = Image.open(io.BytesIO(msg.data)).convert("RGB").resize((SIZE, SIZE))
                    latest[key] = np.asarray(img)
                else:
                    latest[key] = msg
                if message.log_time >= next_tick and len(latest) == len(topics):
                    tw = latest["twist"].twist
                    close = 1.0 if latest["gripper_cmd"].data < 0.02 else -1.0
                    width = latest["gripper"].position[0]
                    ds.add_frame({
                        "observation.images.front": latest["front"], "observation.images.wrist": latest["wrist"],
                        "observation.state": np.array(list(latest["joints"].position) + [1 - width / 0.04], np.float32),
                        "action": np.array([tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y,
                                            tw.angular.z, close], np.float32),
                        "task": "pick up the red block"})
                    frames += 1
                    next_tick += 10**9 // FPS
            ds.save_episode()
    ds.finalize()
    return frames


def cpu_seconds() -> float:
    """CPU seconds of this process and its finished children: free of the shared machine's
    load, unlike wall time. Ingest's pool workers are the forkserver's children, not ours:
    CPU is reported for 1 worker only."""
    import resource
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + c.ru_utime + c.ru_stime


def make_recording(work: Path, minutes: float):
    """The benchmark's .mcap: (path, truth, episodes)."""
    from support.recording_factory import write_teleop_recording
    episodes = max(1, int(round(minutes * 60 / EPISODE_S)))
    rec = work / "teleop.mcap"
    t = time.perf_counter()
    truth = write_teleop_recording(rec, "mcap", seconds=EPISODE_S, episodes=episodes, size=(480, 640),
                                   texture=True, wrist_jpeg=True, unique_frames=60, jpeg_quality=90)
    print(f"recording: {minutes:g} min, {episodes} episodes, {rec.stat().st_size / 1e6:.0f} MB, "
          f"written in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    return rec, truth, episodes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the recording")
    ap.add_argument("--quick", action="store_true", help="1 minute of recording")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="ingest worker processes (each timed)")
    ap.add_argument("--skip-plain", action="store_true", help="skip the (slow) plain add_frame loop")
    ap.add_argument("--vcodec")
    ap.add_argument("--preset", type=lambda t: int(t) if t.isdigit() else t)
    ap.add_argument("--crf", type=int)
    ap.add_argument("--gop", type=int)
    args = ap.parse_args()
    minutes = 1.0 if args.quick else args.minutes
    settings = {k: v for k, v in {"vcodec": args.vcodec, "preset": args.preset, "crf": args.crf,
                                  "g": args.gop}.items() if v is not None}

    import lerobot.datasets.lerobot_dataset  # noqa: F401  (import time is not part of either path)
    from wp_data.ingest.run import ingest
    from wp_data.core.executor import Executor
    from encoders import pure_encode
    from wp_data.core.profile import load_profile
    from wp_data.sources import recording

    work = Path(tempfile.mkdtemp(prefix="wp_bench_mcap_"))
    try:
        rec, truth, episodes = make_recording(work, minutes)
        recorded_s = (truth["episodes"][-1][1] - truth["episodes"][0][0]) / 1e9
        prof = ROOT / "pipelines" / "teleop_ros2_panda.yaml"
        # decode + align alone, for the breakdown (one episode is enough to see the rate)
        t, cpu = time.perf_counter(), time.process_time()
        ep0 = recording.read_episode(rec, "0", load_profile(prof))
        read_one_s, read_one_cpu = time.perf_counter() - t, time.process_time() - cpu
        del ep0
        # side by side, in this order, on the same file: pure encode, then ingest per worker count
        encode_s, encode_cpu, encode_frames = pure_encode([rec], prof, work / "encode", settings)
        encode_load = os.getloadavg()[0]
        ingest_runs = {}
        for w in args.workers:
            t, cpu = time.perf_counter(), cpu_seconds()
            report = ingest([str(rec)], work / f"ours{w}", prof, executor=Executor(workers=w), progress=True, encoder=settings)
            ours_s, ours_cpu = time.perf_counter() - t, cpu_seconds() - cpu
            ingest_runs[w] = {"s": ours_s, "x_realtime": recorded_s / ours_s, "x_pure_encode": ours_s / encode_s,
                              "cpu_s": ours_cpu if w == 1 else None, "cpu_x_pure_encode": ours_cpu / encode_cpu if w == 1 else None,
                              "load_average_1min": os.getloadavg()[0]}
            shutil.rmtree(work / f"ours{w}")
        frames = report["totals"]["frames_written"]
        assert frames == encode_frames, (frames, encode_frames)
        quarantined = [q["reason"] for q in report["quarantined"]]
        for reason in quarantined:
            print(f"quarantined: {reason}", file=sys.stderr)
        plain_s = plain_frames = None
        if not args.skip_plain:
            t = time.perf_counter()
            plain_frames = plain_loop(rec, truth["episodes"], work / "plain")
            plain_s = time.perf_counter() - t
    finally:
        shutil.rmtree(work, ignore_errors=True)
    result = {
        "case": "mcap_teleop", "recording_s": recorded_s, "episodes": episodes, "cameras": 2,
        "camera_hz": 30, "source_size": [480, 640], "out_size": [SIZE, SIZE], "fps": FPS, "joint_hz": 200,
        "encoder": settings or "lerobot default (libsvtav1 preset 12 crf 30 g 2)",
        "frames": frames, "cpu_count": os.cpu_count(),
        "load_average_1min_at_end": os.getloadavg()[0],   # the machine is shared: wall times vary
        "pure_encode_s": encode_s, "pure_encode_cpu_s": encode_cpu, "pure_encode_x_realtime": recorded_s / encode_s,
        "pure_encode_load_average_1min": encode_load,
        "ingest": {f"workers{w}": r for w, r in ingest_runs.items()},
        "goal_x_pure_encode": 1.15,
        "episodes_quarantined": len(quarantined),
        "read_align_one_episode_s": read_one_s, "read_align_x_realtime": EPISODE_S / read_one_s,
        # CPU seconds of decode + align for one 30 s episode: our share, free of the machine's load
        "read_align_one_episode_cpu_s": read_one_cpu,
    }
    best = min(r["s"] for r in ingest_runs.values())
    if plain_s is not None:
        result.update(plain_frames=plain_frames, plain_s=plain_s, plain_fps=plain_frames / plain_s,
                      plain_x_realtime=recorded_s / plain_s, ratio=(frames / best) / (plain_frames / plain_s))
    print(f"{'path':<34}{'frames':>8}{'seconds':>9}{'frames/s':>10}{'x real time':>13}{'x encode':>10}")
    if plain_s is not None:
        print(f"{'plain add_frame loop':<34}{plain_frames:>8}{plain_s:>9.1f}{result['plain_fps']:>10.1f}"
              f"{result['plain_x_realtime']:>13.2f}")
    print(f"{'pure PyAV encode (anchor)':<34}{frames:>8}{encode_s:>9.1f}{frames / encode_s:>10.1f}"
          f"{recorded_s / encode_s:>13.2f}{1:>10.2f}")
    for w, r in ingest_runs.items():
        print(f"{'wp-data ingest (workers=%d)' % w:<34}{frames:>8}{r['s']:>9.1f}{frames / r['s']:>10.1f}"
              f"{r['x_realtime']:>13.2f}{r['x_pure_encode']:>10.2f}   CPU x{r['cpu_x_pure_encode'] or float('nan'):.2f}"
              f"   load {r['load_average_1min']:.1f}")
    print(f"{'  read+align only (1 episode)':<34}{'':>8}{read_one_s:>9.1f}{'':>10}{result['read_align_x_realtime']:>13.2f}")
    if plain_s is not None:
        print(f"ratio wp_data / plain (frames/s): {result['ratio']:.2f}x")
    # one entry per recording length, so the quick run and the full case sit side by side
    out = ROOT / "benchmarks" / "results" / "ingest_mcap.json"
    out.parent.mkdir(exist_ok=True)
    runs = json.loads(out.read_text()).get("runs", {}) if out.exists() else {}
    runs[f"{minutes:g}min" + "".join(f"_{k}{v}" for k, v in settings.items())] = result
    out.write_text(json.dumps({"case": "mcap_teleop", "runs": runs}, indent=2))


if __name__ == "__main__":
    main()
