"""`wp-data validate TARGET`: the thin shell over `wp_data.validate.run.validate_to_files`."""
from __future__ import annotations

from wp_data.cli import engine, output_path, ranges


def register(cli) -> None:
    p = cli.add("validate", handle, "Check a LeRobot dataset or raw recordings; write "
                "report.json / report.html. Exit 0 ok, 1 findings at --fail-on, 2 unreadable.")
    p.add_argument("target", help="LeRobot dataset folder, .mcap, .bag or ROS 2 bag folder")
    p.add_argument("--profile", help="recording profile YAML (topics, conventions, validate: "
                   "thresholds per check ID)")
    p.add_argument("--json", dest="json_out", type=output_path, help="write report.json here")
    p.add_argument("--html", dest="html_out", type=output_path, help="write the self-contained report.html here")
    p.add_argument("--fail-on", choices=["error", "warning"], default="error",
                   help="exit 1 when a finding reaches this severity (default error)")
    p.add_argument("--horizon", type=ranges.horizon, default=None,
                   help="action chunk horizon K for the chunk checks (default: --recipe's data.horizon, else 10)")
    p.add_argument("--recipe", help="take K from this training recipe (e.g. train/tiny_cpu.yaml: K=8)")
    p.add_argument("--baseline", metavar="OLD_REPORT_JSON",
                   help="a previous run's report.json: DRIFT names the features whose statistics moved")
    p.add_argument("--sample", type=ranges.positive_int, metavar="N",
                   help="validate a seeded random subset of N episodes (recording files for a folder)")
    p.add_argument("--seed", type=ranges.seed, default=0, help="the --sample seed (default 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    engine.add_flags(p, engine="ray: episodes (recording files) checked in parallel on a Ray cluster "
                               "(RAY_ADDRESS), else on a local Ray")


def handle(args) -> int:
    from wp_data.validate.report import reaches
    from wp_data.validate.run import validate_to_files

    horizon = args.horizon
    if horizon is None and args.recipe:
        from wp_data.train.recipe import load_recipe
        horizon = load_recipe(args.recipe).data.horizon
    result = validate_to_files(args.target, profile=args.profile, json=args.json_out, html=args.html_out,
                               horizon=horizon, progress=not args.no_progress, sample=args.sample,
                               seed=args.seed, baseline=args.baseline, executor=engine.executor(args))
    print(summary_table(result.report))
    return 1 if reaches(result.report, args.fail_on) else 0


SHOWN_PER_CHECK = 3     # messages printed per check; report.json has them all


def summary_table(report) -> str:
    rows = [f"{report.target}: {report.kind} {report.version}, {report.episodes} episodes, "
            f"{report.frames} frames, score {report.score:.1f}, "
            f"{report.counts['error']} error(s), {report.counts['warning']} warning(s)"]
    if report.sample:
        rows[0] += f" (sample of {report.sample.episodes}/{report.sample.of}, seed {report.sample.seed})"
    for c in report.checks:
        unjudged = list(c.not_judged.items())
        for stream, why in unjudged[:SHOWN_PER_CHECK]:     # never a silent pass
            rows.append(f"  not judged {c.id:<21} {stream}: {why}")
        if len(unjudged) > SHOWN_PER_CHECK:
            rows.append(f"      ... and {len(unjudged) - SHOWN_PER_CHECK} more not judged (report.json)")
        if c.findings:
            eps = ", ".join(c.episodes[:8]) + (" ..." if len(c.episodes) > 8 else "")
            rows.append(f"  {c.severity:<7} {c.id:<24} {c.findings:>5}  {eps}")
            mine = [f for f in report.findings if f.check == c.id]
            for f in mine[:SHOWN_PER_CHECK]:
                where = f.episode or (f.stream if c.scope == "raw" else None)
                rows.append(f"      {where + ': ' if where else ''}{f.message}")
            if len(mine) > SHOWN_PER_CHECK:
                rows.append(f"      ... and {len(mine) - SHOWN_PER_CHECK} more (report.json)")
    return "\n".join(rows)

