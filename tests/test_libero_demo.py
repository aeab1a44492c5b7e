"""The LIBERO demo end to end: `wp-data run pipelines/libero_demo.yaml --preset quick`."""
from __future__ import annotations

import json

import pytest

from wp_data.cli import main

pytestmark = pytest.mark.slow   # minutes on 2 cores: `./wp test --fast` leaves it out


AXES = {"none", "camera", "noise"}   # the quick preset's; the full run evaluates all seven
POLICIES = ("none", "latent", "action", "both")


@pytest.mark.libero
@pytest.mark.timeout(1800)   # about 8 minutes on 2 quiet cores; CI boxes are shared
def test_quick_libero_demo_runs_every_stage_and_reports_the_four_policies_and_the_wam_per_axis(tmp_path, capsys):
    out = tmp_path / "libero_demo"
    assert main(["run", "pipelines/libero_demo.yaml", "--preset", "quick", "--out", str(out)]) == 0
    stages = json.loads((out / ".pipeline" / "last_run.json").read_text())
    assert [s["stage"] for s in stages if s["status"] != "ran"] == []
    assert {"record", "ingest", "validate_dataset", "record_wam_corpus", "wam_train", "wam_error_by_axis",
            "wam_error_plus", "precompute", "shards", "summary"} | {f"{stage}_{p}" for stage in ("train", "eval", "eval_pro", "eval_plus")
                                                   for p in (*POLICIES, "lerobot")} == {s["stage"] for s in stages}

    # the recorded LIBERO HDF5 demos ingest into a dataset LeRobot itself loads
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    ds = LeRobotDataset("local/libero_demo", root=out / "dataset", video_backend="pyav")
    assert ds.num_episodes == 2   # quick: tasks 0 and 1, one demo each
    frame = ds[0]
    assert frame["observation.state"].shape == (8,) and frame["action"].shape == (7,)
    assert {ds[0]["task"], ds[ds.num_frames - 1]["task"]} == {
        t["instruction"] for t in json.loads((out / "recordings" / "record.json").read_text())["tasks"]}
    # the WAM corpus is broader: other init states, each episode on a randomised scene;
    # evaluation (init states 0..) sees neither's scenes
    policy_record = json.loads((out / "recordings" / "record.json").read_text())
    assert min(r["init_state"] for t in policy_record["tasks"] for r in t["tried"]) >= 10
    wam_record = json.loads((out / "wam_recordings" / "record.json").read_text())
    tried = [r for t in wam_record["tasks"] for r in t["tried"]]
    assert min(r["init_state"] for r in tried) >= 20
    assert {r["perturbation"]["axis"] for r in tried} <= {"camera", "light", "background"}

    # the four policies: one seed, and each pathway's own weights; each on the same trials of
    # the nominal suite (the axes at level 3) and the LIBERO-PRO suite, the WAM in the loop of three
    from wp_data.train.recipe import load_recipe
    runs = {p: load_recipe(out / "runs" / p / "recipe.yaml") for p in POLICIES}
    assert {r.train.seed for r in runs.values()} == {0} and {p: r.model.priors for p, r in runs.items()} == {
        p: p for p in POLICIES}
    assert len({r.model_copy(update={"model": r.model.model_copy(update={"priors": "both"})}).model_dump_json()
                for r in runs.values()}) == 1   # nothing else differs
    trials = {}
    for run in POLICIES:
        res = json.loads((out / "eval" / run / "libero_object" / "results.json").read_text())
        assert res["suite"] == "libero_object" and set(res["by_axis"]) == AXES
        assert {c["level"] for c in res["cells"] if c["axis"] != "none"} == {3}
        assert bool(res["config"]["wam"]) == (run != "none")
        trials[run] = [(t["task"], t["axis"], t["level"], t["episode"], t["seed"])
                       for t in map(json.loads, (out / "eval" / run / "libero_object" / "trials.jsonl").open())]
        pro = json.loads((out / "eval_pro" / run / "libero_object_swap" / "results.json").read_text())
        assert pro["suite"] == "libero_object_swap" and pro["total"]["trials"] == 1
        plus = json.loads((out / "eval_plus" / run / "results.json").read_text())   # one official camera task
        assert plus["benchmark"] == "libero-plus" and set(plus["by_category"]) == {"camera"}
        (task,) = plus["tasks"]
        assert "_view_" in task["name"] and task["category"] == "camera"
        trials[run].append(task["name"])
    assert all(t == trials["none"] for t in trials.values()) and len(trials["none"]) == 4

    # the LeRobot peer: ACT by lerobot-train on the same dataset, given train_both's seconds, on the same trials
    peer = json.loads((out / "runs" / "lerobot_act" / "peer.json").read_text())
    seconds = {s["stage"]: s["seconds"] for s in stages}
    assert peer["policy_type"] == "act" and peer["ours"]["seconds"] == seconds["train_both"]
    assert peer["ours"]["steps"] == 40 and 1 <= peer["steps"] <= 5      # quick: 40 of ours, at most 5 of ACT
    fit = peer["budget_s"] / peer["probe"]["seconds_per_step"]          # (the rate in peer.json is rounded)
    assert abs(peer["steps_that_fit"] - fit) <= 1 + 0.01 * fit and peer["capped_by_max_steps"] == (peer["steps_that_fit"] > 5)
    assert peer["steps"] == min(5, max(1, peer["steps_that_fit"]))
    assert peer["probe"]["is_the_run"] == (peer["steps"] == 5)   # then lerobot-train started once
    act = json.loads((out / "runs" / "lerobot_act" / "train" / "checkpoints" / "last" / "pretrained_model"
                      / "config.json").read_text())
    assert (act["type"], act["chunk_size"], act["dim_model"]) == ("act", 8, 32)
    peer_trials = [(t["task"], t["axis"], t["level"], t["episode"], t["seed"]) for t in
                   map(json.loads, (out / "eval" / "lerobot_act" / "libero_object" / "trials.jsonl").open())]
    peer_trials.append(json.loads((out / "eval_plus" / "lerobot_act" / "results.json").read_text())["tasks"][0]["name"])
    assert peer_trials == trials["none"]
    assert json.loads((out / "eval_pro" / "lerobot_act" / "libero_object_swap" / "results.json").read_text())[
        "total"]["trials"] == 1

    summary = (out / "summary.md").read_text()
    table = summary.split("## Pathway ablation")[1].split("##")[0]
    assert "| setting | none | latent | action | both | lerobot ACT | WAM / copy |" in table
    assert "- **lerobot ACT** (a peer, not a pathway): `lerobot-train --policy.type=act` on the same dataset, " \
           "given the same wall-clock training budget as `both`" in table
    for row in ["ID (none)", "camera", "noise", "libero_object_swap", "LIBERO-Plus libero_object camera", "total"]:
        assert f"| {row} |" in table, row
    for p in ("latent", "action", "both", "lerobot ACT"):
        assert f"- **{p}** vs none: total" in table
    # the WAM's held-out error per axis, against copying the current latent
    by_axis = json.loads((out / "wam_by_axis.json").read_text())["by_axis"]
    assert set(by_axis) == AXES and all(r["frames"] > 0 and r["future_latent_mse_copy_current"] > 0
                                        for r in by_axis.values())
    for row in ["nominal (none)", "camera L3", "noise L3"]:
        assert f"| {row} |" in summary, row
    # and per LIBERO-Plus category, on the task the eval ran (another init state), beside its row
    by_category = json.loads((out / "wam_by_category.json").read_text())
    assert [t["name"] for t in by_category["tasks"]] == [task["name"]] and set(by_category["by_axis"]) == {"camera"}
    plus_row = next(line for line in table.splitlines() if line.startswith("| LIBERO-Plus libero_object camera |"))
    assert plus_row.endswith(f"| {by_category['by_axis']['camera']['ratio']:.2f} |"), plus_row

    # a rerun has nothing to do
    capsys.readouterr()
    assert main(["run", "pipelines/libero_demo.yaml", "--preset", "quick", "--out", str(out)]) == 0
    assert "0 stage(s) ran" in capsys.readouterr().out


def test_a_randomised_libero_recording_refuses_axes_a_libero_file_cannot_hold(tmp_path):
    from wp_data.core.errors import UserError
    from wp_data.sim.recording.libero_record import record_libero
    # language would change the instruction that a LIBERO file holds once per task
    with pytest.raises(UserError, match="cannot randomise \\['language'\\]"):
        record_libero("libero_object", [0], 1, tmp_path / "rec", randomize=("camera", "language"))
    assert not (tmp_path / "rec").exists()
