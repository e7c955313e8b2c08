"""--device: auto / cpu / cuda / cuda:N resolved against the installed torch (wamcore.device), and every command
that takes a device failing in one line that names the fix when it asks for a GPU it cannot have.

The CLI checks run each command in a subprocess with CUDA_VISIBLE_DEVICES empty, so `--device cuda` cannot be
met on any machine: a CPU-only torch says it has no CUDA and names WAM_TORCH_SPEC, a CUDA torch says it sees
no GPU.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from _trainer_cache import FAST
from cache.shard_writer import CacheWriter
from latentwam.cli import main as wam_train
from pipeline.build_config import BuildConfig
from pipeline.cli import main as wam_cache
from wamcore.device import DeviceError, DeviceUnavailableError, parse_device_spec, resolve_device

REPO = Path(__file__).resolve().parents[1]
CUDA_BUILT = torch.backends.cuda.is_built()


def _assert_names_the_fix(line: str, option: str) -> None:
    if CUDA_BUILT:  # torch has CUDA but (with CUDA_VISIBLE_DEVICES empty) no GPU
        assert "sees no GPU" in line and f"{option}=cpu" in line, line
    else:
        assert f"the installed torch {torch.__version__} has no CUDA" in line, line
        assert "WAM_TORCH_SPEC=torch bash scripts/setup_env.sh" in line and f"{option}=cpu" in line, line


# ---- resolve_device ---------------------------------------------------------------------------------------


def test_cpu_and_auto():
    assert resolve_device("cpu") == torch.device("cpu")
    # auto is cuda exactly when torch can use a GPU here; on a CPU-only machine it is cpu.
    assert resolve_device("auto") == (torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu"))


@pytest.mark.parametrize("spec", ["gpu", "CUDA", "cuda:", "cuda:-1", "cuda:1x", "cuda0", "", "mps"])
def test_a_spec_that_is_not_a_device_names_the_choices(spec):
    with pytest.raises(DeviceError) as err:
        resolve_device(spec)
    assert isinstance(err.value, ValueError) and not isinstance(err.value, DeviceUnavailableError)
    assert str(err.value) == f"--device={spec!r} is not a device; choose one of auto, cpu, cuda, cuda:N"
    with pytest.raises(DeviceError):
        parse_device_spec(spec)
    with pytest.raises(ValueError, match="choose one of auto, cpu, cuda, cuda:N"):
        BuildConfig(out="x.zarr", split="demo_train", device=spec)  # refused when the build is configured


def test_cuda_index_past_the_visible_gpus_is_one_line_naming_the_fix():
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    spec = f"cuda:{count}"  # one past the last visible GPU, on any machine
    with pytest.raises(DeviceUnavailableError) as err:
        resolve_device(spec, option="train.device")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"train.device={spec}: ") and "train.device=cpu" in msg
    if not CUDA_BUILT:
        assert f"torch {torch.__version__} has no CUDA" in msg and "WAM_TORCH_SPEC" in msg
    elif count == 0:
        assert "sees no GPU" in msg
    else:
        assert f"only {count} GPU" in msg and f"cuda:0 to cuda:{count - 1}" in msg
    assert err.value.spec == spec and err.value.actual


def test_cuda_resolves_to_the_gpu_or_names_the_fix():
    if torch.cuda.is_available():
        assert resolve_device("cuda") == torch.device("cuda")
        assert resolve_device("cuda:0") == torch.device("cuda", 0)
        return
    with pytest.raises(DeviceUnavailableError) as err:
        resolve_device("cuda")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("--device=cuda: ")
    if CUDA_BUILT:
        assert "sees no GPU" in msg
    else:
        assert "WAM_TORCH_SPEC=torch bash scripts/setup_env.sh" in msg and torch.__version__ in msg


# ---- the commands --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(trainer_cache, trained_run):
    """(cache, checkpoint run directory): the session's trainer cache and its 2-step run."""
    return trainer_cache[0], trained_run


def _no_gpu(prog: str, module: str, *args, env=None) -> subprocess.CompletedProcess:
    env = {**os.environ, **(env or {}), "CUDA_VISIBLE_DEVICES": "", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", f"from {module} import main; main(prog_name='{prog}')",
                           *map(str, args)], env=env, capture_output=True, text=True, timeout=300)


def _assert_one_error_line(res: subprocess.CompletedProcess, prog: str, option: str) -> None:
    assert res.returncode == 2, res.stderr[-3000:]
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: {option}=cuda: "), res.stderr[-3000:]
    _assert_names_the_fix(lines[0], option)


@pytest.mark.slow
def test_wam_cache_build_device_cuda_is_one_line(demo_env, tmp_path):
    out = tmp_path / "c.zarr"
    res = _no_gpu("wam-cache", "pipeline.cli", "build", "--split", demo_env.train_split, "--out", out,
                  "--teacher", "tiny", "--teacher-option", "feature_dim=64", "--workers", "0", "--device", "cuda")
    _assert_one_error_line(res, "wam-cache", "--device")
    assert not out.exists()  # refused before anything was read or written


@pytest.mark.slow
def test_wam_train_commands_device_cuda_is_one_line(trained, tmp_path):
    cache, ckpt = trained
    commands = {
        "eval": ["eval", "--checkpoint", ckpt, "--cache", cache],
        "predict": ["predict", "--checkpoint", ckpt, "--cache", cache, "--out", tmp_path / "submission.pkl"],
        "visualize": ["visualize", "--checkpoint", ckpt, "--cache", cache, "--out", tmp_path / "attention.png"],
    }
    for args in commands.values():
        res = _no_gpu("wam-train", "latentwam.cli", *args, "--device", "cuda")
        _assert_one_error_line(res, "wam-train", "--device")
    assert not any(tmp_path.iterdir())  # no pickle, no picture
    run_out = tmp_path / "run"
    res = _no_gpu("wam-train", "latentwam.cli", "run", "--config", REPO / "configs/demo.yaml", "--cache", cache,
                  "--out", run_out, "--quiet", *[a for s in FAST for a in ("--set", s)], "--device", "cuda")
    _assert_one_error_line(res, "wam-train", "train.device")  # --device sets train.device
    assert not (run_out / "checkpoints").exists()


def test_wam_train_device_that_is_not_a_device_names_the_choices(trained):
    cache, ckpt = trained
    res = CliRunner().invoke(wam_train, ["eval", "--checkpoint", str(ckpt), "--cache", str(cache), "--device", "gpu"])
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].endswith(" error: --device='gpu' is not a device; choose one of auto, cpu, cuda, cuda:N")


def test_build_records_the_resolved_device_and_auto_resumes_a_cpu_build(demo_env, tmp_path):
    out = tmp_path / "c.zarr"
    base = ["build", "--split", demo_env.test_split, "--out", str(out), "--teacher", "tiny", "--teacher-option",
            "feature_dim=16", "--workers", "0", "--frames-per-shard", "8"]
    first = CliRunner().invoke(wam_cache, [*base, "--device", "cpu", "--shard-index", "0", "--num-shards", "2"])
    assert first.exit_code == 0, first.output
    # The rest of the shards with the default device (auto): the same plan, no mismatch.
    rest = CliRunner().invoke(wam_cache, [*base, "--shard-index", "1", "--num-shards", "2"])
    assert rest.exit_code == 0, rest.output
    assert (out / "manifest.json").exists()  # every shard done: finalized
    devices = {m["writer"]["device"] for m in CacheWriter(str(out)).markers().values()}
    assert devices == {"cpu", str(resolve_device("auto"))}  # the resolved device, never "auto"
