"""The tables of benchmarks/README.md, generated from benchmarks/results/*.json.

    .venv/bin/python benchmarks/table.py          # rewrite the tables in benchmarks/README.md

Each row reads one results file (what the benchmark command wrote) and says what was
measured, against which anchor, by which command. The README's prose sits outside the
marked blocks; `tests/test_cli_reference.py` fails when a block is stale.
"""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
README = HERE / "README.md"


def _load(name: str) -> dict:
    return json.loads((RESULTS / name).read_text())


def _ingest(d: dict) -> str:
    w1, w2 = d["ingest"]["workers1"], d["ingest"]["workers2"]
    return (f"{w1['x_plain']:.1f}x the loop with 1 worker, {w2['x_plain']:.1f}x with 2; "
            f"{w1['x_pure_encode']:.1f}x the pure encode's time with 1 worker ({d['demos']} demos, "
            f"{d['frames']:,} frames, {d['cameras']} x {d['image_size']} px)")


def _merge(d: dict) -> str:
    return "; ".join(f"{c['segments']} segments: {c['wp_data_merge_cpu_s']:.2f} vs {c['lerobot_aggregate_cpu_s']:.2f} "
                     f"CPU s ({c['cpu_speedup']:.1f}x less)" for c in d["cases"])


def _ingest_mcap(d: dict) -> str:
    r = d["runs"]["10min"]
    w1, w2 = r["ingest"]["workers1"], r["ingest"]["workers2"]
    return (f"10 min recording: {w1['x_realtime']:.1f}x real time with 1 worker, {w2['x_realtime']:.1f}x with 2; "
            f"{w1['x_pure_encode']:.1f}x the pure encode's time, {w1['cpu_x_pure_encode']:.1f}x its CPU (1 worker); "
            f"the encode alone is {r['pure_encode_x_realtime']:.1f}x real time")


def _memory(d: dict) -> str:
    parts = []
    for name, r in d["runs"].items():
        v, i = r["validate"], r["ingest"]
        parts.append(f"{name} ({r['file_gb']:.1f} GB): validate peak {v['pss_peak_mb']:.0f} MB PSS, "
                     f"ingest largest RSS {i['largest_process_rss_peak_mb']:.0f} MB")
    return "; ".join(parts) + f" (limit {d['limit_mb']} MB)"


def _validate(d: dict) -> str:
    v = d["validate"]
    return (f"{v['frames_per_s']:.0f} vs {d['anchor_lerobotdataset_sequential']['frames_per_s']:.0f} frames/s "
            f"({d['speedup_vs_anchor']:.0f}x), peak RSS {max(v['rss_peak_mb_by_share_of_run'].values()):.0f} MB")


def _precompute(d: dict) -> str:
    return (f"{d['client_speedup_vs_per_frame']:.1f}x; pipeline overhead against a bare batched forward "
            f"{d['pipeline_overhead_vs_bare_forward']:.1%}; cache via the server equals the local one: "
            f"{d['server_cache_equals_local_cache']}")


def _prior_read(d: dict) -> str:
    return (f"{d['prior_cache_reads_per_s']:,.0f} vs {d['npz_lru4_reads_per_s']} reads/s "
            f"({d['prior_cache_reads_per_s'] / d['npz_lru4_reads_per_s']:,.0f}x)")


def _loader(d: dict) -> str:
    a = d["anchors"]
    return (f"{d['shards_samples_per_s']:,.0f} samples/s vs {a['lerobot_pyav']['samples_per_s']} (PyAV), "
            f"{a['lerobot_torchcodec']['samples_per_s']} (torchcodec), {a['lerobot_torchcodec_uint8']['samples_per_s']} "
            f"(torchcodec uint8), {a['streaming_lerobot']['samples_per_s']} (streaming)")


def _eval(d: dict) -> str:
    return ", ".join(f"{r['steps_per_s_wall']} steps/s ({r['workers']} worker{'s' * (r['workers'] > 1)}, "
                     f"{r['cameras']} cameras)" for r in d["rows"])


def _eval_libero(d: dict) -> str:
    rows = {(r["policy"], r["wam"], r["workers"], r["render"]): r for r in d["rows"]}
    policy, replay = rows[("both", True, 1, "before each query")], rows[("both", False, 1, "none (its actions replayed)")]
    reuse = d["libero_plus_scene_reuse"]
    return (f"{policy['steps_per_s_in_episode'] / replay['steps_per_s_in_episode']:.0%} of the replay's rate (1 worker); "
            f"LIBERO-Plus scene reuse {reuse['reuse_s']['mean']:.2f} s per task against "
            f"{reuse['fresh_build_and_reset_s']:.1f} s for a fresh build")


def _server_load(d: dict) -> str:
    lat = d["latency_ms"]
    return (f"{d['errors']} errors in {d['requests']:,} requests, p50 {lat['p50']:.0f} ms, p95 {lat['p95']:.0f} ms, "
            f"p99 {lat['p99']:.0f} ms, {d['throughput_rps']} requests/s")


