"""The pathway ablation's summary: four policies side by side, read from the numbers alone."""
from __future__ import annotations

import json

from wp_data.examples.demo_report import ablation_reading, ablation_rows, smallest_clear_gap, write_summary
from wp_data.sim.evaluation.stats import rate_cell

POLICIES = ("none", "latent", "action", "both")


def write_eval(folder, suite: str, by_axis: dict[str, tuple[int, int]]) -> None:
    """A results.json as `evaluate` writes it, reduced to what the summary reads."""
    folder.mkdir(parents=True)
    s, n = sum(v[0] for v in by_axis.values()), sum(v[1] for v in by_axis.values())
    (folder / "results.json").write_text(json.dumps({
        "suite": suite, "by_axis": {a: rate_cell(*v) for a, v in by_axis.items()}, "total": rate_cell(s, n)}))


def ablation_run(tmp_path, nominal: dict[str, tuple[int, int]], camera: dict[str, tuple[int, int]]) -> dict:
    folders = {}
    for p in POLICIES:
        write_eval(tmp_path / "eval" / p / "libero_object", "libero_object", {"none": nominal[p], "camera": camera[p]})
        write_eval(tmp_path / "eval_pro" / p / "libero_object_swap", "libero_object_swap", {"none": (0, 2)})
        folders[p] = [tmp_path / "eval" / p, tmp_path / "eval_pro" / p]
    return folders


WAM = {"suite": "libero_object", "level": 3, "first_init": 40, "stride": 8, "horizon": 8,
       "by_axis": {a: {"frames": 9, "future_latent_mse": r, "future_latent_mse_copy_current": 1.0, "ratio": r}
                   for a, r in (("none", 0.62), ("camera", 0.9))}}


def test_a_clear_win_is_read_as_beyond_the_intervals_and_names_the_setting(tmp_path):
    folders = ablation_run(tmp_path, nominal={p: (10, 20) for p in POLICIES},
                           camera={"none": (0, 20), "latent": (15, 20), "action": (2, 20), "both": (16, 20)})
    rows = ablation_rows(folders, WAM)
    assert [r["setting"] for r in rows] == ["ID (none)", "camera", "libero_object_swap", "total"]
    assert [r["wam_ratio"] for r in rows] == [0.62, 0.9, None, None]
    reading = {line.split("**")[1]: line for line in ablation_reading(rows) if "**" in line}
    assert "Beyond the intervals: camera +75 points (15/20 vs 0/20)" in reading["latent"]
    assert "Unchanged: ID (none), libero_object_swap" in reading["latent"]
    assert "No setting beyond the intervals" in reading["action"] and "camera +10" in reading["action"]
    assert "total +38 points (26/42 vs 10/42), beyond the intervals" in reading["both"]


def test_small_differences_at_few_trials_are_read_as_within_noise(tmp_path):
    folders = ablation_run(tmp_path, nominal={"none": (2, 5), "latent": (3, 5), "action": (2, 5), "both": (4, 5)},
                           camera={"none": (0, 5), "latent": (1, 5), "action": (0, 5), "both": (2, 5)})
    lines = ablation_reading(ablation_rows(folders, WAM))
    assert lines[0] == ("- Trials per setting: 2, 5; at 2, no result separates from another; "
                        "at 5, 0/5 against 5/5 is the smallest gap beyond the intervals.")
    assert not any("Beyond the intervals" in line for line in lines)
    both = next(line for line in lines if line.startswith("- **both**"))
    assert "within noise" in both and "ID (none) +40, camera +40 points" in both
    assert "Unchanged: ID (none), camera, libero_object_swap" in next(l for l in lines if "**action**" in l)
    # at 5 trials only 5/5 against 0/5 clears the intervals; at 20, 7/20 does
    assert (smallest_clear_gap(1), smallest_clear_gap(5), smallest_clear_gap(20)) == (None, 5, 7)


def test_the_summary_has_the_four_policies_side_by_side_with_the_wams_error(tmp_path):
    folders = ablation_run(tmp_path, nominal={p: (1, 2) for p in POLICIES}, camera={p: (0, 2) for p in POLICIES})
    (tmp_path / "wam_by_axis.json").write_text(json.dumps(WAM))
    result = write_summary(tmp_path, ablation=folders, wam_axes=tmp_path / "wam_by_axis.json", sim="libero_object")
    md = (tmp_path / "summary.md").read_text()
    table = md.split("## Pathway ablation")[1].split("##")[0]
    assert "| setting | none | latent | action | both | WAM / copy |" in table
    assert "| camera | 0% [0-66] (0/2) | 0% [0-66] (0/2) | 0% [0-66] (0/2) | 0% [0-66] (0/2) | 0.90 |" in table
    assert "| total | 17% [3-56] (1/6) |" in table
    assert "## Closed-loop success" not in md     # no `evals`: the ablation is the only table
    assert len(result["reading"]) == 4 and all(line in md for line in result["reading"])


