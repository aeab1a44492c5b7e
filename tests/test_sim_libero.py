"""LIBERO for real: a LIBERO eval episode through `wp-data serve policy`, LIBERO's protocol,
openpi's wire format, and a LIBERO config that stays inside the environment."""
from __future__ import annotations

import json
import os
import sys
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from support.servers import serve_policy_in_thread
from wp_data.cli import main
from wp_data.core.errors import UserError
from wp_data.sim.envs import libero_env
from wp_data.sim.envs.perturb import paraphrase


@pytest.mark.libero
def test_libero_config_is_the_projects_own():
    bench = libero_env.benchmark()
    assert Path(os.environ["LIBERO_CONFIG_PATH"]).is_relative_to(sys.prefix)
    assert (Path(os.environ["LIBERO_CONFIG_PATH"]) / "config.yaml").is_file()
    assert {"libero_object", "libero_object_swap", "libero_spatial", "libero_10"} <= set(bench.get_benchmark_dict())


@pytest.mark.libero
def test_protocol_limits_and_task_lists():
    assert [libero_env.max_steps(s) for s in ("libero_spatial", "libero_object", "libero_goal", "libero_10")] \
        == [220, 280, 300, 520]
    assert libero_env.max_steps("libero_object_swap") == 280 and libero_env.max_steps("libero_10_lan") == 520
    assert libero_env.parse_tasks("0-2,7", 10) == [0, 1, 2, 7] and libero_env.parse_tasks(None, 3) == [0, 1, 2]
    with pytest.raises(UserError, match="out of range"):
        libero_env.parse_tasks("9-10", 10)
    with pytest.raises(UserError, match="unknown LIBERO suite"):
        libero_env.get_suite("libero_nope")


@pytest.mark.libero
def test_a_libero_pro_scene_with_a_missing_asset_is_refused_by_name():
    with pytest.raises(UserError, match=r"suite libero_object_with_red_box task 0 .*red_box\.xml, which the "
                                        r"installed LIBERO assets do not have"):
        libero_env.LiberoTask("libero_object_with_red_box", 0, image_size=32, cameras=())


def test_language_axis_rewords_libero_instructions():
    base = "pick up the alphabet soup and place it in the basket"
    levels = [paraphrase(base, lv) for lv in range(1, 6)]
    assert len(set(levels)) == 5 and base not in levels
    assert all("alphabet soup" in p and "basket" in p for p in levels)


