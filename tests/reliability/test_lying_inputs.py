"""Inputs that lie without breaking a reader (issue 14 items 5-8): each is reported, with
the file, stream, episode and time, instead of passing or being silently repaired."""
from __future__ import annotations

import json
from pathlib import Path

import yaml

from reliability.common import REPO, mcap_with_backwards_log_time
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


# ---------------------------------------------------------------- item 7: a log clock stepping back

def test_a_backwards_log_time_is_reported_with_its_time(tmp_path):
    from recording_factory import TOPICS, write_teleop_recording
    write_teleop_recording(tmp_path / "good.mcap", "mcap", seconds=1.0)
    bad = tmp_path / "log_back.mcap"
    t = mcap_with_backwards_log_time(tmp_path / "good.mcap", bad, TOPICS["joints"], back_ms=30.0)
    profile = panda_profile(tmp_path, clock="log")
    assert main(["validate", str(bad), "--profile", str(profile), "--no-progress",
                 "--json", str(tmp_path / "r.json")]) == 1
    found = findings(tmp_path / "r.json", "TIMESTAMP_NON_MONOTONIC")
    assert len(found) == 1 and found[0]["stream"] == TOPICS["joints"], found
    assert "log time goes back 30.000 ms" in found[0]["message"] and f"{t / 1e9:.6f}s" in found[0]["message"]
    # the good recording has none: the finding is the defect, not the reader's order
    assert main(["validate", str(tmp_path / "good.mcap"), "--profile", str(profile), "--no-progress",
                 "--json", str(tmp_path / "good.json")]) in (0, 1)
    assert not findings(tmp_path / "good.json", "TIMESTAMP_NON_MONOTONIC")
