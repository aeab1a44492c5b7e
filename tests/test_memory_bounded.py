"""Reading a recording keeps no image payloads in memory: they are spilled to an unlinked
temp file and read back frame by frame (benchmarks/memory.py measures the 30-minute case)."""
from __future__ import annotations

import gc
import os
import tempfile
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from support.recording_factory import TOPICS, frame_id_of, write_teleop_recording
from wp_data.core.profile import load_profile
from wp_data.sources import recording

ROOT = Path(__file__).resolve().parents[1]
CAMERAS = (TOPICS["front"], TOPICS["wrist"])


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    """~2,000 camera frames (JPEG front, raw bgr8 wrist, 30 Hz each) and 200 Hz joints."""
    path = tmp_path_factory.mktemp("mem") / "teleop.mcap"
    truth = write_teleop_recording(path, "mcap", seconds=17.0, episodes=2, size=(96, 128), texture=True)
    with open(path, "rb") as f:
        payload = sum(len(msg.data) for _, ch, msg in make_reader(f).iter_messages(topics=list(CAMERAS)))
    return path, truth, payload


def _spill_files(folder: Path) -> list[str]:
    out = []
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith(str(folder)):
            out.append(target)
    return out


def test_read_streams_holds_no_image_payloads_in_memory(rec, tmp_path, monkeypatch):
    path, truth, payload = rec
    frames = sum(len(truth["topics"][t]["header_ns"]) for t in CAMERAS)
    assert frames >= 2000 and payload > 20e6
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))      # where the spill file goes
    profile = load_profile(ROOT / "pipelines" / "teleop_ros2_panda.yaml")
    gc.collect()
    tracemalloc.start()
    try:
        streams = recording.read_streams(path, profile)
        held, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # what the streams keep: stamps, vectors and a per-image index, not the images
    assert held < 0.1 * payload, f"streams hold {held / 1e6:.1f} MB for {payload / 1e6:.1f} MB of images"
    # and the reader never had them all at once (mcap's own file-order iteration queues them)
    assert peak < 0.25 * payload, f"peak {peak / 1e6:.1f} MB while reading {payload / 1e6:.1f} MB of images"
    spilled = _spill_files(tmp_path)
    assert len(spilled) == 2 and all(s.endswith("(deleted)") for s in spilled)   # unlinked: nothing to clean up
    assert not list(tmp_path.iterdir())
    by_name = {s.source.rsplit(":", 1)[-1]: s for s in streams}
    for topic in CAMERAS:                                # read back from disk, frame by frame
        s, want = by_name[topic], truth["topics"][topic]["frame_ids"]
        assert len(s) == len(want)
        for i in (0, 1, len(want) // 2, len(want) - 1):
            assert frame_id_of(s.values[i]) == want[i] % 1024     # ids wrap at 32 x 32 colours
    del streams, by_name, s
    gc.collect()
    assert _spill_files(tmp_path) == []                  # closed with the last stream


def test_episode_slices_share_the_spill_and_decode_the_right_frames(rec):
    path, truth, _ = rec
    profile = load_profile(ROOT / "pipelines" / "teleop_ros2_panda.yaml")
    ep = recording.read_episode(path, "0", profile)
    front = next(s for s in ep.raw_streams if s.source.endswith(TOPICS["front"]))
    picks = ep.provenance["sample_index"]["agentview"]
    stamps = front.timestamps[picks]
    frame_ids = truth["topics"][TOPICS["front"]]["frame_ids"]
    header = truth["topics"][TOPICS["front"]]["header_ns"]
    want = frame_ids[np.searchsorted(header, stamps)] % 1024
    got = [frame_id_of(f) for f in ep.features["observation.images.agentview"][:: len(picks) // 8]]
    assert got == list(want[:: len(picks) // 8])


@pytest.mark.parametrize("policy", ["sort", "drop"])
def test_a_timestamp_repair_reorders_the_spilled_frames_with_their_stamps(tmp_path, policy):
    """`timestamps.non_monotonic: sort|drop` on a camera: each kept stamp still reads its own frame."""
    path = tmp_path / "cam.mcap"
    truth = write_teleop_recording(path, "mcap", seconds=1.0, size=(32, 32), defects={"non_monotonic": "front"})
    spec = yaml.safe_load((ROOT / "pipelines" / "teleop_ros2_panda.yaml").read_text())
    spec["timestamps"] = {"non_monotonic": policy}
    (tmp_path / "profile.yaml").write_text(yaml.safe_dump(spec))
    profile = load_profile(tmp_path / "profile.yaml")
    with recording.open_recording(path, profile) as rec:
        roles = recording._profile_roles(profile, rec.topics(), str(path))
        front = next(r for r, _ in roles if r.topic == TOPICS["front"])
        streams = recording._read(rec, [(front, "image")], order=policy, repairs=(repairs := []))
    s = next(iter(streams.values()))
    header = np.asarray(truth["topics"][TOPICS["front"]]["header_ns"])
    ids = truth["topics"][TOPICS["front"]]["frame_ids"]
    k = len(header) // 2                                   # the factory swapped the stamps of k and k+1
    assert header[k] > header[k + 1] and len(repairs) == 1
    assert np.all(np.diff(s.timestamps) >= 0) and len(s) == len(header) - (policy == "drop")
    for i, stamp in enumerate(s.timestamps):               # message j was stamped header[j], showing frame ids[j]
        j = int(np.flatnonzero(header == stamp)[0])
        assert frame_id_of(s.values[i]) == ids[j] % 1024
