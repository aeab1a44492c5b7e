"""`serve wam` and `serve policy` as real processes on loopback: bound to 127.0.0.1 by
default, malformed / oversized requests answered with an error and the connection closed
while the server keeps serving, an idle connection dropped, and a bounded load test
(8 clients x 200 requests against `serve wam` with a tiny WAM) with zero errors; its
latency percentiles go to benchmarks/results/server_load.json.
"""
from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from reliability.common import REPO, RESULTS
from wp_data.wire.protocol import MAX_MESSAGE_BYTES, Client, packb, serve, unpackb

CLIENTS, REQUESTS = 8, 200


def start_server(argv: list[str], banner: str):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "wp_data.cli", *argv, "--port", "0"], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    if banner not in line:
        proc.kill()
        pytest.fail(f"server did not start: {line!r} {proc.stderr.read()[-2000:]}")
    return proc, line.strip().rsplit(" ", 1)[-1]


def stop(proc) -> str:
    proc.kill()
    _, err = proc.communicate(timeout=30)
    return err


@pytest.fixture(scope="module")
def wam_server(tmp_path_factory):
    from support.blob_episodes import untrained_wam_dir
    wam = untrained_wam_dir(tmp_path_factory.mktemp("srv") / "wam")
    proc, url = start_server(["serve", "wam", str(wam)], "serving WAM")
    yield proc, url
    err = stop(proc)
    assert "Traceback" not in err, err


@pytest.fixture(scope="module")
def policy_server():
    proc, url = start_server(["serve", "policy", "random"], "serving policy")
    yield proc, url
    err = stop(proc)
    assert "Traceback" not in err, err


def wam_request(rng: np.random.Generator) -> dict:
    return {"type": "infer", "primary": rng.integers(0, 255, (32, 32, 3), np.uint8),
            "wrist": rng.integers(0, 255, (32, 32, 3), np.uint8), "lang": "push the blob to the left corner",
            "proprio": rng.normal(size=8).tolist(), "request_id": int(rng.integers(1 << 30))}


def policy_request() -> dict:
    img = np.zeros((32, 32, 3), np.uint8)
    return {"type": "infer", "examples": [{"image": [img, img], "lang": "lift", "state": [0.0] * 8}], "request_id": 7}


