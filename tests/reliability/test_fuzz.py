"""Fuzzing, bounded: hypothesis over the recording readers (mutated MCAP / ROS 1 bytes), the
protocol decoder, the request handling of `serve wam` and `serve policy`, and the YAML
loaders (profile, pipeline, train recipe). The promise: bad bytes give UserError /
SourceError (a clear message), never another exception. Examples run are counted into
benchmarks/results/fuzz.json for docs/reliability.md.
"""
from __future__ import annotations

import json
import shutil
import tempfile
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from reliability.common import REPO, RESULTS
from wp_data.core.errors import UserError
from wp_data.wire.protocol import ProtocolError, packb, unpackb

RUNS: Counter = Counter()
# what the fuzzers' examples came to (outcome -> count): each test asserts that its examples
# reached both the refusal and the acceptance path, so a fuzzer whose inputs were all refused up
# front (or all harmless) fails instead of passing on nothing. The hypothesis-decorated bodies
# stay as they were: derandomize seeds each from its source, and an edit would redraw its examples.
OUTCOMES: Counter = Counter()


def drawn(fuzz) -> Counter:
    """The outcomes of the examples that `fuzz()` ran."""
    before = OUTCOMES.copy()
    fuzz()
    return OUTCOMES - before
FAST = dict(deadline=None, derandomize=True, database=None,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
SCRATCH = Path(tempfile.mkdtemp(prefix="wp_fuzz_"))


@pytest.fixture(scope="module", autouse=True)
def record_counts():
    yield
    shutil.rmtree(SCRATCH, ignore_errors=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "fuzz.json").write_text(json.dumps({"examples": dict(RUNS), "total": sum(RUNS.values())}, indent=2))


# ---------------------------------------------------------------- recording readers

@pytest.fixture(scope="module")
def recordings():
    from support.recording_factory import write_teleop_recording
    d = SCRATCH / "recordings"
    d.mkdir()
    out = {}
    for fmt, name in (("mcap", "r.mcap"), ("rosbag1", "r.bag")):
        write_teleop_recording(d / name, fmt, seconds=0.4, size=(16, 20), joint_hz=100.0)
        out[fmt] = (d / name).read_bytes()
    return out


def _profile():
    from wp_data.core.profile import load_profile
    p = load_profile(REPO / "pipelines" / "teleop_ros2_panda.yaml")
    p.episodes.split = "per_file"
    return p


mutations = st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 255)), min_size=1, max_size=6)


def _mutate(data: bytes, edits, cut: float | None) -> bytes:
    b = bytearray(data)
    for where, value in edits:
        b[int(where * len(b))] = value
    return bytes(b[: int(len(b) * cut)] if cut is not None else b)


def _read_all(path: Path, profile) -> None:
    from wp_data.sources import recording
    try:
        recording.read_streams(path, None)
        for ep in recording.list_episodes(path, profile):
            recording.read_episode(path, ep, profile)
    except UserError:
        OUTCOMES["refused"] += 1
        raise
    OUTCOMES["read"] += 1


@pytest.mark.parametrize("fmt, suffix, n", [("mcap", ".mcap", 120), ("rosbag1", ".bag", 60)])
def test_mutated_recordings_raise_only_source_errors(recordings, fmt, suffix, n):
    profile = _profile()

    @settings(max_examples=n, **FAST)
    @given(edits=mutations, cut=st.none() | st.floats(0.05, 1.0))
    def run(edits, cut):
        RUNS[f"recording_{fmt}"] += 1
        path = SCRATCH / f"fuzz{suffix}"
        path.write_bytes(_mutate(recordings[fmt], edits, cut))
        try:
            _read_all(path, profile)
        except UserError:
            pass
    outcomes = drawn(run)
    assert outcomes["refused"] > 0 and outcomes["read"] > 0, outcomes


# ---------------------------------------------------------------- protocol decoding

def test_unpackb_of_random_bytes_raises_only_protocol_errors():
    @settings(max_examples=400, **FAST)
    @given(st.binary(max_size=512))
    def run(data):
        RUNS["unpackb_bytes"] += 1
        try:
            unpackb(data)
            OUTCOMES["decoded"] += 1
        except ProtocolError:
            OUTCOMES["refused"] += 1
    outcomes = drawn(run)
    assert outcomes["refused"] > 0 and outcomes["decoded"] > 0, outcomes


