"""Issue 25 (round two) items that are more than a corpus row: library users get the same
range checks as the CLI, image payloads are checked before decode, paths are taken
literally, and the servers cap requests before reading them."""
from __future__ import annotations

import pytest

from wp_data.core.errors import UserError


# ---------------------------------------------------------------- item 10: library arguments

def test_library_functions_range_check_what_a_caller_passes(tmp_path):
    from wp_data.cache.episode_worker import PrecomputeOptions
    from wp_data.ingest.run import ingest
    from wp_data.shards import build_shards
    from wp_data.wam.training import TrainOptions
    with pytest.raises(UserError, match=r"shard rows 0 is out of range: expected >= 1"):
        PrecomputeOptions(shard_rows=0)
    with pytest.raises(UserError, match=r"batch size 0 is out of range"):
        TrainOptions(batch_size=0)
    with pytest.raises(UserError, match=r"horizon -2 is out of range: expected >= 1"):
        build_shards(tmp_path, tmp_path / "o", horizon=-2)
    with pytest.raises(UserError, match=r"image size 4096 is out of range: expected 8..1024"):
        build_shards(tmp_path, tmp_path / "o", image_size=4096)
    with pytest.raises(UserError, match=r"segment size -1 is out of range"):
        ingest([str(tmp_path)], tmp_path / "o", segment_size=-1)
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------- item 7: NaN proprio at the server

def test_serve_wam_answers_nan_proprio_with_an_error(tmp_path):
    import numpy as np
    from support.blob_episodes import untrained_wam_dir
    from wp_data.serving.wam_server import handle
    from wp_data.wam.tiny import TinyWam
    wam = TinyWam.load(untrained_wam_dir(tmp_path / "wam"))
    img = np.zeros((32, 32, 3), np.uint8)
    request = {"type": "infer", "primary": img, "wrist": img, "lang": "lift", "request_id": 3}
    assert handle(wam, {**request, "proprio": [0.0] * 8})["ok"] is True
    r = handle(wam, {**request, "proprio": [0.0] * 7 + [float("nan")]})
    assert r["ok"] is False and "'proprio' must be finite" in r["error"] and "column 7" in r["error"], r
    r = handle(wam, {**request, "type": "infer_batch", "primary": img[None].repeat(2, 0),
                     "wrist": img[None].repeat(2, 0), "proprio": [[0.0] * 8, [float("inf")] * 8]})
    assert r["ok"] is False and "first at row 1" in r["error"], r


# ---------------------------------------------------------------- item 14: request bytes capped before reading

def _raw_websocket(port: int):
    """A websocket handshake by hand, the server's metadata frame read: (socket, its reader)."""
    import base64
    import os
    import socket
    s = socket.create_connection(("127.0.0.1", port), timeout=30)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    f = s.makefile("rb")
    assert b" 101 " in f.readline()
    while f.readline() not in (b"\r\n", b""):
        pass
    assert _read_frame(f)[0] == 2          # metadata, binary
    return s, f


def _read_frame(f) -> tuple[int, bytes]:
    import struct
    b0, b1 = f.read(2)
    n = b1 & 0x7F
    n = struct.unpack(">H", f.read(2))[0] if n == 126 else struct.unpack(">Q", f.read(8))[0] if n == 127 else n
    return b0 & 0x0F, f.read(n)


def _close_code_for_declared_frame(port: int, declared: int) -> int:
    """Send only the header of a `declared`-byte binary frame and 1 kB of it: the close code."""
    import struct
    s, f = _raw_websocket(port)
    try:
        s.sendall(bytes([0x82, 0x80 | 127]) + struct.pack(">Q", declared) + b"\x00" * 4 + b"\x00" * 1024)
        while True:
            op, payload = _read_frame(f)
            if op == 8:
                return struct.unpack(">H", payload[:2])[0]
    finally:
        s.close()


