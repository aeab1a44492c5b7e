"""`wp-data validate TARGET`: the thin shell over `wp_data.validate.validate`."""
from __future__ import annotations

import sys


def register(cli) -> None:
    p = cli.add("validate", handle, "Check a LeRobot dataset or raw recordings; write "
                "report.json / report.html. Exit 0 ok, 1 findings at --fail-on, 2 unreadable.")
    p.add_argument("target", help="LeRobot dataset folder, .mcap, .bag or ROS 2 bag folder")
    p.add_argument("--profile", help="recording profile YAML (topics, conventions, validate: "
                   "thresholds per check ID)")
    p.add_argument("--json", dest="json_out", help="write report.json here")
    p.add_argument("--html", dest="html_out", help="write the self-contained report.html here")
    p.add_argument("--fail-on", choices=["error", "warning"], default="error",
                   help="exit 1 when a finding reaches this severity (default error)")
    p.add_argument("--horizon", type=int, default=None, help="action chunk horizon K (default 10)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


# about what a report needs on disk (report.html embeds plots and thumbnails)
REPORT_BYTES = {"json_out": 2 << 20, "html_out": 16 << 20}


def handle(args) -> int:
    from pathlib import Path

    from wp_data.errors import UserError
    from wp_data.outputs import check_writable
    from wp_data.profile import load_profile
    from wp_data.validate import validate
    from wp_data.validate.report import reaches, write_json

    if args.horizon is not None and args.horizon < 1:
        raise UserError(f"--horizon must be >= 1, got {args.horizon}")
    profile = load_profile(args.profile) if args.profile else None
    for name, need in REPORT_BYTES.items():   # a read-only or full disk fails now, not after the work
        if getattr(args, name):
            check_writable(Path(getattr(args, name)).resolve().parent, need)
    result = validate(args.target, profile, args.horizon, progress=not args.no_progress)
    if args.json_out:
        write_json(result.report, args.json_out)
    if args.html_out:
        from wp_data.validate.html import write_html
        write_html(result, args.html_out)
    print(summary_table(result.report))
    return 1 if reaches(result.report, args.fail_on) else 0


def summary_table(report) -> str:
    rows = [f"{report.target}: {report.kind} {report.version}, {report.episodes} episodes, "
            f"{report.frames} frames, score {report.score:.1f}, "
            f"{report.counts['error']} error(s), {report.counts['warning']} warning(s)"]
    for c in report.checks:
        if c.findings:
            eps = ", ".join(c.episodes[:8]) + (" ..." if len(c.episodes) > 8 else "")
            rows.append(f"  {c.severity:<7} {c.id:<24} {c.findings:>5}  {eps}")
    return "\n".join(rows)


if __name__ == "__main__":
    from wp_data.cli import main
    sys.exit(main(["validate", *sys.argv[1:]]))
