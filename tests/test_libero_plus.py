"""LIBERO-Plus: upstream's categories and levels, what can be built here, scenes equal to
liberoplus's own env, and a one-task-per-category expert run through `wp-data eval`."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from support.servers import serve_policy_in_thread
from wp_data.cli import main
from wp_data.sim.envs import libero_plus as lp
from wp_data.sim.envs import libero_plus_env as lpe

REPO = Path(__file__).resolve().parents[1]
SUITE = "libero_object"
# motion blur (noise 1-10) is Wand's, which needs ImageMagick's library (.ci/run installs it)
needs_wand = pytest.mark.skipif(not lp.wand_available(), reason=(
    f"LIBERO-Plus motion blur needs ImageMagick's MagickWand: apt-get install {lp.MAGICKWAND_APT}"))


def _shared_classification() -> Path:
    """Upstream's task_classification.json in the project's shared test data (../shared beside the checkout)."""
    for root in (REPO.parent / "shared", Path("/work/shared")):
        if (path := root / "testdata" / "liberoplus" / "task_classification.json").is_file():
            return path
    pytest.skip("shared testdata/liberoplus/task_classification.json not found beside the checkout")


def test_categories_and_levels_equal_upstreams_classification():
    upstream = json.loads(_shared_classification().read_text())
    assert set(upstream) == set(lp.SUITES)
    for suite in lp.SUITES:
        ours = lp.tasks(suite)
        assert [(t.index + 1, t.name, lp.CATEGORIES[t.category], t.level or None) for t in ours] == \
               [(e["id"], e["name"], e["category"], e["difficulty_level"]) for e in upstream[suite]]
    assert [len(lp.tasks(s)) for s in lp.SUITES] == [2402, 2518, 2591, 2519]


def test_bad_names_are_refused_clearly(tmp_path, capsys):
    run = ["eval", "--benchmark", "libero-plus", "--suite", SUITE, "--policy", "expert", "--out", str(tmp_path / "o")]
    for argv, message in [
        (["eval", "--benchmark", "libero-plus", "--suite", "libero_90", "--list"], "unknown LIBERO-Plus suite 'libero_90'"),
        (run + ["--categories", "camera,lighting"], "--categories: unknown ['lighting']; known: camera, robot"),
        (run + ["--levels", "2-9"], "--levels: levels must be within 0-5"),
        (run + ["--all", "--tasks-per-category", "3"], "--all and --tasks-per-category exclude each other"),
        (["eval", "--suite", SUITE, "--list"], "go with --benchmark libero-plus"),
    ]:
        assert main(argv) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.libero
@pytest.mark.slow
def test_list_counts_what_the_base_assets_can_build(capsys):
    assert main(["eval", "--benchmark", "libero-plus", "--suite", SUITE, "--list"]) == 0
    text = capsys.readouterr().out
    # libero_object: every camera, robot, language and noise task; 62 background and the 195
    # `level` layout tasks; no light task (their scene XMLs are upstream's download)
    for line in ["camera        396 tasks,   396 buildable", "robot         398 tasks,   398 buildable",
                 "language      354 tasks,   354 buildable", "light         297 tasks,     0 buildable; missing: scenes/lights",
                 "background    248 tasks,    62 buildable; missing: textures", "noise         422 tasks,   422 buildable",
                 "layout        403 tasks,   195 buildable; missing: new_objects/", "total        2518 tasks,  1827 buildable"]:
        assert line in text
    built = {s: sum(not m for m in lp.buildable(s).values()) for s in lp.SUITES}
    assert sum(built.values()) == 7045   # REFERENCE.md: all four suites with the base LIBERO assets
    missing = lp.buildable(SUITE)
    layout = [t for t in lp.tasks(SUITE) if t.category == "layout" and not missing[t.index]]
    assert all("_level" in t.name for t in layout)   # the `_add_` ones need upstream's new objects


@pytest.fixture(scope="module")
def picks() -> dict[str, lp.PlusTask]:
    """The first buildable libero_object task of each category."""
    missing = lp.buildable(SUITE)
    out: dict[str, lp.PlusTask] = {}
    for t in lp.tasks(SUITE):
        if not missing[t.index]:
            out.setdefault(t.category, t)
    assert set(out) == set(lp.CATEGORIES) - {"light"}
    return out


def _upstream_env(task: lp.PlusTask):
    """A plain liberoplus OffScreenRenderEnv, as upstream's evaluation makes and starts it."""
    lp.setup()
    from liberoplus.liberoplus.envs import OffScreenRenderEnv
    bench = lp.benchmark_suite(task.suite)
    env = OffScreenRenderEnv(bddl_file_name=str(bench.get_task_bddl_file_path(task.index)),
                             camera_heights=128, camera_widths=128)
    env.seed(0)
    env.reset()
    return env, np.asarray(bench.get_task_init_states(task.index))


