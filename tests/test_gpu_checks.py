"""scripts/gpu_checks.sh, checked here on the CPU before a session spends its device minutes on it.

* The GPU machine cannot download anything: every module its steps import must come from its image
  (scripts/gpu_image_packages.txt) or from the wheels the script carries (its WHEELS line). A subprocess with
  the import hook of tests/gpu_image_site/sitecustomize.py (which refuses every other distribution installed
  here) imports what the steps import, and the benchmark smoke runs below run under the same hook, their
  trainer subprocess and worker processes included.
* bench_train (the real trainer on a real cache) and bench_plan run their GPU code on the CPU with the demo
  config; gpu_report turns their JSON into the script's table; every step's options exist in its benchmark.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "gpu_checks.sh"
SITE = REPO / "tests" / "gpu_image_site"
_spec = importlib.util.spec_from_file_location("gpu_image_site", SITE / "sitecustomize.py")
assert _spec is not None and _spec.loader is not None
gpu_image = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gpu_image)  # the hook's helpers; without WAM_GPU_IMAGE_IMPORTS=1 it installs nothing

# Besides the benchmarks the script runs (read from its step lines) and gpu_report, what the steps import: the
# trainer and its CLI, the cache build and its CLI, and the NAVSIM agent.
LIBRARY_MODULES = ("latentwam.train", "latentwam.cli", "pipeline.build", "pipeline.cli", "navsim_agent.agent")
SMOKE_TIMEOUT_S = 300


def image_env(tmp_path: Path, drop: str = "") -> dict[str, str]:
    """The environment of a process whose imports are limited to the GPU image and the carried wheels."""
    return dict(os.environ, PYTHONPATH=str(SITE), WAM_GPU_IMAGE_IMPORTS="1", WAM_GPU_IMAGE_DROP=drop,
                WAM_GPU_IMAGE_LOG=str(tmp_path / "refused.log"), OMP_NUM_THREADS="1")


def import_in_image(tmp_path: Path, modules: tuple[str, ...], drop: str = "") -> subprocess.CompletedProcess:
    code = ("import importlib, sys, sitecustomize\n"
            "assert sitecustomize.FINDER is sys.meta_path[0], 'the hook is not installed'\n"
            f"sys.path.insert(0, {str(REPO / 'benchmarks')!r})\n"
            f"for name in {list(modules)!r}:\n"
            "    importlib.import_module(name)\n"
            "try:\n"
            "    import ray\n"
            "except ModuleNotFoundError as exc:\n"
            "    print('REFUSED', exc)\n")
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, env=image_env(tmp_path, drop), capture_output=True,
                          text=True, timeout=120)


def step_commands() -> dict[str, list[str]]:
    """name -> the command of each ``step NAME LIMIT CMD...`` line of the script (continuations joined)."""
    text = SCRIPT.read_text().replace("\\\n", " ")
    return {m.group(1): m.group(3).split() for m in re.finditer(r"^step (\w+) (\d+) (.+)$", text, flags=re.M)}


def test_the_wheels_and_the_image_cover_the_declared_dependencies_and_theirs():
    """Each runtime dependency in pyproject.toml is on the image or carried, each carried wheel is pinned at the
    version installed here, and what a carried wheel requires (no extras) is on the image or carried too."""
    image, wheels = gpu_image.image_packages(), gpu_image.carried_wheels()
    assert {"torch", "numpy", "pyyaml", "click"} <= image and len(image) > 150
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    missing = [d for d in deps if gpu_image.normalize(Requirement(d).name) not in image | set(wheels)]
    assert not missing, f"add to WHEELS in {SCRIPT.name}: {missing}"
    env = {"python_version": "3.12", "python_full_version": "3.12.0", "sys_platform": "linux",
           "platform_system": "Linux", "platform_machine": "x86_64", "implementation_name": "cpython",
           "platform_python_implementation": "CPython", "os_name": "posix", "extra": ""}
    for name, pin in wheels.items():
        assert metadata.version(name) == pin, f"{name}: WHEELS pins {pin}, .venv has {metadata.version(name)}"
        for req in map(Requirement, metadata.requires(name) or []):
            if req.marker is None or req.marker.evaluate(env):
                assert gpu_image.normalize(req.name) in image | set(wheels), f"{name} requires {req.name}"


@pytest.mark.slow
def test_every_module_a_gpu_step_imports_is_on_the_image_or_carried(tmp_path):
    benchmarks = [Path(cmd[1]).stem for cmd in step_commands().values()]
    assert {"bench_train", "bench_plan", "bench_build"} <= set(benchmarks)
    r = import_in_image(tmp_path, (*benchmarks, "gpu_report", *LIBRARY_MODULES))
    assert r.returncode == 0, r.stderr[-3000:]
    # In the same process the hook refuses what the image lacks (ray is installed here, not there).
    assert "REFUSED No module named 'ray' on the GPU image (distribution ray" in r.stdout


@pytest.mark.slow
def test_the_import_check_fails_when_a_needed_wheel_is_not_carried(tmp_path):
    """Sabotage: without simplejpeg among the allowed distributions the cache build cannot be imported."""
    r = import_in_image(tmp_path, ("pipeline.build",), drop="simplejpeg")
    assert r.returncode != 0
    assert "ModuleNotFoundError: No module named 'simplejpeg' on the GPU image" in r.stderr
    assert (tmp_path / "refused.log").read_text().startswith("simplejpeg\tdistribution simplejpeg")


HELP_CODE = """
import contextlib, io, json, os, runpy, sys
out = {}
for path in sys.argv[1:]:
    sys.path.insert(0, os.path.dirname(os.path.abspath(path)))  # as for `python path`
    buf = io.StringIO()
    sys.argv = [path, "--help"]
    with contextlib.redirect_stdout(buf):
        try:
            runpy.run_path(path, run_name="__main__")
            code = "returned without exiting"
        except SystemExit as exc:
            code = exc.code
    out[path] = [code, buf.getvalue()]
