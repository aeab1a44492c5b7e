"""The user's story: LIBERO HDF5 files and LeRobot v2.1/v3.0 folders in, a LeRobot v3.0
dataset out that lerobot itself loads, every frame matching the source."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from support.factories import write_lerobot_v21, write_lerobot_v30, write_libero_hdf5
from wp_data.core.errors import UserError
from wp_data.ingest.run import ingest
from wp_data.core.executor import Executor

ROOT = Path(__file__).resolve().parents[1]
LIBERO_PROFILE = ROOT / "pipelines" / "libero_hdf5.yaml"
IPEC_PROFILE = ROOT / "pipelines" / "libero_lerobot_ipec.yaml"
CODEC_TOL = 12.0  # mean abs error per pixel allowed after AV1 (crf 30) on 32 px toys


def load(root: Path, **kw):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    return LeRobotDataset("local/dataset", root=root, video_backend="pyav", **kw)


def frames_of(ds, episode: int, key: str) -> np.ndarray:
    lo, hi = ds.meta.episodes[episode]["dataset_from_index"], ds.meta.episodes[episode]["dataset_to_index"]
    return np.stack([ds[i][key].numpy() for i in range(lo, hi)])


def as_hwc_uint8(chw: np.ndarray) -> np.ndarray:
    return (chw.transpose(0, 2, 3, 1) * 255).round().astype(np.uint8)


@pytest.fixture(scope="module")
def libero(tmp_path_factory):
    src = tmp_path_factory.mktemp("libero")
    truth = {
        "a": write_libero_hdf5(src / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5", 3, T=24, seed=1,
                               noop_steps=3),
        "b": write_libero_hdf5(src / "LIVING_ROOM_SCENE2_put_the_box_in_the_basket_demo.hdf5", 2, T=20,
                               seed=2, instruction=None),
    }
    out = tmp_path_factory.mktemp("out") / "libero"
    report = ingest([str(src)], out, LIBERO_PROFILE, executor=Executor(workers=2), progress=False, segment_size=2)
    return src, out, report, truth


def test_libero_hdf5_loads_in_lerobot_and_matches_source(libero):
    src, out, report, truth = libero
    ds = load(out)
    assert ds.meta.info.codebase_version == "v3.0"
    assert ds.num_episodes == 5 and ds.meta.total_frames == report["totals"]["frames_written"]
    assert set(ds.meta.stats["action"]) >= {"min", "max", "mean", "std", "q01", "q99"}
    demos = truth["a"] + truth["b"]
    for e, d in enumerate(demos):
        keep = np.r_[True, ~((np.linalg.norm(d["actions"][1:, :6], axis=1) < 1e-4)
                             & (d["actions"][1:, 6] == d["actions"][:-1, 6]))]
        np.testing.assert_array_equal(frames_of(ds, e, "action"), d["actions"][keep])
        state = np.concatenate([d["ee_states"], d["gripper_states"]], 1)[keep]
        np.testing.assert_array_equal(frames_of(ds, e, "observation.state"), state)
        img = as_hwc_uint8(frames_of(ds, e, "observation.images.image"))
        assert np.abs(img.astype(float) - d["agentview"][keep]).mean() < CODEC_TOL
        # upright: the factory's blue marker is in the top rows of every frame
        assert img[:, :2, :, 2].mean() > 150 and img[:, -2:, :, 2].mean() < 100


def test_libero_report_names_sources_filters_and_tasks(libero):
    src, out, report, truth = libero
    on_disk = json.loads((out / "ingest_report.json").read_text())
    assert on_disk["totals"] == report["totals"]
    eps = report["episodes"]
    assert [e["source_episode"] for e in eps] == ["demo_0", "demo_1", "demo_2", "demo_0", "demo_1"]
    # 3 zero-action steps per demo of file a: the first is kept (no previous step), 2 dropped
    assert [e["dropped"]["noops"] for e in eps[:3]] == [2, 2, 2]
    assert eps[0]["task"] == "put the bowl on the plate"            # from problem_info
    assert eps[3]["task"] == "put the box in the basket"            # from the LIBERO file name
    assert report["quarantined"] == []


def test_action_chunks_pad_at_episode_end(libero):
    _, out, _, truth = libero
    K = 10
    ds = load(out, delta_timestamps={"action": [i / 20 for i in range(K)]})
    last = ds.meta.episodes[0]["dataset_to_index"] - 1
    sample = ds[last - 2]
    assert sample["action_is_pad"].tolist() == [False] * 3 + [True] * (K - 3)
    # past the end lerobot clamps to the last action
    np.testing.assert_array_equal(sample["action"][3:].numpy(), np.repeat(sample["action"][2:3].numpy(), K - 3, 0))


@pytest.mark.slow
def test_bad_demo_is_quarantined_and_strict_exits_2(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    write_libero_hdf5(src / "good_demo.hdf5", 2, T=16)
    bad = src / "bad_demo.hdf5"
    write_libero_hdf5(bad, 3, T=16)
    with h5py.File(bad, "r+") as f:
        f["data/demo_1/actions"][5, 2] = np.nan
        del f["data/demo_2/obs/agentview_rgb"]
    out = tmp_path / "out"
    report = ingest([str(src)], out, LIBERO_PROFILE, progress=False)
    reasons = {q["source_episode"]: q["reason"] for q in report["quarantined"]}
    assert set(reasons) == {"demo_1", "demo_2"}
    assert "bad_demo.hdf5" in reasons["demo_1"] and "actions" in reasons["demo_1"] and "step 5" in reasons["demo_1"]
    assert "obs/agentview_rgb" in reasons["demo_2"] and "missing key" in reasons["demo_2"]
    assert load(out).num_episodes == 3
    # --strict: exit 2 through the CLI, and the existing output is left untouched
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    r = subprocess.run([sys.executable, "-m", "wp_data.cli", "ingest", str(src), "--profile", str(LIBERO_PROFILE),
                        "--out", str(out), "--strict"], capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and "demo_1" in r.stderr
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before


def test_lerobot_v21_upgrade_and_ipec_profile(tmp_path):
    v21 = tmp_path / "v21"
    truth = write_lerobot_v21(v21, 3, T=18)
    plain = ingest([str(v21)], tmp_path / "plain", progress=False)      # no profile: pass-through
    ds = load(tmp_path / "plain")
    assert ds.meta.info.codebase_version == "v3.0" and ds.num_episodes == 3
    assert set(ds.meta.video_keys) == {"observation.images.image", "observation.images.wrist_image"}
    for e, d in enumerate(truth):
        np.testing.assert_array_equal(frames_of(ds, e, "observation.state"), d["state"])
        wrist = as_hwc_uint8(frames_of(ds, e, "observation.images.wrist_image"))
        # generation loss of AV1 twice (source mp4, then ours)
        assert np.abs(wrist.astype(float) - d["wrist"]).mean() < 2 * CODEC_TOL
        assert ds.meta.episodes[e]["tasks"][0] == d["task"]
    assert plain["totals"]["frames_written"] == sum(len(d["actions"]) for d in truth)
    ipec = ingest([str(v21)], tmp_path / "ipec", IPEC_PROFILE, progress=False)
    assert ipec["totals"]["episodes_written"] == 3
    assert load(tmp_path / "ipec").meta.features["observation.state"]["shape"] == (8,)


def test_lerobot_v30_written_by_lerobot_reemits(tmp_path):
    src = tmp_path / "v30"
    truth = write_lerobot_v30(src, 2, T=15)
    ingest([str(src)], tmp_path / "out", progress=False)
    ds = load(tmp_path / "out")
    for e, d in enumerate(truth):
        np.testing.assert_array_equal(frames_of(ds, e, "action"), d["actions"])


def test_lerobot_metadata_that_lies_is_refused(tmp_path):
    v21 = tmp_path / "v21"
    write_lerobot_v21(v21, 2, T=12)
    info = json.loads((v21 / "meta/info.json").read_text())
    info["total_frames"] += 5
    (v21 / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(UserError, match="total_frames"):
        ingest([str(v21)], tmp_path / "out1", progress=False)
    info["total_frames"] -= 5
    (v21 / "meta/info.json").write_text(json.dumps(info))
    (v21 / "videos/chunk-000/observation.images.image/episode_000001.mp4").unlink()
    report = ingest([str(v21)], tmp_path / "out2", progress=False)
    assert report["totals"]["episodes_written"] == 1
    assert "video file missing" in report["quarantined"][0]["reason"]
    info["codebase_version"] = "v9.9"
    (v21 / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(UserError, match="unknown codebase_version 'v9.9'"):
        ingest([str(v21)], tmp_path / "out3", progress=False)


def test_selection_by_index_and_task(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    write_libero_hdf5(src / "a_demo.hdf5", 2, T=12, instruction="open the top drawer")
    write_libero_hdf5(src / "b_demo.hdf5", 2, T=12, instruction="put the bowl on the plate")
    prof = tmp_path / "p.yaml"
    prof.write_text(LIBERO_PROFILE.read_text().replace(
        "  idle_trim: {enabled: false}", "  idle_trim: {enabled: false}\n  select: {episodes: [0, 2, 3], tasks: [bowl]}"))
    report = ingest([str(src)], tmp_path / "out", prof, progress=False)
    assert [(Path(e["source"]).name, e["source_episode"]) for e in report["episodes"]] == [
        ("b_demo.hdf5", "demo_0"), ("b_demo.hdf5", "demo_1")]
    assert {f["reason"] for f in report["filtered"]} == {"episode index not selected",
                                                        "task 'open the top drawer' not selected"}


@pytest.mark.slow
def test_killed_ingest_resumes_to_the_same_dataset(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    write_libero_hdf5(src / "a_demo.hdf5", 4, T=14)
    straight = tmp_path / "straight"
    ingest([str(src)], straight, LIBERO_PROFILE, progress=False, segment_size=2)
    resumed = tmp_path / "resumed"
    cmd = [sys.executable, "-m", "wp_data.cli", "ingest", str(src), "--profile", str(LIBERO_PROFILE),
           "--out", str(resumed), "--segment-size", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    staging = tmp_path / ".resumed.wp_staging"
    import time
    deadline = time.time() + 120
    while time.time() < deadline and not (staging / "segment_000000.json").exists():
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    assert not resumed.exists(), "a killed ingest must not leave an output folder"
    assert (staging / "segment_000000.json").exists()
    ingest([str(src)], resumed, LIBERO_PROFILE, progress=False, segment_size=2)
    a, b = load(straight), load(resumed)
    assert a.meta.total_frames == b.meta.total_frames and a.meta.total_episodes == b.meta.total_episodes
    import pyarrow.parquet as pq
    files = sorted(p.relative_to(straight) for p in (straight / "data").rglob("*.parquet"))
    assert files == sorted(p.relative_to(resumed) for p in (resumed / "data").rglob("*.parquet"))
    for rel in files:
        assert pq.read_table(straight / rel).equals(pq.read_table(resumed / rel)), rel
    for i in range(a.meta.total_frames):
        np.testing.assert_array_equal(a[i]["observation.images.image"].numpy(), b[i]["observation.images.image"].numpy())
    assert not staging.exists()


def test_a_hub_repo_id_is_ingested_from_the_local_hf_cache_or_names_hub_pull(tmp_path, monkeypatch, capsys):
    from wp_data.cli import main
    repo = "IPEC-COMMUNITY/libero_10_no_noops_1.0.0_lerobot"
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "lerobot_home"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.chdir(tmp_path)
    assert main(["ingest", repo, "--profile", str(IPEC_PROFILE), "--out", "data/libero_10"]) == 2
    err = capsys.readouterr().err
    assert f"wp-data hub pull {repo}" in err and "HF_HUB_CACHE" in err and not (tmp_path / "data").exists()
    snapshot = tmp_path / "hub" / f"datasets--{repo.replace('/', '--')}" / "snapshots" / "0123abcd"
    write_lerobot_v21(snapshot, n_episodes=2, T=12)
    assert main(["ingest", repo, "--profile", str(IPEC_PROFILE), "--out", "data/libero_10"]) == 0
    assert "wrote 2 episodes" in capsys.readouterr().out