def _current(env) -> None:
    """Make `env`'s GL context current: robosuite 1.4 renders into whichever one is (our adapter
    makes its own current before it renders)."""
    if (ctx := env.sim._render_context_offscreen) is not None:
        ctx.gl_ctx.make_current()


@pytest.mark.libero
@pytest.mark.slow
@pytest.mark.parametrize("category", ["camera", "robot", "language", "background",
                                      pytest.param("noise", marks=needs_wand), "layout"])
def test_scene_equals_liberoplus_env(picks, category):
    task = picks[category]
    ours = lpe.LiberoPlusTask(SUITE, task.index, 128, ("agentview", "wrist"))
    ref, init_states = _upstream_env(task)
    try:
        obs = ours.reset(0)
        _current(ref)
        up = ref.set_init_state(init_states[0])
        if category == "robot":   # upstream's state file holds the base arm pose; the task's is init_qpos
            robot = ref.env.robots[0]
            base_pose = ref.sim.data.qpos[robot._ref_joint_pos_indexes].copy()
            ref.sim.data.qpos[robot._ref_joint_pos_indexes] = robot.init_qpos
            ref.sim.data.qvel[robot._ref_joint_vel_indexes] = 0.0
            ref.sim.forward()
            up = ref.regenerate_obs_from_state(ref.get_sim_state())
            assert np.abs(base_pose - robot.init_qpos).max() > 0.01
            assert np.allclose(ours.env.sim.data.qpos[ours.robot._ref_joint_pos_indexes], robot.init_qpos)
        # step 0: the same frames (ours upright: raw rotated 180 degrees)
        assert np.array_equal(obs["agentview"], up["agentview_image"][::-1, ::-1])
        assert np.array_equal(obs["wrist"], up["robot0_eye_in_hand_image"][::-1, ::-1])
        assert obs["instruction"] == ref.language_instruction
        if category in ("camera", "robot", "noise"):   # Task.language is the file name's words
            assert ours.task.language.endswith("initstate 0" if category == "camera" else
                                               "" if category == "robot" else task.name[-8:].replace("_", " "))
            assert obs["instruction"] != ours.task.language
        rng = np.random.default_rng(0)
        for i in range(20):
            action = rng.uniform(-1, 1, 7)
            obs = ours.step(action, render=category == "noise" and i == 0)
            _current(ref)
            ref.step(action)
            assert np.array_equal(ours.sim_state(), ref.get_sim_state()), f"state differs at step {i}"
            if category == "noise" and i == 0:   # noised agentview from the first step, wrist untouched
                raw = ours.env.sim.render(128, 128, camera_name="agentview")
                assert not np.array_equal(obs["agentview"], raw[::-1, ::-1])
                assert np.array_equal(obs["wrist"], ours.env.sim.render(128, 128, camera_name="robot0_eye_in_hand")[::-1, ::-1])
        assert obs["state"].shape == (8,) and ours.embodiment.action_dim == 7
    finally:
        ours.close()
        ref.close()