print("HELP " + json.dumps(out))
"""


@pytest.mark.slow
def test_every_step_runs_a_benchmark_with_options_it_has(tmp_path):
    """Each step's benchmark, run as a script under the GPU-image hook, answers --help (exit 0) and lists every
    option the script passes it; the steps' limits and the 30 s of setup fit the 540 s the script is sized
    for, the trainer's step the largest share. (All in one interpreter, so torch is imported once.)"""
    steps = step_commands()
    assert list(steps) == ["train", "plan", "teacher", "features", "build"]
    limits = [int(m) for m in re.findall(r"^step \w+ (\d+) ", SCRIPT.read_text(), flags=re.M)]
    assert 30 + sum(limits) <= 540 and limits[0] == max(limits)
    assert all(cmd[0] == "python3" and cmd[1].startswith("benchmarks/") for cmd in steps.values()), steps
    paths = [cmd[1] for cmd in steps.values()] + ["benchmarks/gpu_report.py"]
    r = subprocess.run([sys.executable, "-c", HELP_CODE, *paths], cwd=REPO, env=image_env(tmp_path),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "HELP " in r.stdout, r.stderr[-3000:]
    helps = json.loads(r.stdout.split("HELP ", 1)[1])
    for cmd in list(steps.values()) + [["python3", "benchmarks/gpu_report.py"]]:
        code, text = helps[cmd[1]]
        assert code == 0, f"{cmd[1]} --help: {code}"
        used = {a.split("=")[0] for a in cmd[2:] if a.startswith("--")}
        assert used <= set(re.findall(r"--[a-z][a-z0-9-]*", text)), f"{cmd[1]}: {used} vs its --help"


@pytest.fixture(scope="module")
def smoke(tmp_path_factory) -> Path:
    """bench_train and bench_plan in their CPU smoke modes, under the GPU-image import hook; their JSON in
    the folder returned (named as the script names them: train.json, plan.json)."""
    out = tmp_path_factory.mktemp("gpu_smoke")
    env = image_env(out)
    commands = {  # side by side (their numbers mean nothing here, only that the code runs), output to files
        "train": ["benchmarks/bench_train.py", "--device", "cpu", "--config", "configs/demo.yaml", "--steps", "3",
                  "--logs", "2", "--frames-per-log", "16", "--feature-dim", "64", "--runs", "fp16_eager,int8_compiled",
                  "--json", str(out / "train.json")],
        "plan": ["benchmarks/bench_plan.py", "--device", "cpu", "--config", "configs/demo.yaml", "--repeats", "5",
                 "--warmup", "2", "--json", str(out / "plan.json")]}
    procs = {}
    for name, cmd in commands.items():
        with open(out / f"{name}.log", "w") as log:
            procs[name] = subprocess.Popen([sys.executable, *cmd], cwd=REPO, env=env, stdout=log,
                                           stderr=subprocess.STDOUT)
    lines = []
    for name, p in procs.items():
        rc = p.wait(timeout=SMOKE_TIMEOUT_S)
        lines.append(f"{name} rc {rc}\n{(out / f'{name}.log').read_text()[-3000:]}")
    (out / "logs.txt").write_text("\n".join(lines))
    return out


def _smoke_log(out: Path) -> str:
    refused = out / "refused.log"
    return (out / "logs.txt").read_text()[-4000:] + (f"\nrefused imports:\n{refused.read_text()}"
                                                     if refused.exists() else "")


@pytest.mark.slow
def test_bench_train_runs_the_real_trainer_eager_and_compiled_on_cpu(smoke):
    assert "train rc 0" in (smoke / "logs.txt").read_text(), _smoke_log(smoke)
    res = json.loads((smoke / "train.json").read_text())
    assert "trainer_compile_option" not in res and res["settings"]["compile_backend"] == "aot_eager"
    assert set(res["caches"]) == {"float16", "int8"}
    for cache in res["caches"].values():
        assert cache["samples"] == 6 and cache["frames"] > 0 and cache["build_s"] > 0
    assert list(res["runs"]) == ["fp16_eager", "int8_compiled"]
    eager, compiled = res["runs"]["fp16_eager"], res["runs"]["int8_compiled"]
    assert eager["mode"] == "eager" and "train.compile=off" in eager["overrides"]
    assert compiled["mode"] == "compiled" and "compiled_attempt" not in compiled
    assert {"train.compile=on", "train.compile_backend=aot_eager"} <= set(compiled["overrides"])
    for run in (eager, compiled):
        assert run["steps"] == 3 and run["first_interval_steps"] == 1 and run["steady_steps"] == 2
        assert run["samples_per_s"] > 0 and run["wall_samples_per_s"] > 0 and run["steady_step_time_s"] > 0
        assert 0.0 <= run["data_wait_frac"] <= 1.0
        assert run["first_interval_s"] > 0 and isinstance(run["compile_warmup_s"], float)
        assert run["mfu"] is None and run["peak_mem_gib"] is None  # CUDA-only keys
        assert run["loss_first"] > 0 and run["loss_last"] > 0


@pytest.mark.slow
def test_bench_plan_times_eager_and_compiled_planning_on_cpu(smoke):
    assert "plan rc 0" in (smoke / "logs.txt").read_text(), _smoke_log(smoke)
    res = json.loads((smoke / "plan.json").read_text())
    assert res["dtype"] == "fp32" and res["backend"] == "aot_eager" and list(res["variants"]) == ["eager", "compile"]
    for v in res["variants"].values():
        assert v["calls"] == 5 and 0 < v["min_ms"] <= v["median_ms"] <= v["p90_ms"] and v["first_call_s"] > 0
    assert res["variants"]["compile"]["max_abs_diff_vs_eager_m"] < 1e-3  # the same plan, compiled
    # Per-module latency: the encoder and the trajectory decoder alone, with the inputs plan_current gives them.
    modules = res["modules"]
    assert list(modules) == ["encoder", "trajectory_decoder"]
    for m in modules.values():
        assert m["calls"] == 5 and 0 < m["min_ms"] <= m["median_ms"] <= m["p90_ms"]
    # Planning runs the encoder, so it cannot be faster than the encoder alone by much.
    assert res["variants"]["eager"]["median_ms"] > 0.5 * modules["encoder"]["median_ms"]


@pytest.mark.slow
def test_gpu_report_prints_one_table_of_the_smoke_results(smoke, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    for name in ("train", "plan"):
        (out / f"{name}.json").write_text((smoke / f"{name}.json").read_text())
    # As the script records its steps: the teacher timed out, the build failed before writing its JSON.
    (out / "steps.tsv").write_text("train\t0\t75\t280\nplan\t0\t20\t100\nteacher\t124\t55\t55\nbuild\t1\t3\t45\n")
    r = subprocess.run([sys.executable, "benchmarks/gpu_report.py", str(out)], cwd=REPO, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    table = r.stdout.strip().splitlines()
    assert table[:2] == ["| step | what | numbers |", "|---|---|---|"] and all(x.startswith("| ") for x in table[2:])
    text = r.stdout
    assert "| train | step | ok in 75 s (limit 280 s) |" in text and "| teacher | step | TIMED OUT" in text
    assert re.search(r"\| train \| fp16_eager \| eager: [0-9.]+ samples/s, data wait [0-9.]+%, MFU -", text)
    assert re.search(r"\| plan \| compile \(batch 1, fp32\) \| median [0-9.]+ ms, p90 [0-9.]+ ms", text)
    assert re.search(r"\| plan \| encoder alone \(batch 1, fp32, eager\) \| median [0-9.]+ ms, p90", text)
    assert "| build | results | none: the step wrote no build.json |" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"]["teacher"] == {"rc": 124, "seconds": 55, "limit_s": 55}
    values = {(row["step"], row["what"]): row["values"] for row in summary["rows"]}
    assert values[("train", "int8_compiled")]["samples_per_s"] > 0
