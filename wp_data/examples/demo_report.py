"""The demo's report: `write_summary` writes `summary.md` / `summary.html` (and
`training_curves.png`) for a demo or pipeline output folder from the files its stages wrote
(stage records, truth.json, validation and ingest reports, WAM and policy runs, evaluations).
It is the `summary` stage of `pipelines/demo.yaml` and `pipelines/libero_demo.yaml`."""
from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

from wp_data.core.errors import UserError


def _load(path: str | Path | None) -> dict | list | None:
    return json.loads(Path(path).read_text()) if path and Path(path).exists() else None


def _defects_found(truth: dict | None, report: dict | None) -> list[dict]:
    """Each defect the recorder injected, and whether raw validation reported it."""
    if not truth or not report:
        return []
    expected = {"camera_lag_ms": ["CLOCK_OFFSET", "CAMERA_SKEW", "CAMERA_LATENCY"], "drop_rate": ["FRAME_DROP"],
                "clock_offset_ms": ["CLOCK_OFFSET"], "invert_gripper": ["GRIPPER_POLARITY"],
                "camera_jitter_ms": ["CAMERA_SKEW", "FPS_MISMATCH"]}
    knobs = truth.get("knobs", {})
    failed = {c["id"] for c in report["checks"] if c["status"] == "fail"}
    rows = []
    for knob, checks in expected.items():
        value = knobs.get(knob)
        if value in (None, 0, 0.0, False, {}, []):
            continue
        rows.append({"defect": f"{knob}={value}", "expected": checks,
                     "found": sorted(set(checks) & failed)})
    return rows


def _merged(folders: list[Path]) -> dict | None:
    """Evaluation folders as one result: cells by (suite, axis), the total. A folder without
    results.json stands for its subfolders that have one (one per suite), in name order."""
    from wp_data.sim.evaluation.stats import wilson
    files = []
    for folder in map(Path, folders):
        files += [folder / "results.json"] if (folder / "results.json").exists() else sorted(folder.glob("*/results.json"))
    found = [r for r in map(_load, files) if r]
    if not found:
        return None
    # a LIBERO-Plus run's axes are its categories, on its own scenes: rows of their own
    cells = {(_suite_label(r), a): c for r in found for a, c in r["by_axis"].items()}
    s, n = sum(r["total"]["successes"] for r in found), sum(r["total"]["trials"] for r in found)
    total = {"successes": s, "trials": n, "rate": s / n if n else 0.0, "ci95": [round(v, 4) for v in wilson(s, n)]}
    return {"first_suite": found[0].get("suite", "robosuite"), "cells": cells, "total": total}


def _suite_label(result: dict) -> str:
    suite = result.get("suite", "robosuite")
    return f"LIBERO-Plus {suite}" if result.get("benchmark") == "libero-plus" else suite


def _setting(first_suite: str, suite: str, axis: str) -> str:
    """A row's name: the axis on the first suite (ID = none), else the suite (and axis)."""
    if suite == first_suite:
        return "ID (none)" if axis == "none" else axis
    return suite if axis == "none" else f"{suite} {axis}"


def _eval_rows(evals: dict[str, Path | list[Path]]) -> tuple[list[dict], dict]:
    runs = {label: _merged(folders if isinstance(folders, list) else [folders]) for label, folders in evals.items()}
    first = next((r["first_suite"] for r in runs.values() if r), None)
    keys = []
    for res in runs.values():
        keys += [k for k in (res or {}).get("cells", {}) if k not in keys]
    keys.sort(key=lambda k: (k[0] != first, k[0], k[1] != "none", k[1]))
    rows = []
    for key in keys + ["total"]:
        row = {"axis": "total" if key == "total" else _setting(first, *key), "key": key}
        for name, res in runs.items():
            row[name] = None if res is None else (res["total"] if key == "total" else res["cells"].get(key))
        rows.append(row)
    return rows, runs


