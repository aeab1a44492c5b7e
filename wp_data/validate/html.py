"""report.html: one self-contained page (inline CSS, PNG plots as base64) that opens offline.

A summary table first, then per check family the plots a person would rather look at
than read (skew histograms, gap timelines, gripper traces, action distributions, episode
lengths, thumbnails of bad frames) next to that family's findings.
"""
from __future__ import annotations

import base64
import io
from html import escape
from pathlib import Path

import numpy as np

from wp_data.core.outputs import write_text

MAX_ROWS = 50        # findings listed per check (report.json has them all)

_CSS = """
body{font-family:system-ui,sans-serif;margin:24px;color:#222;max-width:1150px}
h1{font-size:22px;margin-bottom:4px} h2{font-size:18px;margin-top:28px;border-bottom:1px solid #ccc}
h3{font-size:15px;margin:16px 0 6px} .meta{color:#555;margin-bottom:12px}
table{border-collapse:collapse;font-size:13px;margin:6px 0} td,th{border:1px solid #ddd;padding:3px 7px}
th{background:#f3f3f3;text-align:left} .error{color:#b00020;font-weight:600}
.warning{color:#a66300;font-weight:600} .info{color:#555} .pass{color:#1b7f2a} .skipped{color:#999} .not-judged{color:#a66300}
.score{font-size:28px;font-weight:700} img.plot{max-width:100%;border:1px solid #eee;margin:4px 0}
.thumbs{display:flex;flex-wrap:wrap;gap:10px} .thumbs figure{margin:0;font-size:11px;width:160px}
.thumbs img{width:150px;image-rendering:pixelated;border:1px solid #ccc}
"""

_FAMILIES = [
    ("Camera sync and timing", ("CAMERA_SKEW", "CAMERA_LATENCY", "CLOCK_OFFSET", "FRAME_DROP", "FRAME_DUPLICATE",
                                "TIMESTAMP_NON_MONOTONIC", "FPS_MISMATCH", "SAMPLE_AGE")),
    ("Gripper", ("GRIPPER_RANGE", "GRIPPER_POLARITY", "GRIPPER_INERT", "GRIPPER_CHATTER",
                 "GRIPPER_LAG", "GRIPPER_NOT_NORMALIZED")),
    ("Actions and chunks", ("CHUNK_SHORT_EPISODE", "CHUNK_PADDING", "ACTION_DIM_MISMATCH",
                            "ACTION_NAN", "ACTION_RANGE", "ROTATION_WRAP",
                            "ACTION_STATE_DIVERGENCE", "ACTION_DELTA_ABSOLUTE")),
    ("Episodes and labels", ("SHORT_EPISODE", "DURATION_OUTLIER", "NOOP_STEPS", "IDLE_HEAD_TAIL",
                             "MISSING_TASK", "TASK_IMBALANCE", "RESET_STATE_SPREAD")),
    ("Images, video and statistics", ("DEGENERATE_IMAGE", "FROZEN_CAMERA", "VIDEO_LENGTH_MISMATCH",
                                      "DECODE_ERROR", "CONSTANT_DIM", "STATS_MISMATCH")),
]


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt
    plt.close(fig)
    return f'<img class="plot" src="data:image/png;base64,{base64.b64encode(buf.getvalue()).decode()}">'


