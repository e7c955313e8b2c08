"""The benchmarks' code, checked here on CPU with small sizes (the GPU ones with the demo configuration, so that
a session with a GPU does not spend its minutes on a broken script), and what every benchmark script promises:
``--help``, a docstring with its command, ``--json PATH``, and only the project's public modules."""

from __future__ import annotations

import ast
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from test_gpu_checks import HELP_CODE

REPO = Path(__file__).resolve().parents[1]
BENCHMARKS = sorted(p for p in (REPO / "benchmarks").glob("*.py") if not p.name.startswith("_"))
PACKAGES = ("cache", "wamcore", "pipeline", "latentwam", "navsim_agent", "demoworld", "navsim_io")


@pytest.mark.slow
def test_every_benchmark_script_has_help_a_docstring_with_its_command_and_json_output():
    """All in one interpreter (torch is imported once): each script answers --help with exit 0 and lists
    ``--json``; its docstring says what it measures and shows the command that runs it."""
    assert {"bench_loader.py", "bench_slots.py", "bench_checksum.py", "bench_int8.py"} <= {p.name for p in BENCHMARKS}
    for path in BENCHMARKS:
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        assert f"benchmarks/{path.name}" in doc, f"{path.name}: its docstring shows no command"
        assert len(doc.splitlines()) <= 40, f"{path.name}: a docstring of {len(doc.splitlines())} lines"
    r = subprocess.run([sys.executable, "-c", HELP_CODE, *(str(p.relative_to(REPO)) for p in BENCHMARKS)], cwd=REPO,
                       capture_output=True, text=True, timeout=300, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 0 and "HELP " in r.stdout, r.stderr[-3000:]
    helps = json.loads(r.stdout.split("HELP ", 1)[1])
    for path, (code, text) in helps.items():
        assert code == 0, f"{path} --help: {code}"
        assert "--json" in re.findall(r"--[a-z][a-z0-9-]*", text), f"{path}: no --json in its --help"


def private_imports(path: Path) -> list[str]:
    """The underscore modules (or names) of project packages that ``path`` imports."""
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names += [node.module] + [f"{node.module}.{a.name}" for a in node.names]
    return [n for n in names if n.split(".")[0] in PACKAGES and any(p.startswith("_") for p in n.split(".")[1:])]


def test_benchmarks_use_only_the_public_modules_and_methods_of_the_project(tmp_path):
    """No benchmark imports an underscore module of a project package (``cache._store``) or reaches into a
    reader's private state: what a benchmark needs is public API (benchmarks/_common.py is the benchmarks' own)."""
    scripts = BENCHMARKS + [REPO / "benchmarks" / "_common.py"]
    assert {p.name: private_imports(p) for p in scripts if private_imports(p)} == {}
    assert [p.name for p in scripts if "._open(" in p.read_text() or "._state" in p.read_text()] == []
    # The check finds one where there is one.
    probe = tmp_path / "probe.py"
    probe.write_text("import cache._io\nfrom cache._store import open_root\nfrom cache import _store\n"
                     "from cache.reader import CacheReader\nimport torch._dynamo\n")
    assert private_imports(probe) == ["cache._io", "cache._store", "cache._store.open_root", "cache._store"]


@pytest.mark.slow
def test_model_only_run_of_the_train_benchmark_times_the_models_step_on_cpu(tmp_path):
    """bench_train's ``model_only`` run (the model's training step alone on random batches, no cache): on CPU
    with the demo config it times its steps in a child process and builds no cache. (One warm-up step: its
    default 3 only make the timing steadier.)"""
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, "benchmarks/bench_train.py", "--device", "cpu", "--config", "configs/demo.yaml",
                        "--runs", "model_only", "--steps", "1", "--warmup", "1", "--json", str(out)], cwd=REPO,
                       capture_output=True, text=True, timeout=300, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    res = json.loads(out.read_text())
    assert res["caches"] == {} and list(res["runs"]) == ["model_only"]
    run = res["runs"]["model_only"]
    assert run["mode"] == "eager" and run["micro_batch"] == 1 and run["steps"] == 1 and run["warmup_steps"] == 1
    assert run["steady_step_time_s"] > 0 and run["samples_per_s"] == pytest.approx(1 / run["steady_step_time_s"])
    assert run["wall_s"] > run["steady_step_time_s"] and run["peak_mem_gib"] is None  # CUDA only
    assert "model_only: eager, model only:" in r.stdout


@pytest.mark.slow
def test_gpu_checks_script_refuses_a_machine_without_cuda(tmp_path):
    """Without a GPU (as in CI) the script stops before running anything and writes no results."""
    env = dict(os.environ, OUT=str(tmp_path / "out"), PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")
    r = subprocess.run(["bash", "scripts/gpu_checks.sh"], cwd=REPO, env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode != 0
    assert "no CUDA device" in r.stdout + r.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == []


@pytest.mark.slow
def test_slots_benchmark_times_every_slot_count_and_the_fallback(tmp_path):
    """A small run of benchmarks/bench_slots.py (its world's source images small: the cache holds the same
    224x448 crops whatever their size)."""
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, "benchmarks/bench_slots.py", "--logs", "2", "--frames-per-log", "20",
                        "--feature-dim", "64", "--image-size", "480x270", "--epochs", "1", "--json", str(out)],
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


@pytest.mark.slow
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
