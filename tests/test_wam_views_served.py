"""A WAM trained on any rig's cameras is served by `serve wam`: an SO-100 set recorded with
cameras `laptop` and `phone` (and a 3-camera and a 1-camera rig) goes `wam train` ->
`serve wam` -> `precompute --wam ws://...` -> `cache verify`, and the served priors are the
in-process ones, byte for byte. A dataset without one of the WAM's cameras, or a request
with other views, is refused naming both lists."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from support.lerobot_rig import SO100_NAMES, so100_episode, write_lerobot_dataset, write_so100
from support.servers import in_thread
from wp_data.cli import main
from wp_data.wire.protocol import Client
from wp_data.wam.tiny import TinyWam

WAM_SMALL = ["--steps", "10", "--batch-size", "8", "--width", "8"]


def write_rig(root: Path, cameras: list[str], episodes: int = 2, T: int = 30) -> Path:
    """An SO-100 arm seen by `cameras` (lerobot's writer): each a differently shifted view of Rig A's two."""
    rng = np.random.default_rng(1)
    eps = []
    for e in range(episodes):
        ep = so100_episode(T + 3 * e, rng)
        base = [ep["images"]["laptop"], ep["images"]["phone"]]
        ep["images"] = {cam: np.ascontiguousarray(np.roll(base[i % 2], 7 * i, axis=2)) for i, cam in enumerate(cameras)}
        eps.append(ep)
    return write_lerobot_dataset(root, 30, eps, SO100_NAMES, SO100_NAMES, "so100_follower", cameras)


def serve(wam: Path) -> str:
    from wp_data.serving.wam_server import serve_wam
    return in_thread(lambda ready: serve_wam(str(wam), port=0, ready=ready))


@pytest.fixture(scope="module")
def rigs(tmp_path_factory) -> dict[str, tuple[Path, Path, str]]:
    """Per rig: (dataset, trained WAM, URL of `serve wam` for it)."""
    root = tmp_path_factory.mktemp("rigs")
    write_so100(root / "so100", n_episodes=2, T=30)   # returns its truth, not its path
    datasets = {"so100": root / "so100",
                "three": write_rig(root / "three", ["front", "side", "wrist"]),
                "one": write_rig(root / "one", ["top"])}
    out = {}
    for name, data in datasets.items():
        wam = root / f"wam_{name}"
        assert main(["wam", "train", str(data), "--out", str(wam), *WAM_SMALL]) == 0
        out[name] = (data, wam, serve(wam))
    return out


@pytest.mark.parametrize("rig, views", [("so100", ["laptop", "phone"]), ("three", ["front", "side", "wrist"]),
                                        ("one", ["top"])])
def test_served_priors_are_the_in_process_priors(rigs, rig, views, tmp_path):
    data, wam, url = rigs[rig]
    assert TinyWam.load(wam).spec.views == views
    served, local = tmp_path / "served", tmp_path / "local"
    assert main(["precompute", str(data), "--wam", url, "--out", str(served)]) == 0
    assert main(["cache", "verify", str(served), "--dataset", str(data)]) == 0
    assert main(["precompute", str(data), "--wam", str(wam), "--out", str(local)]) == 0
    manifest = json.loads((served / "manifest.json").read_text())
    assert manifest["wam"]["views"] == views
    assert manifest["wam"]["preprocessing"]["views"] == {v: f"observation.images.{v}" for v in views}
    assert manifest["wam"] == json.loads((local / "manifest.json").read_text())["wam"]
    shards = sorted(p.relative_to(local) for p in (local / "shards").iterdir())
    assert shards and shards == sorted(p.relative_to(served) for p in (served / "shards").iterdir())
    for shard in shards:
        assert (served / shard).read_bytes() == (local / shard).read_bytes(), shard


def test_metadata_says_the_views_and_the_cameras_they_were_trained_on(rigs):
    with Client(rigs["three"][2]) as c:
        meta = c.metadata
    assert meta["views"] == ["front", "side", "wrist"]
    assert meta["view_keys"] == {v: f"observation.images.{v}" for v in meta["views"]}
    assert meta["view_sizes"] == {v: [32, 32] for v in meta["views"]}
    assert meta["latent_shape"][0] == 3


def test_a_dataset_lacking_a_wam_view_is_refused_naming_both_lists(rigs, tmp_path, capsys):
    data, _, _ = rigs["three"]
    url = rigs["so100"][2]
    assert main(["precompute", str(data), "--wam", url, "--out", str(tmp_path / "cache")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "observation.images.front" in err[0] and "laptop=observation.images.laptop" in err[0], err[0]
    assert "phone=observation.images.phone" in err[0] and url in err[0]


def test_a_request_with_other_views_is_refused_and_the_connection_stays_open(rigs):
    url = rigs["so100"][2]
    img = np.zeros((48, 64, 3), np.uint8)
    with Client(url) as c:
        cosmos = c.call({"type": "infer", "primary": img, "wrist": img, "lang": "pick", "proprio": None,
                         "request_id": 1})
        assert cosmos["ok"] is False and cosmos["request_id"] == 1
        assert "['primary', 'wrist']" in cosmos["error"] and "['laptop', 'phone']" in cosmos["error"]
        state = [0.0] * 6
        good = c.call({"type": "infer", "laptop": img, "phone": img, "lang": "pick", "proprio": state})
        assert good["ok"] is True
        assert good["data"]["future_laptop"].shape == (32, 32, 3) and "future_phone" in good["data"]
        assert good["data"]["future_image_latents"].shape[0] == 2


def test_frames_too_large_for_one_request_go_in_fewer_per_request(rigs, tmp_path):
    """A server's `max_request_bytes` bounds a request: an SO-100's two 480x640 cameras are 1.8 MB
    a frame, so 32 of them would be refused unread on every retry. Here 48x64 frames, 40 kB."""
    from wp_data.serving.wam_server import serve_wam
    from wp_data.wam.interface import WamBatch
    from wp_data.wam.open import open_wam
    data, wam, _ = rigs["so100"]
    url = in_thread(lambda ready: serve_wam(str(wam), port=0, ready=ready, max_bytes=40_000))
    img = np.zeros((8, 48, 64, 3), np.uint8)
    with open_wam(url) as remote:
        assert remote.frames_per_request(WamBatch({"laptop": img, "phone": img}, ["x"] * 8, np.zeros((8, 6)))) == 2
    served, local = tmp_path / "served", tmp_path / "local"
    assert main(["precompute", str(data), "--wam", url, "--out", str(served)]) == 0
    assert main(["precompute", str(data), "--wam", str(wam), "--out", str(local)]) == 0
    a, b = np.load(served / "shards" / "shard-00000.npy"), np.load(local / "shards" / "shard-00000.npy")
    for field in ("latents", "trajectory", "value"):   # other passes: the same to float16's precision
        np.testing.assert_allclose(a[field].astype(np.float32), b[field].astype(np.float32), atol=4e-3, rtol=4e-3)


def test_live_priors_through_the_server_are_the_local_ones(rigs):
    from wp_data.wam.live import LivePriors
    from wp_data.wam.open import open_wam
    data, wam, url = rigs["so100"]
    rng = np.random.default_rng(0)
    obs = {"laptop": rng.integers(0, 255, (48, 64, 3), np.uint8), "phone": rng.integers(0, 255, (48, 64, 3), np.uint8),
           "state": np.zeros(6, np.float32), "instruction": "pick up the cube"}
    with open_wam(url) as remote, open_wam(str(wam)) as local:
        a, b = LivePriors(remote, state_dim=6)(obs), LivePriors(local, state_dim=6)(obs)
    np.testing.assert_array_equal(a.latents, b.latents)
    np.testing.assert_array_equal(a.trajectory, b.trajectory)


def test_a_view_named_like_a_protocol_field_cannot_be_served():
    from types import SimpleNamespace

    from wp_data.core.errors import UserError
    from wp_data.serving.wam_server import check_view_names
    with pytest.raises(UserError, match="'lang'"):
        check_view_names(SimpleNamespace(views=["lang", "phone"]))
