"""`wp-data sim record`, `wp-data eval`, `wp-data serve policy`: thin shells over wp_data.sim."""
from __future__ import annotations

import argparse
from pathlib import Path

from wp_data.cli import engine, output_path, ranges
from wp_data.core.errors import UserError


def _lag_example(cameras) -> str:
    """`--camera-lag-ms` per camera, over the sim robot's own camera names."""
    return ",".join(f"{c}={ms}" for c, ms in zip(cameras, (35, 5, 10, 20)))


def _split(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _lags(text: str | None) -> dict[str, float]:
    """'35' (every camera) or 'agentview=35,wrist=5' -> {camera: ms}."""
    from wp_data.sim.envs.tasks import CAMERAS
    if not text:
        return {}
    try:
        if "=" not in text:
            return {c: float(text) for c in CAMERAS}
        out = {k.strip(): float(v) for k, v in (p.split("=", 1) for p in _split(text))}
    except ValueError:
        raise UserError(f"--camera-lag-ms: expected 35 or {_lag_example(CAMERAS)}, got {text!r}") from None
    if unknown := set(out) - set(CAMERAS):
        raise UserError(f"--camera-lag-ms: unknown camera {sorted(unknown)}; known: {', '.join(CAMERAS)}")
    return out


def _record_libero(args: argparse.Namespace) -> int:
    from wp_data.sim.envs.libero_env import get_suite, parse_tasks
    from wp_data.sim.envs.libero_experts import expert_tasks
    from wp_data.sim.recording.libero_record import record_libero
    fmt = args.format or "libero-hdf5"
    from wp_data.sim.recording.libero_record import LIBERO_FORMATS
    if fmt not in LIBERO_FORMATS:
        raise UserError(f"--suite records --format {', '.join(LIBERO_FORMATS)}, not {fmt}")
    n_tasks = get_suite(args.suite).get_num_tasks()
    try:
        task_ids = expert_tasks(args.suite, parse_tasks(args.tasks, n_tasks) if args.tasks else None)
    except ValueError as e:
        raise UserError(f"--suite/--tasks: {e}") from None
    summary = record_libero(args.suite, task_ids, args.episodes, Path(args.out), image_size=args.image_size or 128,
                            fmt=fmt, randomize=tuple(_split(args.randomize or "")),
                            randomize_max_level=args.randomize_max_level, executor=engine.executor(args))
    short = [t for t in summary["tasks"] if t["demos"] < args.episodes]
    for t in summary["tasks"]:
        ok = sum(r["success"] for r in t["tried"])
        print(f"task {t['task_id']}: {t['demos']} demo(s), expert {ok}/{len(t['tried'])} init states  "
              f"{t['instruction']}")
    print(f"recorded {args.suite} as {fmt} in {args.out} ({len(short)} task(s) short of "
          f"{args.episodes} demos); summary in {args.out}/record.json")
    return 0 if not short else 1


def _record(args: argparse.Namespace) -> int:
    if args.suite:
        if args.fps not in (None, 20):
            raise UserError("--fps: LIBERO suites record at their own 20 Hz")
        return _record_libero(args)
    if args.format == "libero-hdf5":
        raise UserError("--format libero-hdf5 needs --suite (a LIBERO suite, e.g. libero_object)")
    from wp_data.sim.recording.recorder import Knobs, record
    args.format = args.format or "mcap"
    knobs = Knobs(camera_jitter_ms=args.camera_jitter_ms, camera_lag_ms=_lags(args.camera_lag_ms),
                  drop_rate=args.drop_rate, clock_offset_ms=args.clock_offset_ms,
                  invert_gripper=args.invert_gripper, randomize=tuple(_split(args.randomize or "")),
                  randomize_max_level=args.randomize_max_level)
    truth = record(args.task, args.episodes, Path(args.out), args.format, seed=args.seed,
                   image_size=args.image_size or 64, knobs=knobs, keep_failed=args.keep_failed,
                   fps=args.fps or 20, executor=engine.executor(args))
    kept = len(truth["episodes"])
    print(f"recorded {kept} {args.task} episode(s) as {args.format} in {args.out} "
          f"({len(truth['discarded'])} failed attempt(s) discarded); truth in {args.out}/truth.json")
    return 0 if kept == args.episodes else 1


def _eval_plus(args: argparse.Namespace) -> int:
    from wp_data.sim.evaluation import libero_plus_eval as plus
    if not args.suite:
        raise UserError("--benchmark libero-plus needs --suite (libero_spatial, libero_object, libero_goal, libero_10)")
    if args.list:
        print(plus.list_text(args.suite, plus.list_suite(args.suite)))
        return 0
    if not args.policy or not args.out:
        raise UserError("--benchmark libero-plus runs need --policy and --out (or --list)")
    if args.all and args.tasks_per_category is not None:
        raise UserError("--all and --tasks-per-category exclude each other")
    if args.axes != "none" or args.tasks or args.episodes != 10 or args.first_init:
        raise UserError("--benchmark libero-plus picks tasks with --categories/--levels/--tasks-per-category "
                        "and runs one trial each: --axes, --tasks, --episodes and --first-init do not apply")
    _check_priors(args.policy, args.wam, args.no_priors)
    result = plus.evaluate_plus(args.policy, args.out, args.suite, categories=args.categories, levels=args.levels,
                                per_category=None if args.all else (args.tasks_per_category or 10), seed=args.seed,
                                executor=engine.executor(args), wam=args.wam, image_size=args.image_size, replan=args.replan,
                                horizon=args.horizon, render_all=args.render_all, overwrite=args.overwrite,
                                videos=args.video)
    t = result["total"]
    print(plus.plus_table(result))
    print(f"total {t['successes']}/{t['trials']} = {t['rate']:.2f}; {len(result['skipped'])} task(s) skipped "
          f"(cannot be built here); results in {args.out}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    if args.benchmark == "libero-plus":
        return _eval_plus(args)
    if args.list or args.categories or args.all or args.tasks_per_category is not None:
        raise UserError("--list, --categories, --all and --tasks-per-category go with --benchmark libero-plus")
    if not args.policy or not args.out:
        raise UserError("eval needs --policy and --out")
    _check_priors(args.policy, args.wam, args.no_priors)
    from wp_data.sim.evaluation.evaluate import evaluate
    result = evaluate(args.policy, args.out, tasks=_split(args.tasks) if args.tasks else None, axes=_split(args.axes),
                      levels=args.levels, episodes=args.episodes, executor=engine.executor(args), videos=args.video,
                      wam=args.wam, image_size=args.image_size, replan=args.replan, render_all=args.render_all,
                      horizon=args.horizon, seed=args.seed, suite=args.suite,
                      overwrite=args.overwrite, first_init=args.first_init)
    t = result["total"]
    print(Path(args.out, "results.md").read_text())
    print(f"total {t['successes']}/{t['trials']} = {t['rate']:.2f}; "
          f"{result['env_steps_per_s']} env steps/s with {args.workers} worker(s); results in {args.out}")
    share = result["profile"]["share"]
    print("episode time: " + ", ".join(f"{part} {100 * v:.0f}%" for part, v in share.items() if v >= 0.005))
    return 0


def _check_priors(policy: str, wam: str | None, no_priors: bool) -> None:
    if Path(policy).is_dir():
        from wp_data.policies.checkpoint import check_priors
        check_priors(policy, wam, no_priors)


def _serve(args: argparse.Namespace) -> int:
    from wp_data.serving.policy_server import serve_policy
    _check_priors(args.checkpoint, args.wam, args.no_priors)
    serve_policy(args.checkpoint, host=args.host, port=args.port, wam=args.wam, max_examples=args.max_examples,
                 max_bytes=int(args.max_mb * 1e6), timeout_s=args.timeout)
    return 0


def register(cli) -> None:
    p = cli.add("record", _record, "record scripted sim demos like a teleop rig (MCAP, ROS bags, LeRobot)",
                group="sim")
    p.add_argument("--task", default="lift", help="lift, stack, pickplacecan, door")
    p.add_argument("--suite", default=None,
                   help="a LIBERO suite instead of --task: libero_object, libero_spatial (all tasks) or "
                        "libero_goal (tasks 1, 2, 4, 6, 8, 9), by scripted experts")
    p.add_argument("--tasks", default=None, help="with --suite: task ids, e.g. 0-9 or 0,3 (default: all the expert covers)")
    p.add_argument("--episodes", type=ranges.positive_int, default=10, help="successful episodes to keep (per task with --suite)")
    p.add_argument("--out", required=True, type=output_path, help="output folder (one recording per episode + truth.json; "
                                                 "with --suite one <task>_demo.hdf5 per task, or one recording "
                                                 "per demo, + record.json)")
    p.add_argument("--format", default=None, choices=["mcap", "rosbag1", "rosbag2", "lerobot", "libero-hdf5"],
                   help="default mcap (libero-hdf5 with --suite)")
    p.add_argument("--seed", type=ranges.seed, default=0)
    engine.add_flags(p, workers="episodes (with --suite: tasks) recorded in parallel (processes)")
    p.add_argument("--image-size", type=ranges.image_size, default=None, help="default 64 (128 with --suite)")
    p.add_argument("--fps", type=ranges.int_in(1, 1000), default=None,
                   help="control and camera rate: 10, 20 (default) or 30; joint states stay at 100 Hz")
    p.add_argument("--camera-jitter-ms", type=ranges.milliseconds, default=0.0, help="std of camera stamp jitter")
    p.add_argument("--camera-lag-ms", type=ranges.camera_ms, default=None, help="constant lag: 35, or per camera, CAMERA=MS,... (the sim's cameras)")
    p.add_argument("--drop-rate", type=ranges.probability, default=0.0, help="probability a camera frame is dropped")
    p.add_argument("--clock-offset-ms", type=ranges.signed_milliseconds, default=0.0, help="camera header clock minus log clock")
    p.add_argument("--invert-gripper", action="store_true", help="publish the gripper command inverted")
    p.add_argument("--randomize", metavar="AXES",
                   help="scene randomisation: each episode gets one of these perturbation axes "
                        "(camera,robot,language,light,background,noise; with --suite not language) "
                        "at a random level")
    p.add_argument("--randomize-max-level", type=ranges.int_in(1, 5), default=3)
    p.add_argument("--keep-failed", action="store_true", help="keep episodes the expert failed")

    p = cli.add("eval", _eval, "closed-loop evaluation in MuJoCo with LIBERO-Plus-like perturbations")
    p.add_argument("--policy", default=None,
                   help="run folder, ws://host:port (World Pilot protocol), openpi://host:port (openpi's), "
                        "lerobot:DIR (a LeRobot pretrained-policy folder), expert, zero or random")
    p.add_argument("--suite", default=None,
                   help="a LIBERO suite (libero_object, libero_spatial, libero_goal, libero_10) or a "
                        "LIBERO-PRO one (e.g. libero_object_swap); LIBERO's protocol, init states in order")
    p.add_argument("--tasks", default=None,
                   help="robosuite tasks (lift,stack,pickplacecan,door; default lift) or, with --suite, "
                        "task ids like 0-9 or 0,3 (default all)")
    p.add_argument("--axes", default="none", help="none,camera,robot,language,light,background,noise,layout")
    p.add_argument("--levels", default="1-5", help="e.g. 1-5 or 1,3,5 (axis none always runs level 0)")
    p.add_argument("--episodes", type=ranges.positive_int, default=10,
                   help="episodes per (task, axis, level); with --suite, init states 0..N-1")
    p.add_argument("--first-init", type=ranges.count(0, 10_000), default=0, metavar="I",
                   help="with --suite: start at init state I (episodes I..I+N-1), e.g. 10 for the "
                        "scenes the LIBERO demo's policies trained on")
    p.add_argument("--out", default=None, type=output_path, help="output folder (required for a run)")
    p.add_argument("--benchmark", default=None, choices=["libero-plus"],
                   help="libero-plus: the official LIBERO-Plus tasks of --suite, one trial per task, "
                        "reported per category and level (docs/libero_plus.md)")
    p.add_argument("--list", action="store_true",
                   help="with --benchmark libero-plus: per category, tasks, how many can be built here, and why not")
    p.add_argument("--categories", default=None,
                   help="with --benchmark libero-plus: camera,robot,language,light,background,noise,layout (default all)")
    p.add_argument("--tasks-per-category", type=ranges.positive_int, default=None, metavar="N",
                   help="with --benchmark libero-plus: N buildable tasks per category drawn with --seed (default 10)")
    p.add_argument("--all", action="store_true", help="with --benchmark libero-plus: every buildable task")
    engine.add_flags(p, workers="trials in parallel (processes, this one among them), each with its own envs and policy")
    p.add_argument("--video", type=ranges.count(0, 1000), default=0, metavar="K", help="save K rollout videos")
    p.add_argument("--replan", type=ranges.horizon, default=None, metavar="N",
                   help="execute N actions of each chunk before re-querying (default: the whole chunk)")
    p.add_argument("--wam", default=None, help="WAM for policies with priors (dir or ws:// URL)")
    p.add_argument("--no-priors", action="store_true",
                   help="run a policy trained with WAM priors without a WAM (priors dropped)")
    p.add_argument("--image-size", type=ranges.image_size, default=None, help="frame size rendered (default: what a run folder's policy consumes, else 64, 128 with --suite)")
    p.add_argument("--horizon", type=ranges.positive_int, default=None,
                   help="override the tasks' horizons (with --suite: the policy steps after the wait)")
    p.add_argument("--render-all", action="store_true", help="render both cameras for every policy")
    p.add_argument("--overwrite", action="store_true", help="write into an --out that is not an earlier eval's")
    p.add_argument("--seed", type=ranges.seed, default=0)

    p = cli.add("policy", _serve, "serve a trained policy over websocket+msgpack (Cosmos/World Pilot protocol)",
                group="serve")
    p.add_argument("checkpoint", help="a training run folder (or zero / random for protocol tests)")
    p.add_argument("--port", type=ranges.port, default=8001)
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    p.add_argument("--wam", default=None, help="WAM for policies with priors (dir or ws:// URL)")
    p.add_argument("--no-priors", action="store_true",
                   help="serve a policy trained with WAM priors without a WAM (priors dropped)")
    p.add_argument("--max-examples", type=ranges.int_in(1, 4096), default=16, help="examples per request, at most")
    p.add_argument("--max-mb", type=ranges.megabytes, default=16.0, help="MB of arrays per request, at most")
    p.add_argument("--timeout", type=ranges.seconds, default=10.0, help="compute seconds per request, at most")
