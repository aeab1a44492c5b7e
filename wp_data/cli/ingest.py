"""`wp-data ingest` and `wp-data inspect`: recordings, LIBERO and LeRobot sets in."""
from __future__ import annotations

import json
import sys

from wp_data.cli import output_path
from wp_data.cli import engine, ranges


def _ingest(args) -> int:
    from pathlib import Path
    from wp_data.ingest.run import grouped_reasons, ingest
    from wp_data.core.outputs import own_output
    if own_output(Path(args.out), "ingest"):
        print(f"{args.out}: replacing the dataset an earlier ingest wrote there", file=sys.stderr)
    report = ingest(args.sources, args.out, args.profile, repo_id=args.repo_id,
                    strict=args.strict, use_videos=False if args.images else None,
                    segment_size=args.segment_size, overwrite=args.overwrite,
                    encoder={"vcodec": args.vcodec, "preset": args.preset, "crf": args.crf, "g": args.gop},
                    executor=engine.executor(args))
    t = report["totals"]
    print(f"wrote {t['episodes_written']} episodes, {t['frames_written']} frames to {report['out']}"
          f" ({t['episodes_quarantined']} quarantined; see ingest_report.json)")
    for line in grouped_reasons(report["quarantined"]):
        print(f"  quarantined: {line}", file=sys.stderr)
    for line in report.get("warnings", []):
        print(f"  warning: {line}", file=sys.stderr)
    for ep in report["episodes"]:
        for line in ep.get("repairs", []):
            print(f"  repaired {ep['source']}#{ep['source_episode']}: {line}", file=sys.stderr)
    return 0


def _inspect(args) -> int:
    from wp_data.ingest.recording_report import inspect_recording, print_report
    from wp_data.ingest.starter_profile import write_starter_profile
    from wp_data.core.outputs import check_file_output
    if args.write_profile:   # never the recording itself or inside it; a user's file only with --overwrite
        check_file_output(args.write_profile, "inspect", inputs=[args.src], overwrite=args.overwrite)
    report = inspect_recording(args.src, progress=not args.json)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print_report(report)
    for f in report["findings"]:   # never silent, also beside --json
        print(f"warning: {f['check']}: {f['topic'] or report['file']}: {f['message']}", file=sys.stderr)
    if args.write_profile:
        out = write_starter_profile(report, args.write_profile, args.action_topic, args.gripper_topic,
                                    overwrite=args.overwrite)
        print(f"wrote starter profile {out}", file=sys.stderr)
    return 0


def register(cli) -> None:
    p = cli.add("ingest", _ingest, "ingest recordings, LIBERO HDF5 or LeRobot datasets into LeRobot v3.0")
    p.add_argument("sources", nargs="+", metavar="SRC", help="files, folders or globs")
    p.add_argument("--profile", help="profile YAML (optional for LeRobot sources: pass-through)")
    p.add_argument("--out", required=True, type=output_path, help="output dataset folder")
    p.add_argument("--repo-id", default="local/dataset")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out that is not an earlier ingest's output (never an input)")
    p.add_argument("--strict", action="store_true", help="exit 2 on any quarantined episode, write nothing")
    p.add_argument("--images", action="store_true", help="store image features as images, not video")
    p.add_argument("--segment-size", type=ranges.positive_int, default=None,
                   help="episodes per staged segment, the unit of parallelism and resume "
                        "(default: about an eighth of the episodes, at most 16)")
    engine.add_flags(p, workers="segments of episodes in parallel (processes)",
                     engine="ray: segments in parallel on a Ray cluster (RAY_ADDRESS), else on a local Ray")
    v = p.add_argument_group("video encoder (defaults: LeRobot's, libsvtav1 preset 12 crf 30 gop 2)")
    v.add_argument("--vcodec", choices=["libsvtav1", "h264", "hevc"], help="video codec")
    v.add_argument("--preset", type=ranges.encoder_preset, help="speed preset: 0-13 for libsvtav1, ultrafast..veryslow for h264/hevc")
    v.add_argument("--crf", type=ranges.crf, help="quality: lower is better and larger")
    v.add_argument("--gop", type=ranges.gop, help="keyframe interval in frames (small: fast random access)")

    p = cli.add("inspect", _inspect, "show a recording's topics, types, rates, time span and clock offsets")
    p.add_argument("src", help="an .mcap file, a ROS 1 .bag or a ROS 2 bag folder")
    p.add_argument("--write-profile", metavar="FILE", type=output_path, help="also write a starter recording profile (YAML)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --write-profile file")
    p.add_argument("--action-topic", help="take actions from this command topic (default: state deltas)")
    p.add_argument("--gripper-topic", help="with --action-topic: the gripper command topic")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