def format_cell(cell: dict | None) -> str:
    """A cell as "rate% [Wilson 95% interval] (successes/trials)", "-" when absent."""
    if not cell:
        return "-"
    lo, hi = cell["ci95"]
    return f"{100 * cell['rate']:.0f}% [{100 * lo:.0f}-{100 * hi:.0f}] ({cell['successes']}/{cell['trials']})"


def _ood_drop(res: dict | None) -> str:
    nominal = (res or {}).get("first_suite"), "none"
    if not res or nominal not in res["cells"]:
        return "-"
    ood = [c for k, c in res["cells"].items() if k != nominal]
    if not ood:
        return "-"
    ood_rate = sum(c["successes"] for c in ood) / max(sum(c["trials"] for c in ood), 1)
    id_rate = res["cells"][nominal]["rate"]
    return f"{100 * (id_rate - ood_rate):.0f} points ({100 * id_rate:.0f}% ID, {100 * ood_rate:.0f}% OOD)"


# ---------------------------------------------------------------- the pathway ablation

PAPER_ABLATION = {"none": 80.5, "latent": 83.7, "action": 83.1, "both": 84.7}   # World Pilot, LIBERO-Plus total %


def _wam_ratios(wam_errors: dict | list[dict] | None) -> dict[tuple[str, str], float | None]:
    """WAM / copy by (suite label, axis) from `wam_error_by_axis` / `wam_error_by_category` results."""
    found = [wam_errors] if isinstance(wam_errors, dict) else [w for w in wam_errors or [] if w]
    return {(_suite_label(w), axis): r.get("ratio") for w in found for axis, r in w.get("by_axis", {}).items()}


def ablation_rows(folders: dict[str, list[Path]], wam_axes: dict | list[dict] | None = None) -> list[dict]:
    """One row per setting (the first suite's axes, then the other suites, then the total):
    each policy's cell (successes, trials, rate, ci95) and the WAM's error ratio there
    (WAM / copy-current, from `wam_error_by_axis` on our axes and `wam_error_by_category` on
    LIBERO-Plus's categories, matched by suite and axis; None where it was not measured)."""
    rows, _ = _eval_rows(folders)
    ratios = _wam_ratios(wam_axes)
    out = []
    for row in rows:
        setting, key = row.pop("axis"), row.pop("key")
        out.append({"setting": setting, "cells": row, "wam_ratio": None if key == "total" else ratios.get(key)})
    return out


def _apart(a: dict, b: dict) -> bool:
    """Whether two cells' Wilson 95% intervals do not overlap."""
    return a["ci95"][0] > b["ci95"][1] or b["ci95"][0] > a["ci95"][1]


def smallest_clear_gap(trials: int) -> int | None:
    """The fewest successes k for which k/n's interval clears 0/n's; None when none does."""
    from wp_data.sim.evaluation.stats import wilson
    zero_hi = wilson(0, trials)[1]
    return next((k for k in range(1, trials + 1) if wilson(k, trials)[0] > zero_hi), None)