@pytest.mark.libero
def test_libero_episode_through_serve_policy(tmp_path):
    """A served policy drives a real libero_object episode: init state 0, 10 waiting steps,
    then 8 policy steps in chunks re-queried every 4; 64 px to stay quick."""
    url = serve_policy_in_thread("zero")
    out = tmp_path / "libero"
    assert main(["eval", "--policy", url, "--suite", "libero_object", "--tasks", "0", "--episodes", "1",
                 "--horizon", "8", "--replan", "4", "--image-size", "64", "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["suite"] == "libero_object" and res["total"]["trials"] == 1
    assert res["instructions"] == {"0": "pick up the alphabet soup and place it in the basket"}
    assert res["total"]["successes"] == 0 and len(res["total"]["ci95"]) == 2
    (trial,) = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    assert (trial["task"], trial["episode"], trial["steps"], trial["queries"]) == ("0", 0, 18, 2)
    assert trial["instruction"] == "pick up the alphabet soup and place it in the basket"
    # where the episode's time went: each part measured, the shares adding up to the episode
    prof = res["profile"]
    assert set(prof["share"]) == {"reset", "physics", "render", "wam", "policy", "ipc", "other"}
    assert all(prof["seconds"][k] > 0 for k in ("reset", "physics", "render", "ipc"))
    assert prof["seconds"]["wam"] == 0 and abs(sum(prof["share"].values()) - 1) < 0.01
    assert trial["profile"]["server"] > 0   # the server's own compute, from its answers


# -- openpi's client, as openpi_client 0.1.2 speaks it (its package pins numpy < 2, so the
#    two calls it makes are replayed here: msgpack_numpy.Packer / unpackb over websockets)

def _pack_array(obj):
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _unpack_array(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def _openpi_obs(image=None) -> dict:
    img = np.zeros((224, 224, 3), np.uint8)
    return {"observation/image": img if image is None else image, "observation/wrist_image": img,
            "observation/state": np.zeros(8), "prompt": "pick up the alphabet soup and place it in the basket"}


def test_openpi_client_gets_bare_actions_and_text_errors():
    from websockets.sync.client import connect
    with connect(serve_policy_in_thread("random"), compression=None, max_size=None) as ws:
        metadata = msgpack.unpackb(ws.recv(), object_hook=_unpack_array)
        assert metadata["action_dim"] == 7
        packer = msgpack.Packer(default=_pack_array)
        ws.send(packer.pack(_openpi_obs()))
        reply = msgpack.unpackb(ws.recv(), object_hook=_unpack_array)
        assert sorted(reply) == ["actions", "server_timing"]   # as openpi's own server answers
        assert reply["server_timing"]["infer_ms"] > 0
        assert reply["actions"].shape == (8, 7) and reply["actions"].dtype == np.float32
        ws.send(packer.pack(_openpi_obs(image=np.zeros((4, 4), np.float32))))
        error = ws.recv()
        assert isinstance(error, str) and "observation/image" in error   # openpi raises text frames
        ws.send(packer.pack(_openpi_obs()))
        assert msgpack.unpackb(ws.recv(), object_hook=_unpack_array)["actions"].shape == (8, 7)


@pytest.mark.mujoco
def test_openpi_policy_spec_drives_the_eval_loop(tmp_path):
    """`--policy openpi://` speaks openpi's protocol (here to our own server's openpi side)."""
    url = serve_policy_in_thread("zero").replace("ws://", "openpi://")
    out = tmp_path / "openpi"
    assert main(["eval", "--policy", url, "--tasks", "lift", "--episodes", "1", "--horizon", "8",
                 "--replan", "4", "--image-size", "32", "--out", str(out)]) == 0
    (trial,) = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    assert (trial["steps"], trial["queries"]) == (8, 2)
    # the eval closed its connection: no websocket thread of it outlives the command
    import threading
    assert not [t.name for t in threading.enumerate() if "recv_events" in t.name or "keepalive" in t.name]


@pytest.mark.libero
@pytest.mark.slow
def test_a_kept_scene_replays_a_rebuilt_one_exactly():
    """An episode on the kept scene (soft reset) equals the same episode after robosuite's
    hard reset rebuilt it: every state over 30 random steps and both cameras' frames, also
    right after a perturbed episode (the scene snapshot undoes its edits); and its frames stay
    its own with a second env built beside it (each renders in its own GL context)."""
    from wp_data.sim.envs.perturb import Perturbation
    task = libero_env.LiberoTask("libero_object", 3, image_size=32)

    def episode(init: int, hard: bool, perturbation=None):
        task.robosuite_env.hard_reset = hard
        obs = task.reset(init, perturbation)
        rng, states, frames = np.random.default_rng(init), [task.sim_state()], [obs["agentview"], obs["wrist"]]
        for k in range(30):
            obs = task.step(rng.uniform(-1, 1, 7), render=k % 10 == 9)
            states.append(task.sim_state())
            frames += [obs["agentview"], obs["wrist"]] if k % 10 == 9 else []
        return np.stack(states), np.stack(frames)
    try:
        soft_0 = episode(0, False)[1]
        for init, before in ((0, None), (1, Perturbation("camera", 5, seed=1)), (2, Perturbation("light", 5, seed=2))):
            if before is not None:
                episode(init, False, before)
            soft, hard = episode(init, False), episode(init, True)
            np.testing.assert_array_equal(soft[0], hard[0])
            np.testing.assert_array_equal(soft[1], hard[1])
        # a second env alive in the process (an evaluator worker's next task) leaves this one's frames alone
        other = libero_env.LiberoTask("libero_object", 5, image_size=32)
        try:
            other.reset(0)
            np.testing.assert_array_equal(episode(0, False)[1], soft_0)
        finally:
            other.close()
    finally:
        task.close()


@pytest.mark.libero
@pytest.mark.slow
def test_init_states_in_order_and_every_axis_changes_a_libero_scene():
    from wp_data.sim.envs.perturb import Perturbation
    task = libero_env.LiberoTask("libero_object", 0, image_size=32)
    try:
        nominal = task.reset(1)
        np.testing.assert_array_equal(task.sim_state(), task.init_states[1])   # init state 1, as loaded
        changed = {}
        for axis in ("camera", "light", "background", "noise", "robot", "layout", "language"):
            obs = task.reset(1, Perturbation(axis, 5, seed=3))
            changed[axis] = (not np.array_equal(obs["agentview"], nominal["agentview"])
                             or obs["instruction"] != nominal["instruction"])
        assert all(changed.values()), changed
        again = task.reset(1, Perturbation("none", 0))
        np.testing.assert_array_equal(again["agentview"], nominal["agentview"])   # the scene is restored
    finally:
        task.close()


@pytest.mark.libero
@pytest.mark.slow
@pytest.mark.parametrize("suite,task", [("libero_object", 0), ("libero_spatial", 3)])
def test_frames_leave_out_only_meshes_out_of_view(suite, task, monkeypatch):
    """render_frame, and CameraThreads drawing both cameras at once, equal robosuite's own
    sim.render bit for bit, over random steps, both cameras and three sizes; in libero_object's scene it leaves meshes out (the wrist camera
    sees little of the arm), in this libero_spatial one a reflective box (the stove) could
    show any of them, so it leaves none out."""
    from wp_data.sim.envs import rendering
    skipped = []
    real = rendering._skip_meshes_out_of_view

    def counting(model, scn):
        real(model, scn)
        skipped.append(sum(scn.geoms[i].type == 1001 for i in range(scn.ngeom)))   # mjGEOM_NONE
    monkeypatch.setattr(rendering, "_skip_meshes_out_of_view", counting)
    env = libero_env.LiberoTask(suite, task, 128, ("agentview", "wrist"))
    cameras, at_once = list(libero_env.CAMERAS.values()), rendering.CameraThreads()
    try:
        env.reset(0, render=False)
        sim, rng = env.env.sim, np.random.default_rng(0)
        first = at_once.render(sim, 64, cameras)   # not opened: one after another, on this thread
        assert not any(t.name.startswith("camera") for t in threading.enumerate())
        assert all(np.array_equal(f, sim.render(64, 64, camera_name=c)) for f, c in zip(first, cameras))
        at_once.open(sim, cameras)
        for _ in range(12):
            for size in (64, 128, 224):
                robosuites = [sim.render(size, size, camera_name=camera) for camera in cameras]
                for camera, frame in zip(cameras, robosuites):
                    assert np.array_equal(rendering.render_frame(sim, size, camera), frame), (camera, size)
                for camera, frame, drawn in zip(cameras, robosuites, at_once.render(sim, size, cameras)):
                    assert np.array_equal(drawn, frame), ("at once", camera, size)
            env.step(rng.uniform(-1, 1, 7), render=False)
        assert any(t.name.startswith("camera") for t in threading.enumerate())   # drawn on a thread of its own
    finally:
        at_once.close()
        env.close()
    assert not any(t.name.startswith("camera") for t in threading.enumerate())
    assert (max(skipped) > 10) if suite == "libero_object" else (max(skipped) == 0)
