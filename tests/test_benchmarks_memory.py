"""Smoke test of benchmarks/bench_memory.py (fake-tensor peak memory of a training micro-step) on the tiny
demo model: its command line (run in-process: a subprocess would import torch once more) with --json and --set,
and numbers consistent with the model and the batch."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from latentwam.config import load_experiment

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks" / "bench_memory.py"
OVERRIDES = ["model.encoder.depth=1"]  # one ViT block: the same code paths in fewer ops


def load_bench():
    spec = importlib.util.spec_from_file_location("bench_memory", BENCH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up while the class is made
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_memory_benchmark_reports_a_peak_above_the_parameters_and_saved_bytes_that_grow_with_the_batch(
        tmp_path, capsys):
    bench = load_bench()
    out = tmp_path / "mem.json"
    assert bench.main(["--config", "configs/demo.yaml", "--batch", "2", "--set", OVERRIDES[0], "--json", str(out)]) == 0
    two = json.loads(out.read_text())
    assert two["batch"] == 2 and two["overrides"] == OVERRIDES
    assert Path(two["code"]["path"]) == ROOT  # this checkout's latentwam was measured
    assert two["parameters_bytes"] > 0
    assert two["peak_total_bytes"] >= two["parameters_bytes"] + two["gradients_bytes"] + two["inputs_bytes"]
    assert two["peak_activations_bytes"] >= two["end_of_forward_activations_bytes"] > 0
    assert two["saved_for_backward_bytes"] == sum(two["saved_by_module"].values()) > 0
    assert two["top_saved"][0]["bytes"] == max(t["bytes"] for t in two["top_saved"])
    assert "| peak total |" in capsys.readouterr().out

    one = bench.measure(load_experiment(ROOT / "configs" / "demo.yaml", OVERRIDES), 1, "bf16")
    assert one["parameters_bytes"] == two["parameters_bytes"]
    # Activations are per sample; only the bf16 copies of the weights do not grow.
    assert two["saved_for_backward_bytes"] > 1.9 * one["saved_for_backward_bytes"]
    assert two["peak_total_bytes"] > one["peak_total_bytes"]