@pytest.mark.libero
@pytest.mark.slow
def test_corruptions_are_upstreams_at_its_frame_size(monkeypatch):
    """Gaussian and zoom are upstream's own functions; fog and glass equal upstream's at the
    sizes the wheel assumed (fog with NumPy 1's float_) and run at other sizes."""
    lp.setup()
    from PIL import Image
    from liberoplus.liberoplus.envs import env_wrapper as up
    rng = np.random.default_rng(1)
    monkeypatch.setattr(np, "float_", np.float64, raising=False)
    # the wheel's fog works on 256 px frames only, its glass blur loops over 224 px
    for noise, fn, size in ((33, up.fog, 256), (44, up.glass_blur, 224)):
        frame = rng.integers(0, 255, (size, size, 3), dtype=np.uint8)
        np.random.seed(3)
        want = fn(Image.fromarray(frame), severity=noise % 10).astype(np.uint8)
        np.random.seed(3)
        assert np.array_equal(lpe.corrupt(frame, noise), want)
    assert np.array_equal(lpe.corrupt(frame, 12), up.gaussian_blur(Image.fromarray(frame), 2).astype(np.uint8))
    for noise in (15, 25, 35, 45):
        assert lpe.corrupt(frame[:128, :128], noise).shape == (128, 128, 3)


@pytest.mark.libero
@pytest.mark.slow
@needs_wand
def test_motion_blur_runs_at_other_sizes():
    lp.setup()
    frame = np.random.default_rng(1).integers(0, 255, (128, 128, 3), dtype=np.uint8)
    assert lpe.corrupt(frame, 5).shape == (128, 128, 3)