def _gpu(d: dict) -> str:
    def best(case: dict) -> str:
        fit = [r for r in case["rows"] if not r.get("oom")]
        if not fit:
            return f"{case['case']}: out of memory at batch 1"
        r = fit[-1]
        stop = " (oom above)" if len(fit) < len(case["rows"]) else ""
        return (f"{case['case']}: {r['samples_per_s']:,.0f} samples/s at batch {r['global_batch']}{stop}, "
                f"peak {r['peak_memory_gb']:.1f} GB, data wait {r['data_wait_share']:.1%}")
    if "single_gpu" not in d:
        (case,) = d["cpu_smallest_case"]
        r = case["rows"][0]
        return (f"{d['gpu_figures'].split(' (')[0]} (no GPU was lent); the CPU smoke case ({case['case']}, batch "
                f"{r['batch']}, {d['image_size']} px): {r['samples_per_s']} samples/s, data wait {r['data_wait_share']:.1%}")
    parts = [f"{d['device']}, 1 GPU: " + "; ".join(best(c) for c in d["single_gpu"])]
    if d["torchrun"].get("cases"):
        parts.append(f"torchrun x {d['torchrun']['nproc']}: " + "; ".join(best(c) for c in d["torchrun"]["cases"]))
    return ". ".join(parts)


# (results file, what, anchor, command, result)
ROWS = [
    ("ingest.json", "HDF5 (LIBERO layout) -> LeRobot v3.0",
     "a plain `LeRobotDataset.add_frame` loop; a pure PyAV encode of the same frames", "`benchmarks/ingest.py`", _ingest),
    ("merge.json", "merging ingest's segments into one dataset", "lerobot's `aggregate_datasets` on the same segments",
     "`benchmarks/merge.py`", _merge),
    ("ingest_mcap.json", "MCAP (2 x 480x640 JPEG 30 Hz, joints 200 Hz) -> LeRobot v3.0, 224 px",
     "a pure PyAV encode of the same frames, same settings", "`benchmarks/ingest_mcap.py --skip-plain`", _ingest_mcap),
    ("memory.json", "memory, 10 and 30 min MCAPs (2 x 480x640 JPEG 30 Hz)", "the 1.5 GB limit", "`benchmarks/memory.py`",
     _memory),
    ("validate.json", "validate, 100k frames, 2 x 64 px AV1 cameras", "one read through `LeRobotDataset`",
     "`benchmarks/validate.py`", _validate),
    ("precompute.json", "precompute through `serve wam`", "one blocking request per frame", "`benchmarks/precompute.py`",
     _precompute),
    ("prior_read.json", "random-access prior reads", "World Pilot .npz + an LRU of 4 episodes",
     "`benchmarks/prior_read.py`", _prior_read),
    ("loader.json", "training loader, 128 px, K=8", "`LeRobotDataset` + `delta_timestamps`", "`benchmarks/loader.py`",
     _loader),
    ("eval.json", "evaluator, Lift, 2 x 64 px cameras", "1 worker", "`benchmarks/eval.py`", _eval),
    ("eval_libero.json", "evaluator, LIBERO libero_object, policy and WAM in the loop, 2 x 64 px",
     "the same scenes with the policy's actions replayed", "`benchmarks/eval_libero.py`", _eval_libero),
    ("server_load.json", "`serve wam` under 8 clients x 200 requests", "-", "`tests/reliability/test_servers.py`",
     _server_load),
    ("gpu.json", "a training step on a GPU, bf16: ConvBackbone and each VLM family, batch doubling up to memory",
     "-", "`benchmarks/gpu.py [--nproc N]`", _gpu),
]


def results_table() -> str:
    out = ["| what | anchor | result | command | results |", "|---|---|---|---|---|"]
    for name, what, anchor, command, result in ROWS:
        out.append(f"| {what} | {anchor} | {result(_load(name))} | {command} | [{name}](results/{name}) |")
    return "\n".join(out)


def encoders_table() -> str:
    out = ["| setting | encode s | x real time | MB | mean abs error | PSNR dB |", "|---|---|---|---|---|---|"]
    for r in _load("encoders.json")["rows"]:
        out.append(f"| {r['setting']} | {r['encode_s']} | {r['x_realtime']} | {r['mb']} | {r['mean_abs_error']} | "
                   f"{r['psnr_db']} |")
    return "\n".join(out)


def libero_demo_stages_table() -> str:
    d = _load("libero_demo_full.json")
    out = ["| stage | seconds |", "|---|---|"]
    out += [f"| {stage} | {seconds:,.0f} |" for stage, seconds in d["stage_seconds"].items() if seconds is not None]
    return "\n".join(out + [f"| **total** | **{d['total_seconds']:,.0f}** |"])


TABLES = {"results": results_table, "encoders": encoders_table, "libero_demo_stages": libero_demo_stages_table}


def render(text: str) -> str:
    """`text` with every `<!-- table NAME -->` ... `<!-- end table -->` block regenerated."""
    def block(m: re.Match) -> str:
        return f"{m.group(1)}\n{TABLES[m.group(2)]()}\n{m.group(3)}"
    return re.sub(r"(<!-- table (\w+): generated by benchmarks/table.py; do not edit -->)\n(?:[^\n]*\n)*?(<!-- end table -->)",
                  block, text, flags=re.S)


if __name__ == "__main__":
    path = Path(sys.argv[1]) if len(sys.argv) > 1 else README
    path.write_text(render(path.read_text()))
    print(f"wrote {path}")