def listening_addresses(port: int) -> set[str]:
    """Local addresses of LISTEN sockets on `port`, from /proc/net/tcp{,6}."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if state == "0A" and int(p, 16) == port:
                found.add(addr)
    return found


@pytest.mark.parametrize("which", ["wam", "policy"])
def test_bound_to_loopback_by_default(which, wam_server, policy_server):
    from wp_data.cli import build_parser
    args = build_parser().parse_args(["serve", which, "x"])
    assert args.host == "127.0.0.1"
    _, url = wam_server if which == "wam" else policy_server
    assert url.startswith("ws://127.0.0.1:")
    assert listening_addresses(int(url.rsplit(":", 1)[1])) == {"0100007F"}   # 127.0.0.1 only, no 0.0.0.0 / ::


MALFORMED = {
    "not msgpack": b"\xc1\xc1\xc1",
    "truncated msgpack": packb({"type": "infer", "lang": "x" * 50})[:20],
    "not a map": packb([1, 2, 3]),
    "object dtype array": msgpack.packb(
        {"primary": {b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "|O", b"shape": [1]}}, use_bin_type=True),
    "array lies about its size": msgpack.packb(
        {"primary": {b"__ndarray__": True, b"data": b"\x00" * 3, b"dtype": "<f4", b"shape": [1 << 40, 1 << 30]}},
        use_bin_type=True),
    "text frame": "{\"type\": \"infer\"}",
}


def _raw_exchange(url: str, payload) -> tuple[dict | None, int | None]:
    """Send one raw frame; return (error answer, close code)."""
    with connect(url, max_size=MAX_MESSAGE_BYTES, compression=None) as ws:
        unpackb(ws.recv(timeout=30))                  # metadata
        ws.send(payload)
        answer = None
        try:
            answer = unpackb(ws.recv(timeout=30))
            ws.recv(timeout=30)
        except ConnectionClosed:
            pass
        return answer, ws.close_code


@pytest.mark.parametrize("which", ["wam", "policy"])
@pytest.mark.parametrize("kind", sorted(MALFORMED))
def test_malformed_request_gets_an_error_and_a_close(kind, which, wam_server, policy_server):
    proc, url = wam_server if which == "wam" else policy_server
    answer, code = _raw_exchange(url, MALFORMED[kind])
    assert answer is not None and answer["ok"] is False and answer["status"] == "error" and answer["error"], answer
    assert code == 1003, code
    assert proc.poll() is None
    with Client(url) as c:   # the server keeps serving
        r = c.call(wam_request(np.random.default_rng(0)) if which == "wam" else policy_request())
        assert r["ok"] is True, r


@pytest.mark.parametrize("which", ["wam", "policy"])
def test_oversized_request_is_refused_and_the_server_keeps_serving(which, wam_server, policy_server):
    proc, url = wam_server if which == "wam" else policy_server
    big = {"type": "infer", "primary": np.zeros(MAX_MESSAGE_BYTES + 1024, np.uint8)}
    with connect(url, max_size=MAX_MESSAGE_BYTES, compression=None, close_timeout=5) as ws:
        unpackb(ws.recv(timeout=30))
        try:
            ws.send(packb(big))
            ws.recv(timeout=30)
        except ConnectionClosed:
            pass
        assert ws.close_code == 1009   # "message too big", sent by the server before reading the payload
    assert proc.poll() is None
    with Client(url) as c:
        assert c.call(wam_request(np.random.default_rng(1)) if which == "wam" else policy_request())["ok"] is True


def test_bad_field_is_an_error_answer_and_the_connection_stays_open(wam_server):
    _, url = wam_server
    with Client(url) as c:
        bad = dict(wam_request(np.random.default_rng(2)), primary=np.zeros((32, 32, 3), np.float32))
        r = c.call(bad)
        assert r["ok"] is False and "'primary' must be a uint8" in r["error"] and r["request_id"] == bad["request_id"]
        assert c.call(wam_request(np.random.default_rng(3)))["ok"] is True


def test_idle_connection_is_dropped():
    srv = ThreadServer(lambda r: {"ok": True}, idle_timeout_s=0.5)
    try:
        with connect(srv.url) as ws:
            ws.recv(timeout=5)
            t0 = time.perf_counter()
            with pytest.raises(ConnectionClosed):
                ws.recv(timeout=10)
            assert time.perf_counter() - t0 < 5
    finally:
        srv.stop()


def test_load_8_clients_x_200_requests_without_errors(wam_server):
    proc, url = wam_server

    def client(i: int) -> tuple[list[float], int]:
        rng, lat, errors = np.random.default_rng(i), [], 0
        with Client(url) as c:
            for _ in range(REQUESTS):
                req = wam_request(rng)
                t0 = time.perf_counter()
                try:
                    r = c.call(req)
                    ok = r["ok"] is True and r["request_id"] == req["request_id"] and r["data"]["action_chunk"].shape == (16, 7)
                except Exception:
                    ok = False
                lat.append(time.perf_counter() - t0)
                errors += not ok
        return lat, errors

    t0 = time.perf_counter()
    with ThreadPoolExecutor(CLIENTS) as pool:
        results = list(pool.map(client, range(CLIENTS)))
    wall = time.perf_counter() - t0
    lat = np.array([x for r in results for x in r[0]]) * 1000
    errors = sum(r[1] for r in results)
    p50, p95, p99 = (float(np.percentile(lat, q)) for q in (50, 95, 99))
    figures = {"server": "serve wam (tiny WAM, 32 px, untrained, torch threads 1)", "clients": CLIENTS,
               "requests_per_client": REQUESTS, "requests": int(lat.size), "errors": errors,
               "latency_ms": {"p50": round(p50, 2), "p95": round(p95, 2), "p99": round(p99, 2),
                              "max": round(float(lat.max()), 2)},
               "throughput_rps": round(lat.size / wall, 1), "wall_s": round(wall, 2), "cpus": os.cpu_count(),
               "load_avg_1m": round(os.getloadavg()[0], 2)}
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "server_load.json").write_text(json.dumps(figures, indent=2))
    print(json.dumps(figures))
    assert lat.size == CLIENTS * REQUESTS and errors == 0
    assert proc.poll() is None


def test_respond_turns_handler_failures_into_error_answers():
    """The protocol layer's last line: a raising handler, or an answer that cannot be packed
    (an object array), still produces an error map on the wire."""
    from wp_data.wire.protocol import respond

    def boom(request):
        raise RuntimeError("model fell over")
    r = unpackb(respond(boom, {"request_id": 5}))
    assert r["ok"] is False and r["error"] == "RuntimeError: model fell over" and r["request_id"] == 5
    r = unpackb(respond(lambda req: {"ok": True, "data": np.array([object()])}, {"request_id": 6}))
    assert r["ok"] is False and "refused numpy dtype" in r["error"]


class ThreadServer:
    """protocol.serve in a thread, for handlers that are slow on purpose."""

    def __init__(self, handler, **kw):
        self.loop, ready, self.port = asyncio.new_event_loop(), threading.Event(), None

        def run():
            asyncio.set_event_loop(self.loop)
            self.task = self.loop.create_task(serve(handler, {"env": "test"}, port=0, **kw,
                                                    ready=lambda p: (setattr(self, "port", p), ready.set())))
            try:
                self.loop.run_until_complete(self.task)
            except asyncio.CancelledError:
                pass

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()
        assert ready.wait(10)
        self.url = f"ws://127.0.0.1:{self.port}"

    def stop(self):
        self.loop.call_soon_threadsafe(self.task.cancel)
        self.thread.join(10)


def test_client_times_out_on_a_silent_server_and_names_a_closed_connection():
    from wp_data.wire.protocol import ProtocolError

    def slow(request):
        time.sleep(float(request.get("sleep", 0)))
        return {"ok": True}
    srv = ThreadServer(slow)
    try:
        with Client(srv.url, timeout_s=0.3) as c:
            assert c.call({"sleep": 0})["ok"] is True
            t0 = time.perf_counter()
            with pytest.raises(ProtocolError, match=r"no answer within 0.3 s"):
                c.call({"sleep": 1.5})
            assert time.perf_counter() - t0 < 1.2
        c = Client(srv.url, timeout_s=5)
        c._ws.send(b"\xc1")                        # malformed: the server answers, then closes
        assert c.receive()["ok"] is False
        with pytest.raises(ProtocolError, match="connection closed"):
            c.call({"sleep": 0})
    finally:
        srv.stop()