array_maps = st.fixed_dictionaries({
    b"__ndarray__": st.sampled_from([True, 1, None]),
    b"data": st.binary(max_size=64) | st.integers() | st.text(max_size=5),
    b"dtype": st.sampled_from(["<f4", "|u1", "<i8", "|O", "<c8", "V8", "bogus", "<U3", "|b1"]) | st.integers(),
    b"shape": st.lists(st.integers(-3, 2 ** 40), max_size=4) | st.text(max_size=3) | st.none(),
})
scalar_maps = st.fixed_dictionaries({b"__npgeneric__": st.just(True),
                                     b"data": st.integers() | st.floats() | st.binary(max_size=8) | st.none(),
                                     b"dtype": st.sampled_from(["<f4", "|O", "<c16", "x"])})


@settings(max_examples=300, **FAST)
@given(st.dictionaries(st.text(max_size=4), array_maps | scalar_maps, max_size=3))
def test_unpackb_of_lying_array_maps_raises_only_protocol_errors(obj):
    RUNS["unpackb_arrays"] += 1
    try:
        raw = msgpack.packb(obj, use_bin_type=True)
    except (OverflowError, TypeError):
        return
    try:
        out = unpackb(raw)
    except ProtocolError:
        return
    for v in out.values():   # whatever decoded is a sane array
        if isinstance(v, np.ndarray):
            assert v.dtype.kind not in "OVc"


arrays = st.builds(lambda shape, dtype: np.zeros(shape, dtype),
                   st.lists(st.integers(0, 5), max_size=5).map(tuple), st.sampled_from([np.uint8, np.float32, np.float64, np.int16, bool]))
values = st.none() | st.booleans() | st.integers(-2 ** 63, 2 ** 63 - 1) | st.floats() | st.text(max_size=8) | arrays \
    | st.lists(st.floats() | st.text(max_size=3), max_size=10)
WAM_KEYS = ["type", "primary", "wrist", "lang", "proprio", "flip_images", "return_images", "request_id"]


def _valid_wam_request(rng_seed: int) -> dict:
    rng = np.random.default_rng(rng_seed)
    return {"type": "infer", "primary": rng.integers(0, 255, (32, 32, 3), np.uint8),
            "wrist": rng.integers(0, 255, (32, 32, 3), np.uint8), "lang": "push", "proprio": [0.0] * 8}


@pytest.fixture(scope="module")
def tiny_wam():
    from support.blob_episodes import untrained_wam_dir
    from wp_data.wam.tiny import TinyWam
    return TinyWam.load(untrained_wam_dir(SCRATCH / "wam"))


def _answered(handler, request: dict, specific: bool) -> None:
    """The server's path: the request crosses the wire (msgpack), `protocol.respond` answers.
    With `specific`, the handler itself must answer (a UserError message naming the field),
    not fall through to the generic 'SomeError: ...' answer of the protocol layer."""
    from wp_data.wire.protocol import decode_request, respond
    req = decode_request(packb(request))
    if specific:
        response = handler(req)
    else:
        response = unpackb(respond(handler, req))
    assert isinstance(response, dict) and response.get("ok") in (True, False)
    if response["ok"] is False:
        assert isinstance(response["error"], str) and response["error"]
    packb(response)
    OUTCOMES["answered" if response["ok"] else "refused"] += 1


def _wam_fuzz(tiny_wam, specific: bool, n: int) -> None:
    from wp_data.serving.wam_server import handle

    @settings(max_examples=n, **FAST)
    @given(base=st.booleans(), changes=st.dictionaries(st.sampled_from(WAM_KEYS), values
                                                         | st.sampled_from(["infer", "infer_batch", "nope"]), max_size=4),
           drop=st.sets(st.sampled_from(WAM_KEYS), max_size=3))
    def run(base, changes, drop):
        RUNS[f"serve_wam_requests{'_handler' if specific else ''}"] += 1
        req = _valid_wam_request(0) if base else {}
        req.update(changes)
        for k in drop:
            req.pop(k, None)
        _answered(lambda r: handle(tiny_wam, r), req, specific)
    run()


