"""The GPU checks run only where CUDA is (scripts/gpu_checks.sh on a lent machine): their code is checked here,
on CPU with the demo configuration, so that a session with a GPU does not spend its minutes on a broken script."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_gpu_section_of_the_loader_benchmark_runs_on_cpu(tmp_path):
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, "benchmarks/bench_loader.py", "--skip-loader", "--skip-train",
                        "--gpu-smoke-on-cpu", "--json", str(out)], cwd=REPO, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    res = json.loads(out.read_text())
    smoke = res["gpu_smoke_cpu"]
    for key in ("encoder_ms", "trajectory_decoder_ms", "plan_total_ms", "train_step_ms", "train_samples_per_s"):
        assert smoke[key] > 0, key
    # Batch 1 planning includes the encoder, so it cannot be faster than the encoder alone by much.
    assert smoke["plan_total_ms"] > 0.5 * smoke["encoder_ms"]
    assert res["gpu"].startswith("not run") or isinstance(res["gpu"], dict)


def test_gpu_checks_script_refuses_a_machine_without_cuda(tmp_path):
    """Without a GPU (as in CI) the script stops before running anything and writes no results."""
    env = dict(os.environ, OUT=str(tmp_path / "out"), PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")
    r = subprocess.run(["bash", "scripts/gpu_checks.sh"], cwd=REPO, env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode != 0
    assert "no CUDA device" in r.stdout + r.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == []


@pytest.mark.slow
def test_slots_table_of_the_loader_benchmark_times_every_slot_count_and_the_fallback(tmp_path):
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, "benchmarks/bench_loader.py", "--slots-table", "--logs", "2",
                        "--frames-per-log", "20", "--feature-dim", "64", "--epochs", "1", "--json", str(out)],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    table = json.loads(out.read_text())["slots_table"]
    rows = table["rows"]
    # 2 workers: 2 slots at prefetch 1 are the fewest that work, 3 hold prefetch 2, 4 is prefetch_factor + 2.
    assert [(x["slots_per_worker"], x["prefetch_factor"]) for x in rows.values()] == [(2, 1), (3, 2), (4, 2), (0, 2)]
    assert rows["3 slots, prefetch 2"]["shm_bytes"] == 3 * 2 * table["micro_batch_bytes"]
    for mode in ("cold", "warm"):
        assert all(table[mode][name]["samples_per_s"] > 0 and len(table[mode][name]["epochs"]) == 1 for name in rows)
    assert "| DataLoader's own transfer, prefetch 2 | (per batch) |" in r.stdout


def test_feature_benchmark_counts_stored_bytes_and_shows_what_channel_scales_keep(tmp_path):
    """A small run of benchmarks/bench_features.py: the byte counts are the stored arrays' (int8 codes, float32
    scales per token and per camera-channel) at the paper's sizes, and on features with 100x channels the
    per-token scale alone loses the ordinary channels while the channel scale keeps them."""
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, "benchmarks/bench_features.py", "--frames", "1", "--feature-dim", "64",
                        "--image-size", "480x270", "--json", str(out)], cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    res = json.loads(out.read_text())
    rows = res["bytes"]["rows"]
    m, s, d = 3, 512, 2048
    crops = m * 224 * 448 * 3
    assert rows["fp16"]["features"] == 2 * m * s * d and rows["fp16"]["frame"] == 2 * m * s * d + crops
    assert rows["token"]["features"] == m * s * d + 4 * m * s
    assert rows["token_channel"]["features"] == m * s * d + 4 * m * s + 4 * m * d
    assert rows["token_channel"]["sample"] == 4 * (rows["token_channel"]["features"] + crops)  # offsets -3, 0, 4, 8
    assert rows["token_channel"]["features_met"] and rows["token_channel"]["frame_met"]
    fid = res["fidelity"]
    assert list(fid) == ["tiny teacher", "N(0, 1)", "N(0, 1) + outliers"]
    for dist in fid.values():
        assert 0.01 < dist["l_align_original"] < 0.9  # the student is neither the teacher nor unrelated to it
        for scheme in ("token", "token_channel"):
            assert 0.9 < dist[scheme]["cos_worst"] <= dist[scheme]["cos_mean"] <= 1.0 + 1e-6
            assert 0 <= dist[scheme]["dl_align"] < 0.05
    outliers = fid["N(0, 1) + outliers"]
    assert outliers["token"]["ordinary_cos_worst"] < 0.9 < 0.999 < outliers["token_channel"]["ordinary_cos_worst"]
    assert "| N(0, 1) + outliers (1 frame, 1,536 tokens) | `token_channel` |" in r.stdout