def test_libero_plus_rows_take_the_wams_error_per_category_not_per_axis(tmp_path):
    folders = ablation_run(tmp_path, nominal={p: (1, 2) for p in POLICIES}, camera={p: (0, 2) for p in POLICIES})
    for p in POLICIES:
        plus = tmp_path / "eval_plus" / p
        write_eval(plus, "libero_object", {"camera": (1, 20), "noise": (0, 20)})
        results = json.loads((plus / "results.json").read_text())
        (plus / "results.json").write_text(json.dumps({**results, "benchmark": "libero-plus"}))
        folders[p].append(plus)
    by_category = {"benchmark": "libero-plus", "suite": "libero_object", "levels": "1-5", "per_category": 20,
                   "first_init": 40, "stride": 8, "horizon": 8,
                   "by_axis": {"camera": {"frames": 9, "future_latent_mse": 0.6, "future_latent_mse_copy_current": 1.0,
                                          "ratio": 0.6}}}
    rows = {r["setting"]: r["wam_ratio"] for r in ablation_rows(folders, [WAM, by_category])}
    assert rows == {"ID (none)": 0.62, "camera": 0.9, "LIBERO-Plus libero_object camera": 0.6,
                    "LIBERO-Plus libero_object noise": None, "libero_object_swap": None, "total": None}
    (tmp_path / "wam_by_axis.json").write_text(json.dumps(WAM))
    (tmp_path / "wam_by_category.json").write_text(json.dumps(by_category))
    write_summary(tmp_path, ablation=folders, sim="libero_object",
                  wam_axes=[tmp_path / "wam_by_axis.json", tmp_path / "wam_by_category.json"])
    md = (tmp_path / "summary.md").read_text()
    assert "| LIBERO-Plus libero_object camera | 5% [1-24] (1/20) |" in md and md.count("WAM held-out error per") == 2
    assert "WAM held-out error per LIBERO-Plus category (libero_object, 20 tasks each" in md
    assert "| category | frames |" in md and "| camera | 9 | 0.6 | 1 | 0.60 |" in md



def test_a_lerobot_peer_is_a_fifth_column_on_the_same_settings_with_its_budget_beside_ours(tmp_path):
    folders = ablation_run(tmp_path, nominal={p: (1, 2) for p in POLICIES}, camera={p: (0, 2) for p in POLICIES})
    write_eval(tmp_path / "eval" / "lerobot_act" / "libero_object", "libero_object", {"none": (2, 2), "camera": (1, 2)})
    write_eval(tmp_path / "eval_pro" / "lerobot_act" / "libero_object_swap", "libero_object_swap", {"none": (0, 2)})
    peer = {"policy_type": "act", "batch_size": 32, "steps": 180, "steps_per_s": 0.6, "train_loop_s": 300.2,
            "wall_s": 351.0, "ours": {"run": str(tmp_path / "runs" / "both"), "steps": 2000, "seconds": 300.0,
                                      "steps_per_s": 6.667}}
    (tmp_path / "peer.json").write_text(json.dumps(peer))
    result = write_summary(tmp_path, ablation=folders, sim="libero_object",
                           peers={"lerobot ACT": [tmp_path / "eval" / "lerobot_act", tmp_path / "eval_pro" / "lerobot_act"]},
                           peer_runs={"lerobot ACT": tmp_path / "peer.json"})
    md = (tmp_path / "summary.md").read_text()
    table = md.split("## Pathway ablation")[1].split("##")[0]
    assert "priors none / latent / action / both, and lerobot ACT" in table
    assert "| setting | none | latent | action | both | lerobot ACT | WAM / copy |" in table
    assert "| ID (none) | 50% [9-91] (1/2) | 50% [9-91] (1/2) | 50% [9-91] (1/2) | 50% [9-91] (1/2) | " \
           "100% [34-100] (2/2) | - |" in table
    assert "| total | 17% [3-56] (1/6) | 17% [3-56] (1/6) | 17% [3-56] (1/6) | 17% [3-56] (1/6) | 50% [19-81] (3/6) |" in table
    assert ("- **lerobot ACT** (a peer, not a pathway): `lerobot-train --policy.type=act` on the same dataset, given "
            "the same wall-clock training budget as `both` (300 s): 180 steps at batch 32, 0.6 steps/s") in table
    assert "against ours 2000 steps at 6.67 steps/s." in table and "capped" not in table
    # a peer whose steps were capped below what fits says so
    (tmp_path / "peer.json").write_text(json.dumps({**peer, "capped_by_max_steps": True, "steps_that_fit": 400}))
    write_summary(tmp_path, ablation=folders, sim="libero_object", peers={"lerobot ACT": [tmp_path / "eval" / "lerobot_act"]},
                  peer_runs={"lerobot ACT": tmp_path / "peer.json"})
    assert "180 steps at batch 32 (capped by max_steps: 400 would fit), 0.6 steps/s" in (tmp_path / "summary.md").read_text()
    # read against none like the pathways, on the same settings
    assert any(line.startswith("- **lerobot ACT** vs none: total +33 points (3/6 vs 1/6)") for line in result["reading"])
    # a peer evaluated but with no peer.json says so instead of inventing a budget
    write_summary(tmp_path, ablation=folders, sim="libero_object", peers={"lerobot ACT": [tmp_path / "eval" / "lerobot_act"]})
    assert "- **lerobot ACT** (a peer): no peer.json, its budget unknown." in (tmp_path / "summary.md").read_text()
