"""Validate real LeRobot datasets (written by lerobot through our dataset writer).

A clean dataset raises nothing; a dataset with one known defect per episode (plus a
tampered stats.json and episode index) reports exactly those, with the episodes and
frames; the CLI writes report.json / report.html and exits 0 / 1 / 2.
"""
from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from support.validate_episodes import clean_episode, keyed, reintegrate
from wp_data.cli import main
from wp_data.lerobot.writer import write_dataset
from wp_data.validate import validate
from wp_data.validate.report import Report

AG, WR = "observation.images.agentview", "observation.images.wrist"


def defective_episodes() -> list:
    eps = [clean_episode(s) for s in range(10)]
    eps[1].features[AG][10:15] = 0                                    # black frames
    eps[2].features[WR][21:40] = eps[2].features[WR][20]              # frozen wrist camera
    eps[3].features["action"][:, 6] *= -1                             # inverted gripper command
    eps[4].features["observation.state"][:, 0] += 0.3                 # reset far from the others
    eps[5] = clean_episode(5, T=8)                                    # too short for K=10
    eps[6].task = "stack the cubes"                                   # 1 of 10 episodes
    eps[7].features["action"][0:15, :6] = 0.0                         # operator not started yet
    reintegrate(eps[7])
    for ep in eps:                                                    # a dead action dim everywhere
        ep.features["action"][:, 4] = 0.0
        reintegrate(ep)
    return eps


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("validate")
    clean = write_dataset([clean_episode(s, T=58 + s) for s in range(3)], root / "clean")
    bad = write_dataset(defective_episodes(), root / "bad")
    stats = json.loads((bad / "meta/stats.json").read_text())
    stats["action"]["mean"][0] += 0.5                                 # stale statistics
    (bad / "meta/stats.json").write_text(json.dumps(stats))
    meta = next((bad / "meta/episodes").glob("*/*.parquet"))
    t = pq.read_table(meta)
    col = f"videos/{AG}/to_timestamp"
    to = t.column(col).to_pylist()
    to[8] -= 0.25                                                     # episode 8 index lost 5 frames
    pq.write_table(t.set_column(t.schema.get_field_index(col), col, pa.array(to)), meta)
    return {"clean": clean, "bad": bad, "root": root}


def test_clean_dataset_raises_nothing(datasets):
    r = validate(datasets["clean"], progress=False).report
    assert (r.episodes, r.frames, r.version) == (3, 177, "v3.0")
    assert [f for f in r.findings if f.severity != "info"] == []
    assert r.score == 100.0
    ran = {c.id for c in r.checks if c.status == "pass"}
    assert {"DEGENERATE_IMAGE", "STATS_MISMATCH", "GRIPPER_POLARITY", "VIDEO_LENGTH_MISMATCH",
            "FRAME_DROP", "GRIPPER_LAG"} <= ran
    assert {c.id for c in r.checks if c.status == "skipped"} == {
        "CAMERA_SKEW", "CAMERA_LATENCY", "CLOCK_OFFSET", "FRAME_DUPLICATE", "SAMPLE_AGE",
        "JOINT_LIMIT_SATURATION", "DRIFT",
        "RECORDING_COUNT_MISMATCH", "RECORDING_FILE_MISSING", "RECORDING_TRUNCATED"}   # containers of recordings          # no declared joint limits, no --baseline


def test_defective_dataset_reports_exactly_its_defects(datasets):
    r = validate(datasets["bad"], progress=False).report
    assert keyed(r) == {
        ("DEGENERATE_IMAGE", "1"), ("FROZEN_CAMERA", "2"), ("GRIPPER_POLARITY", "3"),
        ("RESET_STATE_SPREAD", "4"), ("SHORT_EPISODE", "5"), ("CHUNK_SHORT_EPISODE", "5"),
        ("DURATION_OUTLIER", "5"), ("TASK_IMBALANCE", None), ("NOOP_STEPS", "7"),
        ("VIDEO_LENGTH_MISMATCH", "8"), ("CONSTANT_DIM", None), ("STATS_MISMATCH", None)}
    by = {(f.check, f.episode): f for f in r.findings}
    loc = lambda f: (f.stream, f.frame_start, f.frame_end)  # noqa: E731
    assert loc(by["DEGENERATE_IMAGE", "1"]) == (AG, 10, 14)
    assert loc(by["FROZEN_CAMERA", "2"]) == (WR, 20, 39)
    assert loc(by["NOOP_STEPS", "7"]) == ("action", 0, 14)
    assert by["VIDEO_LENGTH_MISMATCH", "8"].stream == AG
    assert (by["VIDEO_LENGTH_MISMATCH", "8"].value, by["VIDEO_LENGTH_MISMATCH", "8"].threshold) == (55, 60)
    assert by["CONSTANT_DIM", None].stream == "action[4]"
    stats = by["STATS_MISMATCH", None]
    assert stats.stream == "action" and stats.message.startswith("mean[0]")
    assert "'lift the cube' has 9 episodes, 'stack the cubes' only 1" in by["TASK_IMBALANCE", None].message
    assert r.counts["error"] == 4 and 0 < r.score < 100
    summary = {c.id: c for c in r.checks}
    assert summary["GRIPPER_POLARITY"].status == "fail" and summary["GRIPPER_POLARITY"].episodes == ["3"]
    assert summary["GRIPPER_LAG"].status == "pass"