def ablation_reading(rows: list[dict], baseline: str = "none") -> list[str]:
    """Markdown lines reading `ablation_rows` honestly, computed from the numbers: for each
    pathway against `baseline`, the total and each setting's difference in points, and whether
    it is beyond the intervals (Wilson 95% intervals do not overlap) or within noise."""
    policies = [p for p in (rows[0]["cells"] if rows else {}) if p != baseline]
    lines = []
    trials = sorted({r["cells"][baseline]["trials"] for r in rows if r["setting"] != "total" and r["cells"].get(baseline)})
    if trials:
        clears = [f"at {n}, 0/{n} against {k}/{n} is the smallest gap beyond the intervals" if k else
                  f"at {n}, no result separates from another" for n, k in zip(trials, map(smallest_clear_gap, trials))]
        lines.append(f"- Trials per setting: {', '.join(map(str, trials))}; " + "; ".join(clears) + ".")

    def gap(cell: dict, base: dict) -> str:
        return f"{100 * (cell['rate'] - base['rate']):+.0f} points ({cell['successes']}/{cell['trials']} vs " \
               f"{base['successes']}/{base['trials']})"

    for policy in policies:
        pairs = [(r["setting"], r["cells"].get(policy), r["cells"].get(baseline)) for r in rows]
        pairs = [(name, c, b) for name, c, b in pairs if c and b]
        total = next(((c, b) for name, c, b in pairs if name == "total"), None)
        settings = [(name, c, b) for name, c, b in pairs if name != "total"]
        if not total:
            lines.append(f"- **{policy}** vs {baseline}: no results to compare.")
            continue
        c, b = total
        text = f"- **{policy}** vs {baseline}: total {gap(c, b)}, " + \
            ("beyond the intervals" if _apart(c, b) else "within noise") + ". "
        beyond = [f"{name} {gap(c, b)}" for name, c, b in settings if _apart(c, b)]
        moved = [f"{name} {100 * (c['rate'] - b['rate']):+.0f}" for name, c, b in settings
                 if not _apart(c, b) and c["rate"] != b["rate"]]
        same = [name for name, c, b in settings if c["rate"] == b["rate"]]
        text += ("Beyond the intervals: " + "; ".join(beyond) + ". ") if beyond else "No setting beyond the intervals. "
        if moved:
            text += "Within noise: " + ", ".join(moved) + " points. "
        if same:
            text += "Unchanged: " + ", ".join(same) + "."
        lines.append(text.rstrip())
    return lines


def peer_budget_line(label: str, peer: dict) -> str:
    """A peer's training budget beside ours, from its peer.json (wp_data.examples.lerobot_peer)."""
    ours = peer["ours"]
    return (f"- **{label}** (a peer, not a pathway): `lerobot-train --policy.type={peer['policy_type']}` on the "
            f"same dataset, given the same wall-clock training budget as `{Path(ours['run']).name}` "
            f"({ours['seconds']:.0f} s): {peer['steps']} steps at batch {peer['batch_size']}"
            + (f" (capped by max_steps: {peer['steps_that_fit']} would fit)" if peer.get("capped_by_max_steps") else "")
            + f", {peer['steps_per_s']:.3g} steps/s (LeRobot's own update + data seconds, {peer['train_loop_s']:.0f} s "
            f"in its training loop; {peer['wall_s']:.0f} s with its startup), against ours {ours['steps']} "
            f"steps at {ours['steps_per_s']:.3g} steps/s.")


def _ablation_markdown(rows: list[dict], results: dict[str, dict | None], sim: str,
                       peers: dict[str, dict | None] | None = None) -> list[str]:
    policies = list(rows[0]["cells"]) if rows else []
    pathways = [p for p in policies if p not in (peers or {})]
    md = [f"## Pathway ablation: closed-loop success ({sim}), priors " + " / ".join(pathways)
          + (", and " + ", ".join(peers) if peers else ""), "",
          "The same shards, seed and trials for every policy; only `model.priors` differs; the WAM runs "
          "online for the three with priors. The paper "
          "(LIBERO-Plus total): " + ", ".join(f"{k} {v}" for k, v in PAPER_ABLATION.items()) + ".", "",
          "| setting | " + " | ".join(policies) + " | WAM / copy |", "|---" * (len(policies) + 2) + "|"]
    for r in rows:
        ratio = "-" if r["wam_ratio"] is None else f"{r['wam_ratio']:.2f}"
        md.append(f"| {r['setting']} | " + " | ".join(format_cell(r["cells"][p]) for p in policies) + f" | {ratio} |")
    md += ["", "Cells: success rate [95% Wilson interval] (successes/trials); total weighted by trials. "
           "WAM / copy: the WAM's held-out future-latent error on that axis over copying the current "
           "latent (below 1: it predicts something), from the table under Models.",
           "ID-to-OOD drop: " + ", ".join(f"{p} {_ood_drop(res)}" for p, res in results.items()) + "."]
    md += [peer_budget_line(label, peer) if peer else f"- **{label}** (a peer): no peer.json, its budget unknown."
           for label, peer in (peers or {}).items()]
    md += ["", "Read from the numbers:", ""]
    return md + ablation_reading(rows) + [""]