def _hist(ax, values, bins: int, color: str) -> None:
    """A histogram that a constant series cannot break: float32 values a few ulps apart (two
    cameras at a constant skew) leave numpy no room for `bins` finite bins, so such a series
    gets one bin around its value."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if len(v) and np.ptp(v) <= 1e-6 * max(1.0, float(np.abs(v).max())):
        mid = float(np.median(v))
        ax.hist(v, bins=1, range=(mid - 0.5, mid + 0.5), color=color)
    else:
        ax.hist(v, bins=bins, color=color)


def _plots(family: str, ev) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out = []
    if family.startswith("Camera") and ev.skew_ms:
        fig, axes = plt.subplots(1, len(ev.skew_ms), figsize=(5 * len(ev.skew_ms), 3), squeeze=False,
                                 constrained_layout=True)
        for ax, (pair, skew) in zip(axes[0], ev.skew_ms.items()):
            _hist(ax, skew, 50, "#4477aa")
            ax.set_title(f"skew {pair}", fontsize=9)
            ax.set_xlabel("ms")
        out.append(_png(fig))
    if family.startswith("Camera") and ev.gaps:
        fig, axes = plt.subplots(len(ev.gaps), 1, figsize=(11, 1.8 * len(ev.gaps)), squeeze=False,
                                 constrained_layout=True)
        for ax, (name, (t, dt, limit)) in zip(axes[:, 0], ev.gaps.items()):
            ax.plot(t, dt, lw=0.8, color="#4477aa")
            ax.axhline(limit, color="#cc3311", lw=0.8, ls="--")
            ax.set_ylabel("gap ms", fontsize=8)
            ax.set_title(name, fontsize=9, loc="left")
        axes[-1, 0].set_xlabel("s from recording start")
        out.append(_png(fig))
    if family == "Gripper" and ev.gripper:
        fig, axes = plt.subplots(len(ev.gripper), 1, figsize=(11, 1.9 * len(ev.gripper)), squeeze=False,
                                 constrained_layout=True)
        for ax, (ep, fps, cmd, state, flagged) in zip(axes[:, 0], ev.gripper):
            t = np.arange(len(cmd)) / fps
            ax.step(t, cmd, where="post", label="command (closed=1)", color="#cc3311")
            ax.plot(t, state, label="state (closed=1)", color="#4477aa")
            ax.set_title(f"episode {ep}" + ("  (flagged)" if flagged else ""), fontsize=9, loc="left")
            ax.legend(fontsize=7, loc="upper left")
        axes[-1, 0].set_xlabel("s")
        out.append(_png(fig))
    if family.startswith("Actions") and ev.actions:
        act = np.concatenate(ev.actions)
        n = act.shape[1]
        fig, axes = plt.subplots(1, n, figsize=(min(2.2 * n, 15), 2.2), squeeze=False,
                                 constrained_layout=True)
        names = ev.action_names if ev.action_names and len(ev.action_names) == n else [
            f"dim {i}" for i in range(n)]
        for i, ax in enumerate(axes[0]):
            _hist(ax, act[:, i], 40, "#228833")
            ax.set_title(str(names[i]), fontsize=8)
            ax.tick_params(labelsize=6)
        out.append(_png(fig))
    if family.startswith("Episodes") and ev.lengths:
        fig, ax = plt.subplots(figsize=(6, 2.6), constrained_layout=True)
        _hist(ax, ev.lengths, min(40, max(5, len(ev.lengths))), "#aa3377")
        ax.set_xlabel("episode length (frames)")
        ax.set_ylabel("episodes")
        out.append(_png(fig))
    if family.startswith("Images") and ev.thumbs:
        figs = "".join(f'<figure><img src="data:image/png;base64,{base64.b64encode(png).decode()}">'
                       f"<figcaption>{escape(cap)}</figcaption></figure>" for cap, png in ev.thumbs)
        out.append(f'<div class="thumbs">{figs}</div>')
    return out


def _where(f) -> str:
    parts = []
    if f.frame_start is not None:
        parts.append(f"frames {f.frame_start}-{f.frame_end}")
    if f.t_start_s is not None:
        parts.append(f"t {f.t_start_s:.3f}-{f.t_end_s:.3f} s")
    return ", ".join(parts)


def _findings_table(findings) -> str:
    rows = "".join(
        f"<tr><td class='{f.severity}'>{f.severity}</td><td>{escape(f.episode or '-')}</td>"
        f"<td>{escape(f.stream or '-')}</td><td>{_where(f)}</td>"
        f"<td>{'' if f.value is None else f'{f.value:g}'}</td>"
        f"<td>{'' if f.threshold is None else f'{f.threshold:g}'}</td><td>{escape(f.message)}</td></tr>"
        for f in findings[:MAX_ROWS])
    more = (f"<p>{len(findings) - MAX_ROWS} more in report.json</p>" if len(findings) > MAX_ROWS else "")
    return ("<table><tr><th>severity</th><th>episode</th><th>stream</th><th>where</th><th>value</th>"
            f"<th>threshold</th><th>message</th></tr>{rows}</table>{more}")


_ORDER = {"fail": 0, "not judged": 1, "pass": 2, "skipped": 3}


def _not_judged(c) -> str:
    """The streams a check could not judge, with the reason, under its summary row."""
    return "".join(f"<div class='not-judged'>{escape(s)}: not judged ({escape(why)})</div>"
                   for s, why in c.not_judged.items())


def render(result) -> str:
    r, ev = result.report, result.evidence
    checks = sorted(r.checks, key=lambda c: _ORDER[c.status])        # failing checks first
    summary = "".join(
        f"<tr><td><a href='#{c.id}'>{c.id}</a></td><td>{escape(c.title)}</td>"
        f"<td class='{c.severity}'>{c.severity}</td><td class='{c.status.replace(" ", "-")}'>{c.status}</td>"
        f"<td>{c.findings}</td><td>{escape(', '.join(c.episodes[:10]))}"
        f"{' ...' if len(c.episodes) > 10 else ''}{_not_judged(c)}</td></tr>" for c in checks)
    body = [f"<h1>Validation report: {escape(Path(r.target).name)}</h1>",
            f"<div class='meta'>{escape(r.target)} &middot; {r.kind} {escape(r.version)} &middot; "
            f"{r.episodes} episodes, {r.frames} frames &middot; fps {r.fps} &middot; horizon {r.horizon}</div>",
            f"<div><span class='score'>{r.score:.1f}</span> / 100 &nbsp; "
            f"<span class='error'>{r.counts['error']} errors</span> &nbsp; "
            f"<span class='warning'>{r.counts['warning']} warnings</span></div>",
            "<h2>Summary</h2><table><tr><th>check</th><th>what</th><th>severity</th><th>status</th>"
            f"<th>findings</th><th>episodes</th></tr>{summary}</table>"]
    if r.notes:
        body.append("<ul>" + "".join(f"<li>{escape(n)}</li>" for n in r.notes) + "</ul>")
    by_check: dict[str, list] = {}
    for f in r.findings:
        by_check.setdefault(f.check, []).append(f)
    for family, ids in _FAMILIES:
        plots = _plots(family, ev)
        if not plots and not any(cid in by_check for cid in ids):
            continue
        body.append(f"<h2>{family}</h2>")
        body += plots
        for cid in ids:
            if cid in by_check:
                body.append(f"<h3 id='{cid}'>{cid} ({len(by_check[cid])})</h3>")
                body.append(_findings_table(by_check[cid]))
    return ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>wp-data validate: "
            f"{escape(Path(r.target).name)}</title><style>{_CSS}</style></head><body>"
            + "\n".join(body) + "</body></html>\n")


def write_html(result, path: str | Path) -> None:
    write_text(path, render(result))
