"""LIBERO evaluator throughput: env steps per second against the physics alone, and where the time goes.

    .venv/bin/python benchmarks/eval_libero.py [--suite libero_object] [--episodes N] [--horizon H]
        [--policy RUN --wam WAM]

Same trials in every row: task 0 of the suite, init states 0..N-1, LIBERO's 10 waiting
steps. The anchor is the same scene stepped with no policy and no rendering (`zero`, no
camera), in the same run. Then the `random` policy (8-step chunks) with both cameras
rendered at 128 px before each query, as a vision policy needs them (what `wp-data eval`
does), with 1 and 2 worker processes; then rendering at every step, to show what that
saves; and with --policy, that trained run with its WAM in the loop (e.g. a LIBERO demo's
`libero_demo_out/runs/both` and `libero_demo_out/wam`), against its own anchor: the actions it
chose, replayed on the same scenes with no policy, no WAM and no rendering, in the same
process (the same trajectories, so the same contacts: physics time depends on what the arm
does, and zero actions touch nothing), and with 2 workers (its share against the 1-worker
anchor, as the random 2-worker row's); then LIBERO-Plus's scene reuse: the
seconds to retarget one built scene to a base task's camera, robot, language and noise tasks
and reset it, against a fresh build (`--no-plus` skips it). Each row gives its share of the
physics-only rate and the profile of its episodes' time (reset, physics, render, WAM,
policy, transport; see `wp_data.sim.evaluation.results.profile`). `wall` counts everything
(spawning workers, building the scene: ~15 s per worker); `in-episode` only the stepping.
Writes benchmarks/results/eval_libero.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def measure(suite: str, workers: int, episodes: int, horizon: int, replan: int | None, policy: str = "random",
            wam: str | None = None, render_all: bool = True) -> dict:
    from wp_data.sim.evaluation.evaluate import run_trials
    from wp_data.core.executor import Executor
    from wp_data.sim.evaluation.plan import EvalConfig, plan_trials
    from wp_data.sim.evaluation.results import profile
    from wp_data.policies.adapters import render_size
    # 128 px, LIBERO's demos; a trained policy at the size it consumes, as `wp-data eval` renders it
    cfg = EvalConfig(policy=policy, wam=wam, horizon=horizon, render_all=render_all,
                     image_size=render_size(policy, 128), replan=replan, suite=suite)
    trials = plan_trials(["0"], ["none"], [0], episodes, suite=suite)
    records, wall = run_trials(cfg, trials, Executor(workers=workers), progress=False)
    steps = sum(r["steps"] for r in records)
    busy = sum(r["seconds"] for r in records)
    render = "none" if not render_all and policy == "zero" else "every step" if replan == 1 else "before each query"
    return {"suite": suite, "policy": Path(policy).name, "wam": bool(wam), "workers": workers, "render": render,
            "image_size": cfg.image_size, "episodes": episodes, "env_steps": steps, "wall_s": round(wall, 2),
            "steps_per_s_wall": round(steps / wall, 2), "steps_per_s_in_episode": round(steps / busy * workers, 2),
            "profile_share": profile(records)["share"]}


class Recorded:
    """A policy whose chunks are kept per episode, for `Replayed`."""

    def __init__(self, policy):
        self.policy, self.cameras, self.io, self.seconds = policy, policy.cameras, policy.io, policy.seconds
        self.episodes: list[list] = []

    def bind(self, env, seed: int) -> None:
        self.policy.bind(env, seed)

    def reset(self) -> None:
        self.policy.reset()
        self.episodes.append([])

    def act(self, obs: dict):
        chunk = self.policy.act(obs)
        self.episodes[-1].append(chunk)
        return chunk


class Replayed:
    """The recorded chunks again, episode by episode: no policy, no WAM, no image."""
    cameras: tuple[str, ...] = ()

    def __init__(self, recorded: Recorded):
        self.io, self.seconds, self.left = recorded.io, {}, list(recorded.episodes)

    def bind(self, env, seed: int) -> None:
        pass

    def reset(self) -> None:
        self.chunks = iter(self.left.pop(0))

    def act(self, obs: dict):
        return next(self.chunks)


def measure_replayed(suite: str, episodes: int, horizon: int, policy: str, wam: str | None) -> list[dict]:
    """`policy` in the loop, then the same actions replayed (its anchor), one process."""
    import time
    from wp_data.sim.evaluation.plan import EvalConfig, plan_trials
    from wp_data.sim.evaluation.results import profile
    from wp_data.sim.evaluation.runner import Runner
    from wp_data.policies.adapters import render_size
    cfg = EvalConfig(policy=policy, wam=wam, horizon=horizon, image_size=render_size(policy, 128), suite=suite)
    trials = plan_trials(["0"], ["none"], [0], episodes, suite=suite)
    runner = Runner(cfg)
    runner.policy = Recorded(runner.policy)
    rows = []
    for render in ("before each query", "none (its actions replayed)"):
        start = time.perf_counter()
        records = [runner.run(t) for t in trials]
        wall = time.perf_counter() - start
        steps, busy = sum(r["steps"] for r in records), sum(r["seconds"] for r in records)
        rows.append({"suite": suite, "policy": Path(policy).name, "wam": bool(wam) and not rows, "workers": 1,
                     "render": render, "image_size": cfg.image_size, "episodes": episodes, "env_steps": steps,
                     "wall_s": round(wall, 2), "steps_per_s_wall": round(steps / wall, 2),
                     "steps_per_s_in_episode": round(steps / busy, 2), "profile_share": profile(records)["share"],
                     "steps_per_episode": [r["steps"] for r in records]})
        if isinstance(runner.policy, Recorded):
            runner.policy, runner.cameras = Replayed(runner.policy), ()
    if rows[0]["steps_per_episode"] != rows[1]["steps_per_episode"]:
        raise SystemExit("the replay left the recorded trajectories: the anchor would not be the same scenes")
    return rows


def scene_reuse(suite: str, tasks_per_category: int = 2) -> dict:
    """LIBERO-Plus scenes built once: seconds to retarget one built scene to each of a base
    task's camera, robot, language and noise tasks and reset it, against building one fresh."""
    import time
    from wp_data.sim.envs import libero_plus as lp, libero_plus_env as lpe
    first = next(t for t in lp.tasks(suite) if t.category == "camera" and not lp.missing_files(t))
    same = [t for t in lp.tasks(suite) if t.category in lp.SHARED_SCENE and lp.scene_key(t) == lp.scene_key(first)]
    picks = [t for cat in lp.SHARED_SCENE for t in [u for u in same if u.category == cat][:tasks_per_category]]
    start = time.perf_counter()
    env = lpe.LiberoPlusTask(suite, first.index, 128, ("agentview", "wrist"))
    env.reset(0)
    build = time.perf_counter() - start
    reuse = []
    try:
        for t in picks:
            start = time.perf_counter()
            env.retarget(t.index)
            env.reset(0)
            reuse.append(time.perf_counter() - start)
    finally:
        env.close()
    return {"suite": suite, "base_task": lp.scene_key(first), "fresh_build_and_reset_s": round(build, 2),
            "reuse_s": {"tasks": len(reuse), "mean": round(sum(reuse) / len(reuse), 3), "max": round(max(reuse), 3)}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--horizon", type=int, default=100, help="policy steps per episode (after the wait)")
    ap.add_argument("--workers-only", action="store_true", help="skip the render-every-step row")
    ap.add_argument("--policy", default=None, help="a trained run folder to profile in the loop")
    ap.add_argument("--wam", default=None, help="its WAM (folder or ws:// URL)")
    ap.add_argument("--no-plus", action="store_true", help="skip the LIBERO-Plus scene-reuse timing")
    ap.add_argument("--out", default="benchmarks/results/eval_libero.json")
    args = ap.parse_args(argv)
    # the 1-worker rows first: a 2-worker row's pool is still winding down as the next row starts
    rows = [measure(args.suite, 1, args.episodes, args.horizon, None, "zero", render_all=False),   # the anchor
            measure(args.suite, 1, args.episodes, args.horizon, 8)]
    if not args.workers_only:
        rows.append(measure(args.suite, 1, args.episodes, args.horizon, 1))
    anchor = rows[0]["steps_per_s_in_episode"]
    if args.policy:
        looped, replayed = measure_replayed(args.suite, args.episodes, args.horizon, args.policy, args.wam)
        looped["share_of_physics_only"] = round(looped["steps_per_s_in_episode"] / replayed["steps_per_s_in_episode"], 3)
        replayed["share_of_physics_only"] = 1.0
        rows += [looped, replayed]
    rows.append(measure(args.suite, 2, args.episodes, args.horizon, 8))
    if args.policy:   # as `wp-data eval --workers 2` runs it: each worker with its core's share of torch threads
        rows.append(measure(args.suite, 2, args.episodes, args.horizon, None, args.policy, args.wam, render_all=False))
    for r in rows:
        r.setdefault("share_of_physics_only", round(r["steps_per_s_in_episode"] / anchor, 3))
    print("| policy | WAM | workers | render | env steps | steps/s wall | steps/s in-episode | of physics only | "
          "physics | render | WAM | policy | ipc | reset |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        p = r["profile_share"]
        print(f"| {r['policy']} | {'yes' if r['wam'] else 'no'} | {r['workers']} | {r['render']} | {r['env_steps']} | "
              f"{r['steps_per_s_wall']} | {r['steps_per_s_in_episode']} | {100 * r['share_of_physics_only']:.0f}% | "
              + " | ".join(f"{100 * p[k]:.0f}%" for k in ("physics", "render", "wam", "policy", "ipc", "reset")) + " |")
    reuse = None if args.no_plus else scene_reuse(args.suite)
    if reuse:
        print(f"\nLIBERO-Plus scene reuse ({reuse['base_task']}): {reuse['reuse_s']['tasks']} camera/robot/language/"
              f"noise tasks at {reuse['reuse_s']['mean']} s each (max {reuse['reuse_s']['max']}), against "
              f"{reuse['fresh_build_and_reset_s']} s for a fresh build")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rows": rows, "libero_plus_scene_reuse": reuse, "cpus": os.cpu_count(),
                               "load_avg": os.getloadavg()}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