def _curves_png(out: Path, runs: dict[str, Path]) -> str | None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 3))
    drawn = False
    for name, folder in runs.items():
        path = Path(folder) / "metrics.jsonl"
        if not path.exists():
            continue
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        rows = [r for r in rows if "loss" in r]
        if rows:
            ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], label=name.replace("_", " "))
            drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("step"), ax.set_ylabel("flow-matching loss"), ax.set_yscale("log"), ax.legend()
    ax.set_title("policy training")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    (out / "training_curves.png").write_bytes(buf.getvalue())
    return base64.b64encode(buf.getvalue()).decode()


def write_summary(out: str | Path, stages: str | Path | None = None, truth: str | Path | None = None,
                  recordings_report: str | Path | None = None, ingest_report: str | Path | None = None,
                  dataset_report: str | Path | None = None, wam: str | Path | None = None,
                  runs: dict[str, Path] | None = None, evals: dict[str, Path | list[Path]] | None = None,
                  wam_axes: str | Path | list[str | Path] | None = None, title: str = "wp_data demo summary",
                  sim: str = "MuJoCo", ablation: dict[str, list[Path]] | None = None,
                  peers: dict[str, list[Path]] | None = None, peer_runs: dict[str, Path] | None = None) -> dict:
    """Write `summary.md`, `summary.html` (and `training_curves.png`) into `out` from the
    files named: the pipeline's stage records, the recorder's truth.json, the validation
    reports of the recordings and the dataset, ingest_report.json, a tiny WAM folder,
    policy run folders by name, evaluation folders by column label (one folder, or one per
    suite: the first suite's rows are its axes, the others' are named by suite) and the
    WAM's held-out error per perturbation axis (`wp_data.sim.evaluation.wam_check`), and the
    pathway ablation: evaluation folders by `model.priors` (`none` first, the baseline), read
    side by side with the WAM's error per axis, and `peers`: other policies' evaluation folders
    by column label (a LeRobot policy on the same trials), each with its training budget from
    `peer_runs` (LABEL: its peer.json, `wp_data.examples.lerobot_peer`). Missing files leave
    their part out; returns the table rows, the ablation's rows and reading, defects and stages."""
    out, runs, evals = Path(out), runs or {}, evals or {}
    if not out.is_dir():
        raise UserError(f"{out}: no such output folder")
    raw, ds_report = _load(recordings_report), _load(dataset_report)
    ingested, truth = _load(ingest_report), _load(truth)
    wam = _load(Path(wam) / "heldout.json") if wam else None
    train = {n: _load(Path(folder) / "eval.json") for n, folder in runs.items()}
    stages = _load(stages) or []
    rows, results = _eval_rows(evals)
    defects = _defects_found(truth, raw)
    wam_errors = [w for w in map(_load, wam_axes if isinstance(wam_axes, list) else [wam_axes]) if w]
    md = [f"# {title}", "",
          f"Output folder: `{out}`. Stages: " + ", ".join(f"{s['stage']} ({s['status']})" for s in stages), ""]
    if evals:
        md += [f"## Closed-loop success ({sim}, WAM online)", "",
               "| axis | " + " | ".join(evals) + " |", "|---" * (len(evals) + 1) + "|"]
        md += [f"| {r['axis']} | " + " | ".join(format_cell(r[label]) for label in evals) + " |" for r in rows]
        md += ["", "ID-to-OOD drop: " + ", ".join(f"{label} {_ood_drop(res)}" for label, res in results.items()) + ".",
               "Cells: success rate [95% Wilson interval] (successes/trials); total weighted by trials.", ""]
    columns = {**(ablation or {}), **(peers or {})}
    ablated = ablation_rows(columns, wam_errors) if ablation else []
    if ablated:
        peer_info = {label: _load((peer_runs or {}).get(label)) for label in peers or {}}
        md += _ablation_markdown(ablated, _eval_rows(columns)[1], sim, peer_info)
    md += ["## Validation", ""]
    for name, rep in (("raw recordings", raw), ("dataset", ds_report)):
        if rep:
            failed = [f"{c['id']} ({c['findings']})" for c in rep["checks"] if c["status"] == "fail"]
            md.append(f"- {name}: score {rep['score']:.0f}, {rep['counts']}; failing checks: "
                      + (", ".join(failed) or "none"))
    if defects:
        md += ["", "| injected defect | expected checks | reported |", "|---|---|---|"]
        md += [f"| {d['defect']} | {', '.join(d['expected'])} | {', '.join(d['found']) or 'NOT FOUND'} |"
               for d in defects]
    if ingested:
        md += ["", f"- ingest: {ingested['totals']['episodes_written']} episodes written, "
                   f"{ingested['totals']['episodes_quarantined']} quarantined"]
        md += [f"  - quarantined: {q['reason']}" for q in ingested["quarantined"]]
    md += ["", "## Models", ""]
    if wam and "heldout" in wam:
        h = wam["heldout"]
        md.append(f"- tiny WAM ({wam.get('steps')} steps, {wam.get('train_frames')} training frames), "
                  f"held-out {h.get('frames')} frames: future-latent MSE {h['future_latent_mse']:.4g} vs "
                  f"{h['future_latent_mse_copy_current']:.4g} copying the current latent; trajectory MSE "
                  f"{h['trajectory_mse']:.4g} vs {h['trajectory_mse_mean_chunk']:.4g} for the mean chunk")
    for by_axis in wam_errors:
        from wp_data.sim.evaluation.wam_check import format_table
        where = (f"LIBERO-Plus category ({by_axis['suite']}, {by_axis['per_category']} tasks each"
                 if by_axis.get("benchmark") == "libero-plus" else f"perturbation axis ({by_axis['suite']}")
        md += ["", f"WAM held-out error per {where}, expert episodes from init states "
                   f"{by_axis['first_init']}+, every {by_axis['stride']}th frame vs the frame "
                   f"{by_axis['horizon']} steps on; WAM / copy near 1: it predicts no better than \"nothing "
                   f"changes\", so its priors carry little there):", ""]
        md += format_table(by_axis) + [""]
    for name, res in train.items():
        if res:
            md.append(f"- policy `{name}` held-out action MSE: " + ", ".join(
                f"{k} {v:.4g}" for k, v in res.items() if "mse" in k and isinstance(v, (int, float))))
    curves = _curves_png(out, runs)
    if curves:
        md += ["", "![training curves](training_curves.png)"]
    text = "\n".join(md) + "\n"
    (out / "summary.md").write_text(text)
    body = _markdown_to_html(text, curves)
    (out / "summary.html").write_text(f"<!doctype html><meta charset=utf-8><title>wp_data demo</title>"
                                      f"<style>body{{font-family:sans-serif;max-width:960px;margin:2em auto}}"
                                      f"table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:4px 8px}}"
                                      f"</style>{body}")
    return {"rows": rows, "ablation": ablated, "reading": ablation_reading(ablated) if ablated else [],
            "defects": defects, "stages": stages, "markdown": out / "summary.md",
            "validation": {"raw": raw, "dataset": ds_report}}


def _markdown_to_html(text: str, curves_b64: str | None) -> str:
    """Just enough Markdown (headings, lists, tables, image) for our own summary."""
    parts, table = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            if not set(line) <= set("|-"):
                table.append([html.escape(c.strip()) for c in line.strip("|").split("|")])
            continue
        if table:
            head, *rest = table
            parts.append("<table><tr>" + "".join(f"<th>{c}</th>" for c in head) + "</tr>" + "".join(
                "<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rest) + "</table>")
            table = []
        if line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            parts.append(f"<h{level}>{html.escape(line.lstrip('# '))}</h{level}>")
        elif line.startswith("!["):
            if curves_b64:
                parts.append(f'<img alt="training curves" src="data:image/png;base64,{curves_b64}">')
        elif line.strip().startswith("- "):
            parts.append(f"<li>{html.escape(line.strip()[2:])}</li>")
        elif line.strip():
            parts.append(f"<p>{html.escape(line)}</p>")
    return "\n".join(parts)
