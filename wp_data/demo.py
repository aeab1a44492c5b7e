"""`wp-data demo`, `wp-data summarize` and `wp-data probe`: the closed loop and its checks.

The demo is `pipelines/demo.yaml` run by the pipeline runner (`--quick` picks its `quick`
preset): record scripted MuJoCo demos as MCAP with known defects -> validate the raw
recordings -> ingest (a truncated recording is quarantined) -> validate the dataset ->
train the tiny WAM on a broader, randomised corpus -> precompute the prior cache -> build
shards -> train the policy with and without priors -> evaluate both online in MuJoCo on
every perturbation axis -> `summary.md` / `summary.html`.
"""
from __future__ import annotations

import base64
import html
import io
import json
import time
from pathlib import Path

from wp_data.errors import UserError

DEMO_PIPELINE = Path(__file__).resolve().parents[1] / "pipelines" / "demo.yaml"


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def _defects_found(truth: dict | None, report: dict | None) -> list[dict]:
    """Each defect the recorder injected, and whether raw validation reported it."""
    if not truth or not report:
        return []
    expected = {"camera_lag_ms": ["CLOCK_OFFSET", "CAMERA_SKEW"], "drop_rate": ["FRAME_DROP"],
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


def _eval_rows(out: Path) -> tuple[list[dict], dict]:
    runs = {"with priors": _load(out / "eval" / "priors" / "results.json"),
            "without priors": _load(out / "eval" / "no_priors" / "results.json")}
    axes = []
    for res in runs.values():
        for a in (res or {}).get("by_axis", {}):
            if a not in axes:
                axes.append(a)
    axes.sort(key=lambda a: (a != "none", a))
    rows = []
    for axis in axes + ["total"]:
        row = {"axis": "ID (none)" if axis == "none" else axis}
        for name, res in runs.items():
            cell = None if res is None else (res["total"] if axis == "total" else res["by_axis"].get(axis))
            row[name] = cell
        rows.append(row)
    return rows, runs


def _fmt(cell: dict | None) -> str:
    if not cell:
        return "-"
    lo, hi = cell["ci95"]
    return f"{100 * cell['rate']:.0f}% [{100 * lo:.0f}-{100 * hi:.0f}] ({cell['successes']}/{cell['trials']})"


def _ood_drop(res: dict | None) -> str:
    if not res or "none" not in res["by_axis"]:
        return "-"
    ood = [c for a, c in res["by_axis"].items() if a != "none"]
    if not ood:
        return "-"
    ood_rate = sum(c["successes"] for c in ood) / max(sum(c["trials"] for c in ood), 1)
    id_rate = res["by_axis"]["none"]["rate"]
    return f"{100 * (id_rate - ood_rate):.0f} points ({100 * id_rate:.0f}% ID, {100 * ood_rate:.0f}% OOD)"


def _curves_png(out: Path) -> str | None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 3))
    drawn = False
    for name in ("priors", "no_priors"):
        path = out / "runs" / name / "metrics.jsonl"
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


def summarize(out: str | Path) -> dict:
    """Write `summary.md` and `summary.html` from a demo/pipeline output folder."""
    out = Path(out)
    if not out.is_dir():
        raise UserError(f"{out}: no such output folder")
    raw = _load(out / "validation" / "recordings.json")
    ds_report = _load(out / "validation" / "dataset.json")
    ingest_report = _load(out / "dataset" / "ingest_report.json")
    truth = _load(out / "recordings" / "truth.json")
    wam = _load(out / "wam" / "heldout.json")
    train = {n: _load(out / "runs" / n / "eval.json") for n in ("priors", "no_priors")}
    stages = _load(out / ".pipeline" / "last_run.json") or []
    rows, runs = _eval_rows(out)
    defects = _defects_found(truth, raw)
    md = ["# wp_data demo summary", "",
          f"Output folder: `{out}`. Stages: " + ", ".join(f"{s['stage']} ({s['status']})" for s in stages), ""]
    md += ["## Closed-loop success (MuJoCo, WAM online)", "",
           "| axis | with priors | without priors |", "|---|---|---|"]
    md += [f"| {r['axis']} | {_fmt(r['with priors'])} | {_fmt(r['without priors'])} |" for r in rows]
    md += ["", f"ID-to-OOD drop: with priors {_ood_drop(runs['with priors'])}, "
               f"without priors {_ood_drop(runs['without priors'])}.",
           "Cells: success rate [95% Wilson interval] (successes/trials); total weighted by trials.", ""]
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
    if ingest_report:
        md += ["", f"- ingest: {ingest_report['totals']['episodes_written']} episodes written, "
                   f"{ingest_report['totals']['episodes_quarantined']} quarantined"]
        md += [f"  - quarantined: {q['reason']}" for q in ingest_report["quarantined"]]
    md += ["", "## Models", ""]
    if wam and "heldout" in wam:
        h = wam["heldout"]
        md.append(f"- tiny WAM ({wam.get('steps')} steps, {wam.get('train_frames')} training frames), "
                  f"held-out {h.get('frames')} frames: future-latent MSE {h['future_latent_mse']:.4g} vs "
                  f"{h['future_latent_mse_copy_current']:.4g} copying the current latent; trajectory MSE "
                  f"{h['trajectory_mse']:.4g} vs {h['trajectory_mse_mean_chunk']:.4g} for the mean chunk")
    for name, res in train.items():
        if res:
            md.append(f"- policy `{name}` held-out action MSE: " + ", ".join(
                f"{k} {v:.4g}" for k, v in res.items() if "mse" in k and isinstance(v, (int, float))))
    curves = _curves_png(out)
    if curves:
        md += ["", "![training curves](training_curves.png)"]
    text = "\n".join(md) + "\n"
    (out / "summary.md").write_text(text)
    body = _markdown_to_html(text, curves)
    (out / "summary.html").write_text(f"<!doctype html><meta charset=utf-8><title>wp_data demo</title>"
                                      f"<style>body{{font-family:sans-serif;max-width:960px;margin:2em auto}}"
                                      f"table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:4px 8px}}"
                                      f"</style>{body}")
    return {"rows": rows, "defects": defects, "stages": stages, "validation": {"raw": raw, "dataset": ds_report}}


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