@pytest.mark.parametrize("which", ["wam", "policy"])
def test_a_frame_over_the_cap_is_refused_from_its_header(which, tmp_path):
    """A 30 MB frame against `--max-mb 2`: closed with 1009 although only its header and 1 kB
    were ever sent, so the server never waited to read it whole; then it keeps serving."""
    import numpy as np
    from reliability.test_servers import policy_request, start_server, stop, wam_request
    from wp_data.wire.protocol import Client
    if which == "wam":
        from support.blob_episodes import untrained_wam_dir
        proc, url = start_server(["serve", "wam", str(untrained_wam_dir(tmp_path / "wam")), "--max-mb", "2"],
                                 "serving WAM")
    else:
        proc, url = start_server(["serve", "policy", "random", "--max-mb", "2"], "serving policy")
    try:
        port = int(url.rsplit(":", 1)[1])
        assert _close_code_for_declared_frame(port, 30_000_000) == 1009
        with Client(url) as c:
            assert c.metadata["max_request_bytes"] == 2_000_000
            assert c.call(wam_request(np.random.default_rng(0)) if which == "wam" else policy_request())["ok"]
    finally:
        assert "Traceback" not in stop(proc)


def test_serve_policy_caps_the_openpi_path_too():
    import numpy as np
    from wp_data.serving.policy_server import policy_handler
    from wp_data.policies.adapters import RandomPolicy
    handle = policy_handler(RandomPolicy(), max_bytes=1_000_000)
    obs = {"observation/wrist_image": np.zeros((32, 32, 3), np.uint8), "observation/state": np.zeros(8, np.float32),
           "prompt": "lift"}
    assert "actions" in handle({**obs, "observation/image": np.zeros((32, 32, 3), np.uint8)})
    r = handle({**obs, "observation/image": np.zeros((3000, 3000, 3), np.uint8)})   # 27 MB
    assert isinstance(r, str) and "27.0 MB" in r and "at most 1.0 MB" in r, r


BIG_CLIENTS = """
import sys, time
import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect
from wp_data.wire.protocol import packb
url, seconds = sys.argv[1], float(sys.argv[2])
side = 2830                                            # 2 views of 2830x2830x3: 48 MB
big = packb({"type": "infer", "primary": np.zeros((side, side, 3), np.uint8),
             "wrist": np.zeros((side, side, 3), np.uint8), "lang": "x", "proprio": [0.0] * 8})
end, codes = time.monotonic() + seconds, []
while time.monotonic() < end:
    with connect(url, max_size=None, compression=None, close_timeout=5) as ws:
        ws.recv(timeout=30)
        try:
            ws.send(big)
            ws.recv(timeout=30)
        except (ConnectionClosed, OSError):
            pass
        codes.append(ws.close_code)
print(sorted(set(codes)), len(codes))
"""


def test_big_clients_do_not_slow_a_small_one(tmp_path):
    """Three clients (processes) sending 48 MB requests to `serve wam` (default cap 32 MB):
    each is refused from its frame header, and a small client's latency stays about that of
    its own compute."""
    import subprocess
    import sys
    import time

    import numpy as np
    from support.blob_episodes import untrained_wam_dir
    from reliability.common import REPO
    from reliability.test_servers import start_server, stop, wam_request
    from wp_data.wire.protocol import Client
    proc, url = start_server(["serve", "wam", str(untrained_wam_dir(tmp_path / "wam"))], "serving WAM")
    try:
        with Client(url) as small:
            rng = np.random.default_rng(0)
            for _ in range(5):                              # warm up: the small client alone
                small.call(wam_request(rng))
            alone = []
            for _ in range(20):
                t = time.perf_counter()
                assert small.call(wam_request(rng))["ok"]
                alone.append(time.perf_counter() - t)
            bigs = [subprocess.Popen([sys.executable, "-c", BIG_CLIENTS, url, "6"], cwd=REPO, text=True,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE) for _ in range(3)]
            time.sleep(2)                                   # they import and start sending
            loaded = []
            for _ in range(40):
                t = time.perf_counter()
                assert small.call(wam_request(rng))["ok"]
                loaded.append(time.perf_counter() - t)
            outs = [b.communicate(timeout=120) for b in bigs]
        for out, err in outs:
            assert out.startswith("[1009]"), (out, err[-2000:])
        p50_alone, p50_loaded = float(np.median(alone)), float(np.median(loaded))
        print(f"small client p50: alone {p50_alone * 1e3:.1f} ms, beside 3 big clients {p50_loaded * 1e3:.1f} ms, "
              f"max {max(loaded) * 1e3:.1f} ms; big requests refused: {[o.split()[-1] for o, _ in outs]}")
        assert p50_loaded < p50_alone + 0.25 and max(loaded) < 5.0, (alone, loaded)   # 2 shared cores
    finally:
        assert "Traceback" not in stop(proc)


# ---------------------------------------------------------------- item 13: paths taken literally, lying bag indexes

