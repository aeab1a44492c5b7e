"""Every stage opens a dataset verified (`wp_data.lerobot.open.open_dataset`): two cameras'
videos swapped (same length) or a NaN in a state row is refused by shards build, `wam train`
and precompute with one line naming the dataset, the feature, the episode and the frame, and
reported by validate; a dataset we did not ingest (no fingerprints) is accepted, and says so."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from wp_data.cli import main

REPO = Path(__file__).resolve().parents[1]
IMAGE, WRIST = "observation.images.image", "observation.images.wrist_image"
VIEWS = ["--view", f"primary={IMAGE}", "--view", f"wrist={WRIST}"]


@pytest.fixture(scope="module")
def ingested(tiny_dataset, tiny_wam) -> dict:
    """A LIBERO file ingested by us (so with fingerprints), and an untrained WAM for precompute."""
    return {"ds": tiny_dataset["ds"], "wam": tiny_wam}


def copy(ingested: dict, tmp: Path, name: str) -> Path:
    shutil.copytree(ingested["ds"], tmp / name)
    return tmp / name


def refused(argv: list[str], capsys, out: Path, *words: str) -> str:
    capsys.readouterr()
    assert main(argv) == 2, argv[:2]
    err = capsys.readouterr().err.strip()
    line = err.splitlines()[-1]
    assert "Traceback" not in err and all(w in line for w in words), (words, err)
    assert not out.exists()
    return line


def stages(ds: Path, ingested: dict, tmp: Path) -> dict[str, list[str]]:
    return {
        "shards build": ["shards", "build", str(ds), "--out", str(tmp / "shards"), "--image-size", "32",
                         "--horizon", "4"],
        "wam train": ["wam", "train", str(ds), "--out", str(tmp / "wam"), "--steps", "1", "--batch-size", "2",
                      "--width", "8"],
        "precompute": ["precompute", str(ds), "--wam", str(ingested["wam"]), "--out", str(tmp / "cache"),
                       "--batch-size", "8", *VIEWS],
    }


def test_swapped_cameras_are_refused_by_every_stage_and_reported_by_validate(ingested, tmp_path, capsys):
    ds = copy(ingested, tmp_path, "swapped")
    videos = ds / "videos"
    (videos / IMAGE).rename(videos / "aside")          # same length, same size: only the content tells
    (videos / WRIST).rename(videos / IMAGE)
    (videos / "aside").rename(videos / WRIST)

    for name, argv in stages(ds, ingested, tmp_path).items():
        out = Path(argv[argv.index("--out") + 1])
        line = refused(argv, capsys, out, f"dataset {ds}: episode 0: ", ", frame ", "cameras swapped")
        assert f"episode 0: {IMAGE}, frame" in line or f"episode 0: {WRIST}, frame" in line, (name, line)

    assert main(["validate", str(ds), "--no-progress", "--json", str(tmp_path / "r.json")]) == 1
    found = [f for f in json.loads((tmp_path / "r.json").read_text())["findings"] if f["check"] == "VIDEO_MISMATCH"]
    by_camera = {(f["episode"], f["stream"]): f["message"] for f in found}
    assert set(by_camera) == {(e, k) for e in ("0", "1") for k in (IMAGE, WRIST)}, found   # one each, not two
    assert f"holds {WRIST}'s frames" in by_camera[("0", IMAGE)] and f"holds {IMAGE}'s frames" in by_camera[("1", WRIST)]
    assert all(f["frame_start"] is not None for f in found)


def test_a_nan_in_a_state_row_is_refused_naming_its_episode_and_frame(ingested, tmp_path, capsys):
    ds = copy(ingested, tmp_path, "nan_state")
    path, row = next((p, i) for p in sorted((ds / "data").rglob("*.parquet"))
                     for i, r in enumerate(pq.read_table(p, columns=["episode_index", "frame_index"]).to_pylist())
                     if (r["episode_index"], r["frame_index"]) == (1, 3))
    table = pq.read_table(path)
    state = table.column("observation.state").to_pylist()
    state[row] = [*state[row][:2], float("nan"), *state[row][3:]]
    i = table.column_names.index("observation.state")
    pq.write_table(table.set_column(i, "observation.state", pa.array(state, table.schema.field(i).type)), path)

    lines = {name: refused(argv, capsys, Path(argv[argv.index("--out") + 1]), f"dataset {ds}: ")
             for name, argv in stages(ds, ingested, tmp_path).items()}
    assert set(lines) == {"shards build", "wam train", "precompute"}
    for name, line in lines.items():
        assert "episode 1: observation.state, frame 3:" in line and "nan at [2]" in line, (name, line)
        assert "non-finite" in line, (name, line)


def test_a_dataset_without_fingerprints_is_accepted_and_says_it_was_not_checked(ingested, tmp_path):
    from wp_data.lerobot.open import open_dataset, verify_dataset
    with open_dataset(ingested["ds"]) as reader:            # ours: every check ran, nothing found
        ours = verify_dataset(reader)
    assert not ours.problems and ours.checked["fingerprints"].startswith("4 (camera, episode) pairs, 3 frames each")
    assert "agrees" in ours.checked["stats"] and ours.checked["finite"].endswith("all finite")

    ds = copy(ingested, tmp_path, "community")              # e.g. a LeRobot hub dataset: no meta/wp_frames.json
    (ds / "meta" / "wp_frames.json").unlink()
    with open_dataset(ds) as reader:
        assert verify_dataset(reader).checked["fingerprints"] == "not present, not checked"
    assert main(["shards", "build", str(ds), "--out", str(tmp_path / "shards"), "--image-size", "32",
                 "--horizon", "4"]) == 0
