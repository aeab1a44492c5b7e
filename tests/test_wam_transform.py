"""The prior a policy sees live equals the prior it was trained on.

A WAM trained on rotated frames that takes Cosmos's 9-D proprio, over a dataset stored
upright with LIBERO's 8-D state: precompute and online inference must both flip the
images and map the state, through the one WAM input transform. Checked for the embedded
WAM, for the same WAM behind `serve wam` (a real websocket server, in this process, with
the batched form) and behind a plain Cosmos-protocol server (one frame per request).
"""
from __future__ import annotations

import sys
import threading
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from support.blob_episodes import shared_blob_dataset  # noqa: E402

from wp_data.cache.precompute import PrecomputeOptions, precompute  # noqa: E402
from wp_data.cache.prior_cache import PriorCache  # noqa: E402
from wp_data.core.errors import UserError  # noqa: E402
from wp_data.lerobot.reader import DatasetReader  # noqa: E402
from wp_data.wam.interface import WamBatch  # noqa: E402
from wp_data.wam.live import LivePriors, live_cameras  # noqa: E402
from wp_data.wam.open import open_wam  # noqa: E402
from wp_data.wam.transform import PROPRIO_MAPS, input_transform  # noqa: E402

libero_proprio = PROPRIO_MAPS["libero_8_to_9"][2]

EPISODE = 2
RTOL, ATOL = 2e-3, 1e-4   # the cache keeps float16 (relative step 2**-11); latents are ~0.1


@pytest.fixture(scope="module")
def flip_wam(tmp_path_factory):
    """A tiny WAM whose training frames were rotated 180 degrees and that takes 9-D proprio."""
    import torch
    from wp_data.wam.tiny import TinyWam, TinyWamConfig, TinyWamNet

    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("flip_wam") / "wam"
    cfg = TinyWamConfig(image_size=32, width=16, action_dim=7, proprio_dim=9)
    TinyWam(TinyWamNet(cfg), preprocessing={"size": 32, "crop": 1.0, "flip": False,
                                            "image_orientation": "rotated_180"}).save(out)
    return out


@pytest.fixture(scope="module")
def served(flip_wam):
    """`serve wam` for the same WAM directory, in a thread of this process."""
    from wp_data.serving.wam_server import serve_wam
    ready, port = threading.Event(), {}
    threading.Thread(target=serve_wam, args=(str(flip_wam),), daemon=True,
                     kwargs={"port": 0, "ready": lambda p: (port.setdefault("p", p), ready.set())}).start()
    assert ready.wait(60)
    return f"ws://127.0.0.1:{port['p']}"


@pytest.fixture(scope="module")
def cosmos_served(flip_wam):
    """The same WAM as a plain Cosmos Policy server: no batched form, one `infer` per frame."""
    import asyncio
    from wp_data.wire.protocol import serve
    from wp_data.serving.wam_server import handle, wam_metadata
    from wp_data.wam.tiny import TinyWam

    wam = TinyWam.load(flip_wam)
    kinds = []

    def one_frame_only(request):
        kinds.append(request.get("type"))
        return handle(wam, request)

    meta = {k: v for k, v in wam_metadata(wam).items() if k not in ("batch_request", "max_batch")}
    ready, port = threading.Event(), {}
    threading.Thread(target=lambda: asyncio.run(serve(one_frame_only, meta, port=0, ready=lambda p: (
        port.setdefault("p", p), ready.set()))), daemon=True).start()
    assert ready.wait(60)
    return f"ws://127.0.0.1:{port['p']}", kinds


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return shared_blob_dataset(tmp_path_factory)


def live_episode(dataset, ep: int) -> list[dict]:
    """The episode as the live observations a policy gets: upright cameras by name, 8-D state."""
    reader = DatasetReader(dataset)
    agent, wrist = reader.frames(ep, "observation.images.agentview"), reader.frames(ep, "observation.images.wrist")
    state = reader.vectors(ep, "observation.state")
    return [{"agentview": agent[t], "wrist": wrist[t], "state": state[t], "instruction": reader.task(ep)}
            for t in range(reader.length(ep))]