@pytest.mark.libero
@pytest.mark.slow
def test_without_magickwand_only_motion_blur_refuses():
    code = (
        "import sys; sys.modules['wand.api'] = None\n"   # as if ImageMagick's library were missing
        "import numpy as np\n"
        "from wp_data.core.errors import UserError\n"
        "from wp_data.sim.envs import libero_plus as lp, libero_plus_env as lpe\n"
        "lp.setup()\n"
        "assert not lp.wand_available()\n"
        "frame = np.zeros((64, 64, 3), np.uint8)\n"
        "assert lpe.corrupt(frame, 15).shape == (64, 64, 3)\n"
        "try:\n    lpe.corrupt(frame, 3)\nexcept UserError as e:\n    print('refused:', e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert f"refused: LIBERO-Plus motion blur (noise 1-10) needs ImageMagick's MagickWand: apt-get install " \
           f"{lp.MAGICKWAND_APT}" in out.stdout


@pytest.mark.libero
@pytest.mark.slow   # libero_spatial's noise task drawn with seed 0 is a motion blur one
@pytest.mark.parametrize("suite", ["libero_object", pytest.param("libero_spatial", marks=needs_wand)])
def test_expert_one_task_per_category_through_the_cli(tmp_path, suite, capsys):
    out = tmp_path / "plus"
    assert main(["eval", "--benchmark", "libero-plus", "--suite", suite, "--policy", "expert",
                 "--tasks-per-category", "1", "--seed", "0", "--out", str(out)]) == 0
    result = json.loads((out / "results.json").read_text())
    buildable = {"camera", "robot", "language", "noise", "layout"} | ({"background"} if suite == SUITE else set())
    assert {r["category"] for r in result["tasks"]} == buildable
    names = {t.index: t for t in lp.tasks(suite)}
    for row in result["tasks"]:
        t = names[row["task"]]
        assert (row["name"], row["category"], row["level"]) == (t.name, t.category, t.level)
        assert row["steps"] > 10 and isinstance(row["success"], bool)
    assert set(result["by_category"]) == buildable
    assert sum(c["trials"] for c in result["by_level"].values()) == len(result["tasks"])
    for cell in list(result["by_category"].values()) + list(result["by_level"].values()):
        assert 0 <= cell["ci95"][0] <= cell["rate"] <= cell["ci95"][1] <= 1
    # unbuildable tasks are skipped with a reason, not counted
    assert result["skipped_by_category"]["light"] == sum(t.category == "light" for t in names.values())
    assert all(s["reason"].startswith("missing assets: ") for s in result["skipped"])
    assert result["total"]["trials"] == len(result["tasks"])
    assert sum(r["success"] for r in result["tasks"]) >= len(result["tasks"]) - 1
    assert "| camera |" in capsys.readouterr().out


@pytest.mark.libero
@pytest.mark.slow
@pytest.mark.parametrize("scheme,category", [("ws", "camera"), ("openpi", "noise")])
def test_served_policies_run_libero_plus_tasks(tmp_path, scheme, category):
    """Any policy: a `wp-data serve policy` server, over World Pilot's protocol (ws://) and
    openpi's (openpi://), drives a LIBERO-Plus task through the evaluator's one Runner."""
    url = serve_policy_in_thread("random").replace("ws://", f"{scheme}://")
    out = tmp_path / scheme
    assert main(["eval", "--benchmark", "libero-plus", "--suite", SUITE, "--policy", url, "--categories", category,
                 "--tasks-per-category", "1", "--seed", "0", "--horizon", "8", "--replan", "4",
                 "--image-size", "64", "--video", "1", "--out", str(out)]) == 0
    result = json.loads((out / "results.json").read_text())
    (row,) = result["tasks"]
    (video,) = result["videos"]   # the rollout as the policy saw it: both cameras side by side
    assert video == f"videos/{row['task']}_{category}_L{row['level']}_ep0_fail.mp4"
    import av
    with av.open(str(out / video)) as c:
        assert [f.to_ndarray(format="rgb24").shape for f in c.decode(video=0)] == [(64, 128, 3)] * 9   # + 8 steps
    task = lp.tasks(SUITE)[row["task"]]
    assert (row["name"], row["category"], row["steps"]) == (task.name, category, 18)   # 10 settling + 8
    from liberoplus.liberoplus.envs import bddl_utils   # imported (set up) by the run above
    bddl = lp.package_dir() / "bddl_files" / SUITE / f"{lp.base_bddl(task.name)}.bddl"
    assert row["instruction"] == bddl_utils.get_problem_info(str(bddl))["language_instruction"]   # the BDDL's
    (trial,) = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    assert trial["queries"] == 2 and trial["profile"]["server"] > 0   # the server answered, and timed itself


@pytest.mark.libero
@pytest.mark.slow
@needs_wand
def test_one_built_scene_serves_its_camera_robot_language_and_noise_tasks(picks):
    """Scenes built once: a scene built for one task of a base task, retargeted to its camera,
    robot, noise and language tasks in turn, equals a fresh build of each (frames, states)."""
    import time
    base = lp.scene_key(picks["camera"])
    same: dict[str, list[lp.PlusTask]] = {}
    for t in lp.tasks(SUITE):
        if t.category in lp.SHARED_SCENE and lp.scene_key(t) == base:
            same.setdefault(t.category, []).append(t)
    shared = lpe.LiberoPlusTask(SUITE, same["language"][0].index, 128, ("agentview", "wrist"))
    overhead = []
    try:
        for task in [same["robot"][0], same["camera"][-1], same["noise"][0], same["language"][1]]:
            start = time.perf_counter()
            shared.retarget(task.index)
            obs = shared.reset(0)
            overhead.append(time.perf_counter() - start)
            fresh = lpe.LiberoPlusTask(SUITE, task.index, 128, ("agentview", "wrist"))
            try:
                want = fresh.reset(0)
                for key in ("agentview", "wrist", "state"):
                    assert np.array_equal(obs[key], want[key]), (task.category, key)
                assert obs["instruction"] == want["instruction"]
                rng = np.random.default_rng(0)
                for i in range(20):
                    action = rng.uniform(-1, 1, 7)
                    np.random.seed(i)
                    obs = shared.step(action, render=i == 0)
                    np.random.seed(i)
                    want = fresh.step(action, render=i == 0)
                    assert np.array_equal(shared.sim_state(), fresh.sim_state()), (task.category, i)
                    if i == 0:
                        assert np.array_equal(obs["agentview"], want["agentview"]), task.category
            finally:
                fresh.close()
    finally:
        shared.close()
    print(f"retarget + reset per task: {', '.join(f'{s:.2f}' for s in overhead)} s")
    assert max(overhead) < 10