def test_a_path_that_exists_is_taken_literally_before_it_is_globbed(tmp_path):
    """`ingest 'ds[1]'` with a folder named ds[1]: that folder, not ds1 (what the glob matches)."""
    import json
    from support.factories import write_libero_hdf5
    from reliability.common import REPO
    from wp_data.cli import main
    (tmp_path / "ds[1]").mkdir()
    (tmp_path / "ds1").mkdir()
    write_libero_hdf5(tmp_path / "ds[1]" / "literal.hdf5", n_demos=2, T=8, size=32)
    write_libero_hdf5(tmp_path / "ds1" / "globbed.hdf5", n_demos=2, T=8, size=32, seed=3)
    assert main(["ingest", str(tmp_path / "ds[1]"), "--profile", str(REPO / "pipelines/libero_hdf5.yaml"),
                 "--out", str(tmp_path / "out")]) == 0
    report = json.loads((tmp_path / "out" / "ingest_report.json").read_text())
    assert [p.rsplit("/", 1)[-1] for p in report["sources"]] == ["literal.hdf5"]
    from wp_data.sources import expand_sources
    assert [p.name for p in expand_sources([str(tmp_path / "ds[1-9]")])] == ["globbed.hdf5"]   # a glob still globs


def test_ingest_warns_about_a_ros2_bag_whose_metadata_counts_lie(tmp_path, capsys):
    import json

    import yaml
    from support.recording_factory import TOPICS, write_teleop_recording
    from reliability.common import REPO
    from wp_data.cli import main
    bag = tmp_path / "bag"
    truth = write_teleop_recording(bag, "rosbag2_sqlite3", seconds=1.0)
    joints = TOPICS["joints"]
    n = len(truth["topics"][joints]["log_ns"])
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())
    next(t for t in meta["rosbag2_bagfile_information"]["topics_with_message_count"]
         if t["topic_metadata"]["name"] == joints)["message_count"] = n + 5
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    spec = yaml.safe_load((REPO / "pipelines/teleop_ros2_panda.yaml").read_text())
    spec["episodes"] = {"split": "per_file"}
    for c in spec["cameras"]:
        c["resize"] = [48, 64]
    (tmp_path / "panda.yaml").write_text(yaml.safe_dump(spec))
    capsys.readouterr()
    assert main(["ingest", str(bag), "--profile", str(tmp_path / "panda.yaml"), "--out", str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err
    want = f"{joints}: {n} message(s) read; metadata.yaml: {n + 5} (RECORDING_COUNT_MISMATCH)"
    assert f"warning: {bag}: {want}" in err, err
    report = json.loads((tmp_path / "out" / "ingest_report.json").read_text())
    # (the shipped Panda profile aligns with nearest, so the report also warns about look-ahead)
    assert [w for w in report["warnings"] if "metadata.yaml" in w] == [f"{bag}: {want}"]


# ---------------------------------------------------------------- item 5: image payloads checked before decode

@pytest.mark.parametrize("payload", ["empty", "bomb"])
def test_a_bad_jpeg_payload_is_a_finding_and_a_quarantine_not_a_traceback(payload, tmp_path, capfd, tiny_recording):
    import json

    from support.recording_factory import TOPICS
    from reliability.common import jpeg_bomb, mcap_with_jpeg
    from reliability.test_lying_inputs import panda_profile
    from wp_data.cli import main
    bad = tmp_path / "bad.mcap"
    t = mcap_with_jpeg(tiny_recording, bad, TOPICS["front"], (lambda j: b"") if payload == "empty" else jpeg_bomb)
    words = "empty jpeg payload" if payload == "empty" else "declares 30000x30000"
    profile = panda_profile(tmp_path)
    capfd.readouterr()
    assert main(["validate", str(bad), "--profile", str(profile), "--no-progress", "--json", str(tmp_path / "r.json")]) == 1
    found = [f for f in json.loads((tmp_path / "r.json").read_text())["findings"] if f["check"] == "DECODE_ERROR"]
    assert len(found) == 1 and words in found[0]["message"] and found[0]["episode"] == "0", found
    assert main(["ingest", str(bad), "--profile", str(profile), "--out", str(tmp_path / "ds")]) == 2
    err = capfd.readouterr().err
    assert "Traceback" not in err
    assert "quarantined" in err and words in err and TOPICS["front"] in err and f"t={t / 1e9:.6f}s" in err, err
    assert not (tmp_path / "ds").exists()