def test_cli_reports_and_exit_codes(datasets, tmp_path, capsys):
    out_json, out_html = tmp_path / "r" / "report.json", tmp_path / "r" / "report.html"
    assert main(["validate", str(datasets["clean"]), "--fail-on", "warning", "--no-progress"]) == 0
    assert main(["validate", str(datasets["bad"]), "--json", str(out_json), "--html", str(out_html),
                 "--no-progress"]) == 1
    report = Report.model_validate_json(out_json.read_text())
    assert report.format == "wp_data.validate.report/1" and report.counts["error"] == 4
    assert out_html.read_text().startswith("<!DOCTYPE html>")
    # only warnings: exit 0 under --fail-on error, 1 under --fail-on warning
    profile = tmp_path / "p.yaml"
    profile.write_text("validate:\n" + "".join(
        f"  {c}: {{severity: warning}}\n" for c in ("CHUNK_SHORT_EPISODE", "VIDEO_LENGTH_MISMATCH",
                                                    "STATS_MISMATCH", "GRIPPER_POLARITY")))
    args = ["validate", str(datasets["bad"]), "--profile", str(profile), "--no-progress"]
    assert main(args) == 0
    assert main(args + ["--fail-on", "warning"]) == 1
    # --horizon 4: the 8-frame episode now holds a full chunk
    r = validate(datasets["bad"], horizon=4, progress=False).report
    assert ("CHUNK_SHORT_EPISODE", "5") not in keyed(r)
    capsys.readouterr()
    assert main(["validate", str(tmp_path / "missing")]) == 2
    assert "no such file" in capsys.readouterr().err
    broken = tmp_path / "broken"
    (broken / "meta").mkdir(parents=True)
    (broken / "meta/info.json").write_text("{not json")
    assert main(["validate", str(broken)]) == 2
    err = capsys.readouterr().err
    assert "info.json" in err and "Traceback" not in err


def test_undecodable_video_is_a_finding_not_a_crash(datasets, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(datasets["clean"], ds)
    video = next((ds / "videos" / WR).glob("*/*.mp4"))
    video.write_bytes(b"\x00garbage" * 200)
    r = validate(ds, progress=False).report
    assert keyed(r) == {("DECODE_ERROR", str(i)) for i in range(3)}
    assert all(f.stream == WR and str(video) in f.message for f in r.findings)


def test_reads_lerobot_v21(tmp_path):
    from support.factories import write_lerobot_v21
    truth = write_lerobot_v21(tmp_path / "v21", n_episodes=2, T=20)
    r = validate(tmp_path / "v21", progress=False).report
    assert (r.version, r.episodes, r.frames) == ("v2.1", 2, sum(len(t["state"]) for t in truth))
    assert not {"DECODE_ERROR", "VIDEO_LENGTH_MISMATCH"} & {f.check for f in r.findings}


def test_report_html_renders_in_headless_chromium(datasets, tmp_path):
    import base64
    import io
    import re
    import subprocess

    from PIL import Image

    from wp_data.validate.html import write_html
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("Debian chromium is not installed (apt-get install -y chromium)")
    html = tmp_path / "report.html"
    write_html(validate(datasets["bad"], progress=False), html)
    text = html.read_text()
    assert "http://" not in text and "https://" not in text          # nothing to fetch: opens offline
    embedded = re.findall(r'src="data:image/png;base64,([^"]+)"', text)
    assert len(embedded) >= 5                  # gripper, actions, lengths, and frame thumbnails
    for b64 in embedded:
        Image.open(io.BytesIO(base64.b64decode(b64))).verify()
    shot = tmp_path / "shot.png"
    subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                    "--no-first-run", "--disable-background-networking", "--disable-component-update",
                    "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}",
                    "--window-size=1200,2000", html.as_uri()],
                   check=True, capture_output=True, timeout=120)
    img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    assert img.shape[:2] == (2000, 1200) and img.std() > 10              # not a blank page
    # the gripper traces (#4477aa, #cc3311) were drawn, i.e. the embedded plots rendered
    for rgb in ((0x44, 0x77, 0xAA), (0xCC, 0x33, 0x11)):
        assert (np.abs(img - rgb).sum(axis=2) < 30).sum() > 300, rgb
    # red "error" severity text in the summary table
    assert (np.abs(img - (0xB0, 0x00, 0x20)).sum(axis=2) < 40).sum() > 50


def test_image_features_stored_in_parquet(tmp_path):
    eps = [clean_episode(s, T=40) for s in range(2)]
    eps[1].features[WR][5:8] = 0
    root = write_dataset(eps, tmp_path / "img", use_videos=False)
    r = validate(root, horizon=4, progress=False).report
    assert [(f.check, f.episode, f.stream, f.frame_start, f.frame_end) for f in r.findings] == [
        ("DEGENERATE_IMAGE", "1", WR, 5, 7)]


def test_the_console_summary_shows_messages_and_k_comes_from_the_recipe(datasets, capsys):
    from pathlib import Path
    recipe = Path(__file__).resolve().parents[1] / "train" / "tiny_cpu.yaml"
    assert main(["validate", str(datasets["bad"]), "--no-progress"]) == 1
    out = capsys.readouterr().out
    assert "'lift the cube' has 9 episodes, 'stack the cubes' only 1" in out       # TASK_IMBALANCE's message
    with_k8 = keyed(validate(datasets["bad"], horizon=8, progress=False).report)
    assert main(["validate", str(datasets["bad"]), "--no-progress", "--recipe", str(recipe)]) == 1
    out = capsys.readouterr().out
    assert ("CHUNK_SHORT_EPISODE" in out) == any(k[0] == "CHUNK_SHORT_EPISODE" for k in with_k8)
    assert with_k8 != keyed(validate(datasets["bad"], progress=False).report)    # K=8 differs from the default 10
