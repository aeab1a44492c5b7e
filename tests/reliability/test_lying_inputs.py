"""Inputs that lie without breaking a reader (issue 14 items 5-8): each is reported, with
the file, stream, episode and time, instead of passing or being silently repaired."""
from __future__ import annotations

import json
from pathlib import Path

import yaml

from reliability.common import REPO, mcap_with_backwards_log_time, mcap_with_corrupt_jpeg
from wp_data.cli import main

PANDA = REPO / "pipelines" / "teleop_ros2_panda.yaml"


def panda_profile(tmp: Path, **state) -> Path:
    spec = yaml.safe_load(PANDA.read_text())
    spec["episodes"] = {"split": "per_file"}
    for c in spec["cameras"]:
        c["resize"] = [48, 64]
    spec["state"][0].update(state)
    (tmp / "panda.yaml").write_text(yaml.safe_dump(spec))
    return tmp / "panda.yaml"


def findings(report: Path, check: str) -> list[dict]:
    return [f for f in json.loads(report.read_text())["findings"] if f["check"] == check]


# ---------------------------------------------------------------- item 5: lying LeRobot metadata

def lerobot_dataset(tmp: Path, name: str, seed: int) -> Path:
    from support.factories import write_libero_hdf5
    write_libero_hdf5(tmp / f"{name}.hdf5", n_demos=2, T=12, size=32, seed=seed)
    assert main(["ingest", str(tmp / f"{name}.hdf5"), "--profile", str(REPO / "pipelines/libero_hdf5.yaml"),
                 "--out", str(tmp / name)]) == 0
    return tmp / name


def errors(report: Path) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for f in json.loads(report.read_text())["findings"]:
        if f["severity"] == "error":
            out.setdefault(f["check"], set()).add(f["episode"])
    return out


def test_lying_fps_and_a_swapped_video_are_errors(tmp_path):
    import shutil
    ds, other = lerobot_dataset(tmp_path, "ds", 0), lerobot_dataset(tmp_path, "other", 7)
    assert main(["validate", str(ds), "--no-progress", "--json", str(tmp_path / "good.json")]) in (0, 1)
    assert not {"TIMESTAMP_FPS_MISMATCH", "VIDEO_MISMATCH"} & set(errors(tmp_path / "good.json"))

    fps = tmp_path / "fps"                     # info.json says 10 fps, the data is 20 Hz
    shutil.copytree(ds, fps)
    info = json.loads((fps / "meta/info.json").read_text())
    (fps / "meta/info.json").write_text(json.dumps({**info, "fps": 10}))
    assert main(["validate", str(fps), "--no-progress", "--json", str(tmp_path / "fps.json")]) == 1
    assert errors(tmp_path / "fps.json")["TIMESTAMP_FPS_MISMATCH"] == {"0", "1"}

    # another recording's video, same frame counts (one file per ingest segment: swap them all)
    videos = sorted(p.relative_to(ds) for p in (ds / "videos/observation.images.image").rglob("*.mp4"))
    swap = tmp_path / "swap"
    shutil.copytree(ds, swap)
    for rel in videos:
        shutil.copy(other / rel, swap / rel)
    assert main(["validate", str(swap), "--no-progress", "--json", str(tmp_path / "swap.json")]) == 1
    assert errors(tmp_path / "swap.json")["VIDEO_MISMATCH"] == {"0", "1"}

    # written elsewhere (no fingerprints): the decoded frames against the episode's image stats
    import av
    import numpy as np
    from support.factories import _encode_mp4
    (swap / "meta/wp_frames.json").unlink()
    for rel in videos:
        with av.open(str(swap / rel)) as c:
            n = sum(1 for _ in c.decode(video=0))
        _encode_mp4(swap / rel, np.full((n, 32, 32, 3), 230, np.uint8), 20)
    assert main(["validate", str(swap), "--no-progress", "--json", str(tmp_path / "stats.json")]) == 1
    assert errors(tmp_path / "stats.json")["VIDEO_MISMATCH"] == {"0", "1"}


# ---------------------------------------------------------------- item 7: a log clock stepping back