def _cmd_demo(args) -> int:
    from wp_data.pipeline import run_pipeline
    start = time.perf_counter()
    run_pipeline(DEMO_PIPELINE, out=args.out, preset="quick" if args.quick else None, force=args.force)
    summary = summarize(args.out)
    print((Path(args.out) / "summary.md").read_text())
    print(f"demo finished in {time.perf_counter() - start:.0f} s; open {args.out}/summary.html")
    return 0 if summary["rows"] else 1


def _cmd_summarize(args) -> int:
    summarize(args.out)
    print(f"wrote {args.out}/summary.md and {args.out}/summary.html")
    return 0


def _timed(fn):
    start = time.perf_counter()
    value = fn()
    return value, 1000 * (time.perf_counter() - start)


def probe(wam: str | None = None, policy: str | None = None, sim: str | None = None,
          image_size: int = 64) -> list[dict]:
    """Check the serving layers one at a time: WAM, policy, simulator. Returns result rows."""
    import numpy as np
    rows = []

    def check(layer: str, fn) -> None:
        try:
            detail, ms = _timed(fn)
            rows.append({"layer": layer, "ok": True, "ms": round(ms, 1), "detail": detail})
        except Exception as e:  # a probe reports, it does not crash
            rows.append({"layer": layer, "ok": False, "ms": None, "detail": f"{type(e).__name__}: {e}"})

    obs = {"agentview": np.zeros((image_size, image_size, 3), np.uint8),
           "wrist": np.zeros((image_size, image_size, 3), np.uint8),
           "state": np.zeros(8, np.float32), "instruction": "lift the red cube"}
    if sim:
        def sim_check():
            from wp_data.sim.tasks import SimTask
            task = SimTask(sim, image_size=image_size)
            try:
                o = task.reset(seed=0)
            finally:
                task.close()
            obs.update({k: o[k] for k in ("agentview", "wrist", "state", "instruction") if k in o})
            return {k: list(np.shape(v)) if not isinstance(v, str) else v for k, v in o.items()}
        check(f"sim {sim}", sim_check)
    if wam:
        def wam_check():   # the live observation through the same WAM input transform as eval
            from wp_data.wam.live import LivePriors
            from wp_data.wam.source import open_wam
            with open_wam(wam, batch_size=1) as model:
                spec = model.spec
                out = LivePriors(model, state_dim=len(obs["state"]))(obs)
            return {"latents": list(out.latents.shape), "trajectory": list(out.trajectory.shape),
                    "declared": {"latent_shape": spec.latent_shape, "horizon": spec.horizon}}
        check(f"wam {wam}", wam_check)
    if policy:
        def policy_check():
            from wp_data.sim.policies import make_policy
            p = make_policy(policy, wam=wam)
            p.reset()
            chunk = np.asarray(p.act(obs))
            if chunk.ndim != 2 or not np.isfinite(chunk).all():
                raise UserError(f"policy answered {chunk.shape} (expected [K, A], finite)")
            return {"chunk": list(chunk.shape)}
        check(f"policy {policy}", policy_check)
    return rows


def _cmd_probe(args) -> int:
    if not (args.wam or args.policy or args.sim):
        raise UserError("probe: give at least one of --wam, --policy, --sim")
    rows = probe(args.wam, args.policy, args.sim, args.image_size)
    print(f"{'layer':<40}{'ok':<6}{'ms':>9}  detail")
    for r in rows:
        ms = f"{r['ms']:.1f}" if r["ms"] is not None else "-"
        print(f"{r['layer'][:39]:<40}{'PASS' if r['ok'] else 'FAIL':<6}{ms:>9}  {r['detail']}")
    return 0 if all(r["ok"] for r in rows) else 1


def register(cli) -> None:
    p = cli.add("demo", _cmd_demo, "the main job end to end on embedded data (MuJoCo demos -> eval table)")
    p.add_argument("--quick", action="store_true", help="a smoke run for CI (minutes)")
    p.add_argument("--out", default="demo_out")
    p.add_argument("--force", action="store_true", help="rerun every stage")
    p = cli.add("summarize", _cmd_summarize, "write summary.md/.html for a demo or pipeline output folder")
    p.add_argument("out")
    p = cli.add("probe", _cmd_probe, "check the WAM server, the policy server and the simulator one at a time")
    p.add_argument("--wam", help="WAM_DIR or ws://host:port")
    p.add_argument("--policy", help="run folder, ws://host:port, expert, zero or random")
    p.add_argument("--sim", help="task name, e.g. lift")
    p.add_argument("--image-size", type=int, default=64)