def _policy_fuzz(specific: bool, n: int) -> None:
    from wp_data.policies.adapters import RandomPolicy
    from wp_data.serving.policy_server import policy_handler
    handle = policy_handler(RandomPolicy())
    example = st.fixed_dictionaries({}, optional={"image": st.lists(arrays | values, max_size=3) | values,
                                                  "lang": values, "state": values})

    @settings(max_examples=n, **FAST)
    @given(kind=st.sampled_from(["infer", "reset", "other"]) | values,
           examples=st.lists(example | values, max_size=3) | values)
    def run(kind, examples):
        RUNS[f"serve_policy_requests{'_handler' if specific else ''}"] += 1
        _answered(handle, {"type": kind, "examples": examples, "request_id": 1}, specific)
    run()


def test_serve_wam_answers_every_fuzzed_request(tiny_wam):
    outcomes = drawn(lambda: _wam_fuzz(tiny_wam, specific=False, n=200))
    assert outcomes["answered"] > 0 and outcomes["refused"] > 0, outcomes


def test_serve_policy_answers_every_fuzzed_request():
    # each drawn request comes back as an answer or a refusal with a message, never an error;
    # most are refused (few draws are a whole infer or a bare reset), and which ones are
    # depends on the draws, so only that every request got one outcome is asserted
    runs = RUNS["serve_policy_requests"]
    outcomes = drawn(lambda: _policy_fuzz(specific=False, n=200))
    assert outcomes["refused"] > 0, outcomes
    assert sum(outcomes.values()) == RUNS["serve_policy_requests"] - runs >= 100, outcomes


def test_serve_wam_bad_fields_get_specific_messages(tiny_wam):
    outcomes = drawn(lambda: _wam_fuzz(tiny_wam, specific=True, n=100))
    assert outcomes["answered"] > 0 and outcomes["refused"] > 0, outcomes


def test_serve_policy_bad_fields_get_specific_messages():
    outcomes = drawn(lambda: _policy_fuzz(specific=True, n=100))
    assert outcomes["answered"] > 0 and outcomes["refused"] > 0, outcomes


# ---------------------------------------------------------------- YAML loaders

def _loaders():
    from wp_data.pipeline.run import load_pipeline
    from wp_data.core.profile import load_profile
    from wp_data.train.recipe import load_recipe
    return {"profile": (load_profile, REPO / "pipelines" / "libero_hdf5.yaml"),
            "pipeline": (load_pipeline, REPO / "pipelines" / "demo.yaml"),
            "recipe": (load_recipe, REPO / "train" / "tiny_cpu.yaml")}


yaml_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=6),
                           lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=6), c, max_size=3),
                           max_leaves=12)


@pytest.mark.parametrize("kind", ["profile", "pipeline", "recipe"])
def test_yaml_loaders_raise_only_user_errors(kind):
    load, good = _loaders()[kind]
    text = good.read_text()
    path = SCRATCH / f"{kind}.yaml"

    def check(data: bytes) -> None:
        path.write_bytes(data)
        try:
            load(path)
            OUTCOMES["loaded"] += 1
        except UserError:
            OUTCOMES["refused"] += 1

    @settings(max_examples=80, **FAST)
    @given(edits=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.sampled_from(list(":-[]{}!&*|>#'\"\n \t%@`")
                                                                                    + ["\xff", "\x00", "!!python/object:os.system"])),
                          min_size=1, max_size=5))
    def mutated(edits):
        RUNS[f"yaml_{kind}_mutated"] += 1
        s = text
        for where, ch in edits:
            i = int(where * len(s))
            s = s[:i] + ch + s[i + 1:]
        check(s.encode("utf-8", "surrogatepass"))

    @settings(max_examples=60, **FAST)
    @given(doc=yaml_values | st.dictionaries(st.sampled_from(list(yaml.safe_load(text))), yaml_values, max_size=4))
    def structured(doc):
        RUNS[f"yaml_{kind}_structured"] += 1
        check(yaml.safe_dump(doc).encode())

    @settings(max_examples=40, **FAST)
    @given(st.binary(max_size=200))
    def raw(data):
        RUNS[f"yaml_{kind}_bytes"] += 1
        check(data)

    outcomes = drawn(lambda: (mutated(), structured(), raw()))
    assert outcomes["refused"] > 0 and outcomes["loaded"] > 0, outcomes