@pytest.mark.parametrize("kind", ["embedded", "server", "cosmos_server"])
def test_online_prior_equals_the_cached_prior_frame_by_frame(kind, flip_wam, served, cosmos_served, dataset,
                                                             tmp_path):
    source = {"embedded": str(flip_wam), "server": served, "cosmos_server": cosmos_served[0]}[kind]
    cache_dir = tmp_path / "cache"
    precompute(dataset, source, cache_dir, PrecomputeOptions(batch_size=8, episodes=[EPISODE]))
    cache = PriorCache.open(cache_dir)
    prep = cache.manifest["wam"]["preprocessing"]
    assert prep["flip"] is True and prep["proprio"] == "libero_8_to_9" and prep["image_orientation"] == "upright"

    observations = live_episode(dataset, EPISODE)
    with open_wam(source, batch_size=1) as wam:
        priors = LivePriors(wam, live_cameras(cache.manifest["wam"]), state_dim=8)   # what Policy builds
        for t, obs in enumerate(observations):
            online = priors(obs)
            row = cache.row(EPISODE, t)
            np.testing.assert_allclose(online.latents[0], cache.latents[row].astype(np.float32), rtol=RTOL,
                                       atol=ATOL, err_msg=f"{kind}: latents of frame {t}")
            np.testing.assert_allclose(online.trajectory[0], cache.trajectory[row].astype(np.float32), rtol=RTOL,
                                       atol=ATOL, err_msg=f"{kind}: trajectory of frame {t}")

        # the check has teeth: the frames as they come (not rotated) give another prior
        t = 20
        obs = observations[t]
        raw = wam.predict(WamBatch({"primary": obs["agentview"][None], "wrist": obs["wrist"][None]},
                                   [obs["instruction"]], libero_proprio(obs["state"][None])))
        cached = cache.latents[cache.row(EPISODE, t)].astype(np.float32)
        assert not np.allclose(raw.latents[0], cached, rtol=10 * RTOL, atol=10 * ATOL)
    if kind == "cosmos_server":   # the client spoke the plain protocol: one frame per request
        assert set(cosmos_served[1]) == {"infer"} and len(cosmos_served[1]) >= 2 * len(observations)


def test_the_transform_is_data_and_refuses_what_it_cannot_feed(flip_wam):
    with open_wam(str(flip_wam)) as wam:
        spec = wam.spec
    t = input_transform(spec, {"primary": "cam_a", "wrist": "cam_b"}, "upright", 8, "state")
    assert (t.flip, t.proprio, list(t.views)) == (True, "libero_8_to_9", ["wrist", "primary"])
    assert not input_transform(spec, {"primary": "a", "wrist": "b"}, "rotated_180", 8).flip
    assert input_transform(spec, {"primary": "a", "wrist": "b"}, "upright", 9).proprio == "identity"
    with pytest.raises(UserError, match="takes proprio of 9 floats; no mapping from a state of 7"):
        input_transform(spec, {"primary": "a", "wrist": "b"}, "upright", 7)
    with pytest.raises(UserError, match=r"no source image for \['wrist'\]"):
        input_transform(spec, {"primary": "a"}, "upright", 8)
    frame = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(1, 2, 3, 3)
    batch = t.apply({"cam_a": frame, "cam_b": frame}, np.zeros((1, 8), np.float32), ["x"])
    assert np.array_equal(batch.images["primary"][0], frame[0, ::-1, ::-1])
    assert batch.proprio.shape == (1, 9) and batch.proprio[0, 8] == 1.0   # identity rotation: quaternion w = 1
    with pytest.raises(UserError, match=r"state 'state' has shape \(1, 7\), expected \[B, 8\]"):
        t.apply({"cam_a": frame, "cam_b": frame}, np.zeros((1, 7), np.float32), ["x"])


def test_probe_feeds_the_live_observation_through_the_transform(flip_wam, served, tmp_path):
    import torch
    from wp_data.serving.probe import probe
    from wp_data.wam.tiny import TinyWam, TinyWamConfig, TinyWamNet

    rows = probe(wam=str(flip_wam)) + probe(wam=served)
    assert [r["ok"] for r in rows] == [True, True], rows
    assert rows[1]["detail"]["latents"] == [1, 2, 8, 8, 8]
    # a WAM that the live 8-D state cannot feed fails the probe, as it would fail eval
    torch.manual_seed(0)
    TinyWam(TinyWamNet(TinyWamConfig(width=16, action_dim=7, proprio_dim=7))).save(tmp_path / "wam7")
    [row] = probe(wam=str(tmp_path / "wam7"))
    assert row["ok"] is False and "takes proprio of 7 floats; no mapping from a state of 8" in row["detail"]
