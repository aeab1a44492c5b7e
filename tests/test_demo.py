"""The main job, end to end: `wp-data demo --quick` on data it makes itself."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
from wp_data.cli import main

pytestmark = [pytest.mark.slow, pytest.mark.libero]   # minutes on 2 cores: `./wp test --fast` leaves it out


AXES = {"none", "camera", "robot", "language", "light", "background", "noise", "layout"}


def test_quick_demo_runs_every_stage_finds_the_defects_and_evaluates_both_policies(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    stages = json.loads((out / ".pipeline" / "last_run.json").read_text())
    assert [s["stage"] for s in stages if s["status"] != "ran"] == []
    assert {"record", "ingest", "validate_dataset", "wam_train", "precompute", "shards", "train_priors",
            "train_no_priors", "eval_priors", "eval_no_priors", "summary"} <= {s["stage"] for s in stages}

    # the injected rig defects are reported by raw-stream validation
    raw = json.loads((out / "validation" / "recordings.json").read_text())
    failing = {c["id"] for c in raw["checks"] if c["status"] == "fail"}
    assert {"CAMERA_SKEW", "CLOCK_OFFSET", "FRAME_DROP"} <= failing
    # the truncated recording is quarantined with its file named; the others are written
    report = json.loads((out / "dataset" / "ingest_report.json").read_text())
    assert [Path(q["source"]).name for q in report["quarantined"]] == ["episode_0000.mcap"]
    assert "recordings_corrupt" in report["quarantined"][0]["reason"]
    assert report["totals"]["episodes_written"] == 4

    # both policies on every axis, with the WAM online for the one with priors
    for run in ("priors", "no_priors"):
        res = json.loads((out / "eval" / run / "results.json").read_text())
        assert set(res["by_axis"]) == AXES and res["total"]["trials"] == len(AXES)
    priors = json.loads((out / "eval" / "priors" / "results.json").read_text())
    assert priors["config"]["wam"] and priors["profile"]["seconds"]["wam"] > 0   # the WAM's share, measured
    assert json.loads((out / "eval" / "no_priors" / "results.json").read_text())["profile"]["seconds"]["wam"] == 0

    summary = (out / "summary.md").read_text()
    assert "| ID (none) |" in summary and "NOT FOUND" not in summary
    assert "quarantined" in summary and (out / "summary.html").stat().st_size > 1000

    # a rerun has nothing to do
    capsys.readouterr()
    assert main(["run", "pipelines/demo.yaml", "--preset", "quick", "--out", str(out)]) == 0
    assert "0 stage(s) ran" in capsys.readouterr().out