def test_a_backwards_log_time_is_reported_with_its_time(tmp_path, tiny_recording):
    from support.recording_factory import TOPICS
    bad = tmp_path / "log_back.mcap"
    t = mcap_with_backwards_log_time(tiny_recording, bad, TOPICS["joints"], back_ms=30.0)
    profile = panda_profile(tmp_path, clock="log")
    assert main(["validate", str(bad), "--profile", str(profile), "--no-progress",
                 "--json", str(tmp_path / "r.json")]) == 1
    found = findings(tmp_path / "r.json", "TIMESTAMP_NON_MONOTONIC")
    assert len(found) == 1 and found[0]["stream"] == TOPICS["joints"], found
    assert "log time goes back 30.000 ms" in found[0]["message"] and f"{t / 1e9:.6f}s" in found[0]["message"]
    # the good recording has none: the finding is the defect, not the reader's order
    assert main(["validate", str(tiny_recording), "--profile", str(profile), "--no-progress",
                 "--json", str(tmp_path / "good.json")]) in (0, 1)
    assert not findings(tmp_path / "good.json", "TIMESTAMP_NON_MONOTONIC")


# ---------------------------------------------------------------- item 6: a decoder warning is an error

def test_a_jpeg_the_decoder_warns_about_quarantines_its_episode(tmp_path, capfd, tiny_recording):
    from support.recording_factory import TOPICS
    bad = tmp_path / "bad_jpeg.mcap"
    times = mcap_with_corrupt_jpeg(tiny_recording, bad, TOPICS["front"])
    profile = panda_profile(tmp_path)
    assert main(["ingest", str(bad), "--profile", str(profile), "--out", str(tmp_path / "ds")]) == 2
    err = capfd.readouterr().err
    assert "quarantined" in err and "Corrupt JPEG data" in err and TOPICS["front"] in err, err
    assert any(f"t={t / 1e9:.6f}s" in err for t in times), err
    assert not (tmp_path / "ds").exists()
    # validate: a DECODE_ERROR finding for that episode (its severity set by the profile)
    assert main(["validate", str(bad), "--profile", str(profile), "--no-progress",
                 "--json", str(tmp_path / "r.json")]) == 1
    found = findings(tmp_path / "r.json", "DECODE_ERROR")
    assert len(found) == 1 and "Corrupt JPEG data" in found[0]["message"] and found[0]["episode"] == "0", found
    # the good recording decodes without a warning
    assert main(["ingest", str(tiny_recording), "--profile", str(profile), "--out", str(tmp_path / "ok")]) == 0


# ---------------------------------------------------------------- item 8: our own stats pass our own check

def roll_near_pi_episode(T: int = 150):
    """A state dimension whose mean is large against its spread (a roll angle near pi)."""
    import numpy as np
    from wp_data.core.episode import AlignedEpisode
    rng = np.random.default_rng(0)
    state = np.c_[rng.normal(0, 0.3, (T, 3)), 3.1 + 0.005 * rng.standard_normal(T),
                  rng.normal(0, 0.01, (T, 4))].astype(np.float32)
    return AlignedEpisode(fps=20.0, task="hold the roll", source="synthetic", features={
        "observation.images.front": rng.integers(0, 255, (T, 32, 32, 3), dtype=np.uint8),
        "observation.state": state, "action": rng.normal(0, 0.1, (T, 7)).astype(np.float32)})


def test_a_fresh_ingest_passes_its_own_stats_check_and_repeats_byte_for_byte(tmp_path):
    """lerobot's float32 sqrt(E[x^2] - E[x]^2) put std[3] 12% off; the definition (population
    std over every frame) is what validate checks, so the stats are rewritten exactly."""
    import numpy as np
    from wp_data.lerobot.writer import write_dataset
    ep = roll_near_pi_episode()
    write_dataset([ep], tmp_path / "a")
    write_dataset([roll_near_pi_episode()], tmp_path / "b")
    stats = json.loads((tmp_path / "a" / "meta" / "stats.json").read_text())
    want = ep.features["observation.state"].astype(np.float64).std(0)
    np.testing.assert_allclose(stats["observation.state"]["std"], want, rtol=1e-9)
    assert main(["validate", str(tmp_path / "a"), "--no-progress", "--json", str(tmp_path / "r.json")]) in (0, 1)
    assert not findings(tmp_path / "r.json", "STATS_MISMATCH")
    assert (tmp_path / "a/meta/stats.json").read_bytes() == (tmp_path / "b/meta/stats.json").read_bytes()
