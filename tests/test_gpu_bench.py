"""benchmarks/gpu.py as a user without a GPU runs it: the one command runs its smallest case
on the CPU through the training loop's real step and loader, and its results say that the GPU
figures are not measured (never a number that looks like one)."""
from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _gpu_bench():
    spec = importlib.util.spec_from_file_location("benchmarks_gpu", ROOT / "benchmarks" / "gpu.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA machine runs every case (minutes), not the CPU one")
def test_without_cuda_the_smallest_case_runs_on_the_cpu_and_the_gpu_figures_are_not_measured(tmp_path, capsys):
    out = tmp_path / "gpu.json"
    assert _gpu_bench().main(["--out", str(out), "--keep", str(tmp_path / "work")]) == 0
    assert "GPU figures are not measured" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["gpu_figures"].startswith("GPU figures are not measured") and doc["gpus"] == 0
    assert doc["torch"] == torch.__version__ and "single_gpu" not in doc
    assert doc["torchrun"]["not_measured"].startswith("GPU figures are not measured")
    (case,) = doc["cpu_smallest_case"]
    (row,) = case["rows"]
    assert case["case"] == "conv" and row["batch"] == 1 and row["steps"] == 3
    assert row["peak_memory_gb"] is None                     # no CUDA allocator: no memory figure
    for key in ("samples_per_s", "step_s", "data_wait_share", "loss"):
        assert math.isfinite(row[key]), (key, row)
    assert row["samples_per_s"] > 0 and 0 <= row["data_wait_share"] < 1
    assert row["parameters"]["trainable"] == row["parameters"]["total"] > 1_000_000   # the recipe's policy
