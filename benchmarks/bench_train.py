"""Benchmark of the real trainer: ``wam-train run`` (``python -m latentwam.cli run``) on a paper-size cache.

Builds a cache of the synthetic world with the real build path (``_common.build_demo_cache``: the built-in
random ``tiny`` teacher at the paper's feature size D = 2048, crops 3 x 224 x 448; the teacher runs where the
helper runs it, on the CPU), then trains the given config (paper.yaml: random-init encoder, no validation, one
checkpoint at the end) on it in a subprocess per run and reads the run's ``metrics.jsonl``:

* ``fp16_eager``: float16 cache, ``train.compile=off``;
* ``fp16_compiled``: float16 cache, ``train.compile=on`` with ``train.compile_backend`` (inductor on CUDA);
* ``int8_compiled``: int8 cache (codes + scales, dequantised on the device), compiled; eager if that fails;
* ``model_only`` (not run by default): the model's training step alone (bf16 autocast forward + losses,
  backward, AdamW, EMA; eager) on one random micro-batch (``--micro-batch``) of the config's shapes, no cache
  and no loader: ``--warmup`` (3) warm-up steps, then the mean of ``--steps`` steps, in a subprocess too.

Per run: samples/s over the steady steps (the first logged interval, which holds compilation and warm-up, is
left out), the data-wait fraction, MFU and peak memory where the trainer logs them (CUDA), and the
compile/warm-up time = the first interval's time - the steady per-step time x its steps. Times come from the
trainer's own ``step_time_s``; with ``--log-every 1`` (the default) every interval is one step, exact under
either reading of that field (last step or mean since the previous line). A failed run records its last stderr
lines and the others go on; the JSON is rewritten after each build and run. ``--budget-s`` caps the whole: no
build or run starts with less than 20 s of it left, and a run still going at its end is stopped (its process
group killed). The exit status is 1 when any requested run has no numbers.

Size on CUDA (the defaults): 12 logs x 45 frames = 384 samples (516 frames, 3.7 GB as float16), global batch
32 = 2 micro-batches of 16, 24 steps: each run reads the cache twice. The world's logs render in parallel
processes (one per log, up to the core count).

    python benchmarks/bench_train.py --budget-s 270 --json train.json        # GPU (scripts/gpu_checks.sh)
    python benchmarks/bench_train.py --device cpu --config configs/demo.yaml --steps 3 --logs 2 \\
        --frames-per-log 16 --feature-dim 64                                 # CPU smoke test of the same code
    python benchmarks/bench_train.py --runs model_only --json model.json    # the model's step alone
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _common import build_demo_cache, describe_machine, parse_image_size

RUNS = {"fp16_eager": ("float16", False), "fp16_compiled": ("float16", True), "int8_compiled": ("int8", True)}
MODEL_ONLY = "model_only"  # a run of its own (no cache, no trainer), not among the default runs
MIN_RUN_S = 20.0  # a build or run is not started with less of --budget-s left
TAIL_LINES = 15
SHM_MIN_GIB = 16  # paper-size micro-batches (16 x 28.8 MB) from 8 workers x 2-3 slots, at half of /dev/shm


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=REPO / "configs" / "paper.yaml", help="experiment YAML")
    ap.add_argument("--device", default="auto", choices=("auto", "cuda", "cpu"), help="the trainer's --device")
    ap.add_argument("--steps", type=int, default=24, help="optimiser steps per run (train.max_steps)")
    ap.add_argument("--logs", type=int, default=12, help="logs of the synthetic world (rendered in parallel)")
    ap.add_argument("--frames-per-log", type=int, default=45, help="12 x 45: 384 samples, 12 steps of 32 per epoch")
    ap.add_argument("--feature-dim", type=int, default=2048, help="the tiny teacher's D (the config's)")
    ap.add_argument("--image-size", default="480x270", help="source images WxH (the crops are 224x448 anyway)")
    ap.add_argument("--global-batch", type=int, help="train.global_batch_size (default 32 on CUDA, 2 on CPU)")
    ap.add_argument("--micro-batch", type=int, help="train.micro_batch_size (default 16 on CUDA, 1 on CPU)")
    ap.add_argument("--log-every", type=int, default=1, help="train.log_every")
    ap.add_argument("--warmup", type=int, default=3, help="model_only: untimed steps before the timed ones")
    ap.add_argument("--workers", type=int, help="data.num_workers (default: the config's)")
    ap.add_argument("--compile-backend", help="train.compile_backend (default inductor on CUDA, aot_eager on CPU)")
    ap.add_argument("--runs", default=",".join(RUNS), help=f"comma-separated, of {', '.join([*RUNS, MODEL_ONLY])}")
    ap.add_argument("--budget-s", type=float, help="wall seconds for the whole benchmark (builds and runs)")
    ap.add_argument("--work", type=Path, help="scratch folder, kept (default: a temporary one, removed)")
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--model-only-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    unknown = [r for r in args.runs.split(",") if r not in (*RUNS, MODEL_ONLY)]
    if unknown:
        ap.error(f"unknown runs {unknown}; choose from {[*RUNS, MODEL_ONLY]}")
    args.image_wh = parse_image_size(ap, args.image_size)
    return args


def resolve(args: argparse.Namespace) -> None:
    """Fill the device-dependent defaults in place."""
    import torch

    if args.device == "auto":
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    cuda = args.device == "cuda"
    args.global_batch = args.global_batch or (32 if cuda else 2)
    args.micro_batch = args.micro_batch or (16 if cuda else 1)
    args.compile_backend = args.compile_backend or ("inductor" if cuda else "aot_eager")
    shm = _shm_gib()
    args.workers_note = None
    if cuda and args.workers is None and shm is not None and shm < SHM_MIN_GIB:
        args.workers = 0  # the workers' batches would not fit: the loader reads in the trainer's process
        args.workers_note = (f"data.num_workers=0: /dev/shm holds {shm:.2f} GiB, under the {SHM_MIN_GIB} GiB "
                             "that paper-size batches from the config's workers need")


def overrides(args: argparse.Namespace, compiled: bool) -> list[str]:
    """The ``--set`` values of one run."""
    sets = [f"train.max_steps={args.steps}", f"train.global_batch_size={args.global_batch}",
            f"train.micro_batch_size={args.micro_batch}", f"train.log_every={args.log_every}",
            f"train.checkpoint_every={args.steps}", "train.keep_checkpoints=1", "data.val_fraction=0.0"]
    if args.workers is not None:
        sets.append(f"data.num_workers={args.workers}")
    sets.append(f"train.compile={'on' if compiled else 'off'}")
    if compiled:
        sets.append(f"train.compile_backend={args.compile_backend}")
    return sets


def trainer_command(args: argparse.Namespace, cache: Path, out: Path, sets: list[str]) -> list[str]:
    cmd = [sys.executable, "-m", "latentwam.cli", "run", "--config", str(args.config), "--cache", str(cache),
           "--out", str(out), "--quiet", "--device", args.device]
    for s in sets:
        cmd += ["--set", s]
    return cmd


def read_metrics(path: Path) -> list[dict[str, Any]]:
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a torn last line
    return records


def _weighted(intervals: list[tuple[int, dict]], key: str, by_time: bool) -> float | None:
    """Mean of ``key`` over the intervals, weighted by steps (or by time), None when no line has it."""
    pairs = [(k * (r["step_time_s"] if by_time else 1.0), r[key]) for k, r in intervals if r.get(key) is not None]
    total = sum(w for w, _ in pairs)
    return sum(w * v for w, v in pairs) / total if pairs and total > 0 else None


def summarize(records: list[dict[str, Any]], global_batch: int) -> dict[str, Any]:
    """Throughput and warm-up of one run from its metrics lines (see the module docstring)."""
    start = next((r for r in records if r.get("event") == "start"), {})
    lines = [r for r in records if "event" not in r and "step" in r and "step_time_s" in r]
    if not lines:
        raise ValueError("metrics.jsonl has no step lines")
    prev, intervals = int(start.get("step", 0)), []
    for r in lines:
        intervals.append((int(r["step"]) - prev, r))
        prev = int(r["step"])
    (n0, first), steady = intervals[0], intervals[1:]
    res: dict[str, Any] = {"steps": int(lines[-1]["step"]), "logged_lines": len(lines), "first_interval_steps": n0,
                           "first_interval_s": first["step_time_s"] * n0, "loss_first": first.get("loss"),
                           "loss_last": lines[-1].get("loss"),
                           "train_flops_per_sample": start.get("train_flops_per_sample"),
                           "peak_mem_gib": max((r["peak_mem_gib"] for r in lines if r.get("peak_mem_gib") is not None),
                                               default=None)}
    if not steady:
        return res | {"error": "one logged interval only: no steady steps (raise --steps)"}
    n = sum(k for k, _ in steady)
    step_s = sum(k * r["step_time_s"] for k, r in steady) / n
    res.update(steady_steps=n, steady_step_time_s=step_s, samples_per_s=global_batch / step_s,
               trainer_samples_per_s=_weighted(steady, "samples_per_s", by_time=False),
               data_wait_frac=_weighted(steady, "data_wait_frac", by_time=True),
               mfu=_weighted(steady, "mfu", by_time=True),
               compile_warmup_s=res["first_interval_s"] - step_s * n0)
    if "time" in first and "time" in lines[-1]:  # wall clock between lines: logging and the rest included
        res["wall_samples_per_s"] = global_batch * n / (lines[-1]["time"] - first["time"])
    return res


def run_group(cmd: list[str], env: dict[str, str], timeout: float) -> tuple[int | None, str]:
    """Run ``cmd`` in a process group of its own (its loader workers and compile workers with it): (exit status,
    or None after ``timeout``; its output). On a timeout, or a SIGTERM to this process (GNU timeout stopping
    the step), the whole group is killed, so no trainer is left holding the GPU."""
    p = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         start_new_session=True)

    def stop(signum: int, frame: Any) -> None:
        _kill_group(p)
        sys.exit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        output, _ = p.communicate(timeout=timeout)
        return p.returncode, output
    except subprocess.TimeoutExpired:
        _kill_group(p)
        output, _ = p.communicate()
        return None, output
    finally:
        signal.signal(signal.SIGTERM, previous)


def _kill_group(p: subprocess.Popen) -> None:
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def run_trainer(args: argparse.Namespace, cache: Path, out: Path, sets: list[str], timeout: float) -> dict[str, Any]:
    """One ``wam-train run`` subprocess; its summary, or its error with the last lines it printed."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    rec: dict[str, Any] = {"overrides": sets}
    t0 = time.perf_counter()
    rc, output = run_group(trainer_command(args, cache, out, sets), env, timeout)
    rec["wall_s"] = time.perf_counter() - t0
    (out.parent / f"{out.name}.log").write_text(output)
    if rc != 0:
        why = f"timed out after {timeout:.0f} s" if rc is None else f"wam-train run exited with {rc}"
        return rec | {"error": why, "stderr_tail": output.splitlines()[-TAIL_LINES:]}
    try:
        return rec | summarize(read_metrics(out / "metrics.jsonl"), args.global_batch)
    except (OSError, ValueError, KeyError) as exc:
        return rec | {"error": f"reading metrics.jsonl: {exc}", "stderr_tail": output.splitlines()[-TAIL_LINES:]}


class Budget:
    """What is left of ``--budget-s`` (unlimited without it)."""

    def __init__(self, seconds: float | None):
        self.end = None if seconds is None else time.monotonic() + seconds

    def left(self) -> float:
        return float("inf") if self.end is None else self.end - time.monotonic()

    def timeout(self) -> float:
        return min(3600.0, self.left() - 5.0)  # 5 s to write the JSON after a run that times out


def build_cache(args: argparse.Namespace, dtype: str, budget: Budget) -> dict[str, Any]:
    """A cache of ``dtype`` features in ``args.work / dtype``: where, its size, its build time (or the error)."""
    if budget.left() < MIN_RUN_S:
        return {"error": f"not built: {budget.left():.0f} s of --budget-s left"}
    from cache.summary import describe

    work = args.work / dtype
    shutil.rmtree(work, ignore_errors=True)
    t0 = time.perf_counter()
    try:
        path = build_demo_cache(work, args.logs, args.frames_per_log, args.feature_dim, image_size=args.image_wh,
                                feature_dtype=dtype, world_workers=max(1, min(args.logs, os.cpu_count() or 1)))
    except Exception as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}
    d = describe(path)
    shutil.rmtree(work / "data", ignore_errors=True)  # the world's JPEGs: the cache holds the crops
    return {"path": str(path), "build_s": time.perf_counter() - t0, "frames": d["num_frames"],
            "samples": d["num_samples"], "bytes": sum(f.stat().st_size for f in path.rglob("*") if f.is_file())}


def attempt(args: argparse.Namespace, name: str, cache: dict[str, Any], compiled: bool,
            budget: Budget) -> dict[str, Any]:
    """One trainer run into ``work/runs/name``."""
    mode = "compiled" if compiled else "eager"
    if budget.left() < MIN_RUN_S:
        return {"mode": mode, "error": f"not run: {budget.left():.0f} s of --budget-s left"}
    out = args.work / "runs" / name
    shutil.rmtree(out, ignore_errors=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = {"mode": mode} | run_trainer(args, Path(cache["path"]), out, overrides(args, compiled), budget.timeout())
    shutil.rmtree(out, ignore_errors=True)  # its checkpoint (1.6 GB at the paper's size)
    return rec


def one_run(args: argparse.Namespace, name: str, cache: dict[str, Any], budget: Budget) -> dict[str, Any]:
    """Run ``name`` (see RUNS). The int8 run is compiled, or eager when compiling fails."""
    dtype, compiled = RUNS[name]
    if "error" in cache:
        return {"mode": None, "error": f"no {dtype} cache: {cache['error']}"}
    fallback = dtype == "int8"
    rec = attempt(args, name, cache, compiled, budget)
    if compiled and fallback and "samples_per_s" not in rec:
        eager = attempt(args, f"{name}_eager", cache, False, budget)
        return eager | {"compiled_attempt": {k: rec[k] for k in ("error", "stderr_tail", "wall_s") if k in rec}}
    return rec


def random_batch(exp: Any, dev: Any, b: int) -> dict[str, Any]:
    """A training batch of ``b`` random samples shaped as ``exp``'s model expects."""
    import torch

    T, M = exp.model.num_frames, exp.model.num_cameras
    H, W = exp.model.encoder.crop_hw
    gh, gw = exp.model.encoder.grid_hw
    status = torch.zeros(b, T, 8, device=dev)
    status[..., 1] = 1
    status[..., 4] = 8.0
    return {"images": torch.randint(0, 256, (b, T, M, H, W, 3), dtype=torch.uint8, device=dev),
            "features": torch.randn(b, T, M, gh * gw, exp.model.geometry.teacher_feature_dim, device=dev).half(),
            "ego_status": status, "frame_mask": torch.ones(b, T, dtype=torch.bool, device=dev),
            "ego_valid": torch.ones(b, T, dtype=torch.bool, device=dev),
            "trajectory_valid": torch.ones(b, dtype=torch.bool, device=dev),
            "command": torch.ones(b, dtype=torch.long, device=dev),
            "current_index": torch.full((b,), exp.model.current_index, dtype=torch.long, device=dev),
            "trajectory": torch.randn(b, 8, 3, device=dev)}


def model_only_step(args: argparse.Namespace) -> dict[str, Any]:
    """In the child: the model's training step alone (bf16 autocast forward + losses, backward, AdamW, EMA) on
    one random micro-batch of ``args.micro_batch`` samples: ``args.warmup`` warm-up steps, then ``args.steps``
    timed (mean)."""
    import torch

    from latentwam.config import load_experiment
    from latentwam.losses import compute_losses
    from latentwam.model import build_model

    exp = load_experiment(args.config)
    dev = torch.device(args.device)
    torch.manual_seed(0)
    model = build_model(exp.model).to(dev).train()
    opt = torch.optim.AdamW(model.optimizer_param_groups(0.05), lr=2e-4, fused=(dev.type == "cuda") or None)
    batch = random_batch(exp, dev, args.micro_batch)

    def step() -> None:
        with torch.autocast(dev.type, dtype=torch.bfloat16):
            loss = compute_losses(model(batch), batch, exp.loss)["total"]
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        model.update_ema(0.996)

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize()

    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    for _ in range(args.warmup):
        step()
    sync()
    t0 = time.perf_counter()
    for _ in range(args.steps):
        step()
    sync()
    step_s = (time.perf_counter() - t0) / args.steps
    return {"micro_batch": args.micro_batch, "warmup_steps": args.warmup, "steps": args.steps,
            "steady_step_time_s": step_s, "samples_per_s": args.micro_batch / step_s,
            "peak_mem_gib": torch.cuda.max_memory_allocated() / 2**30 if dev.type == "cuda" else None}


def model_only_run(args: argparse.Namespace, budget: Budget) -> dict[str, Any]:
    """The ``model_only`` run: ``model_only_step`` in a child process of this script (its CUDA context, and
    the GPU memory it holds, end with it)."""
    if budget.left() < MIN_RUN_S:
        return {"mode": "eager", "error": f"not run: {budget.left():.0f} s of --budget-s left"}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--model-only-child", "--config", str(args.config),
           "--device", args.device, "--steps", str(args.steps), "--micro-batch", str(args.micro_batch),
           "--warmup", str(args.warmup)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    t0 = time.perf_counter()
    rc, output = run_group(cmd, env, budget.timeout())
    rec: dict[str, Any] = {"mode": "eager", "wall_s": time.perf_counter() - t0}
    tail = output.splitlines()[-TAIL_LINES:]
    if rc != 0:
        why = f"timed out after {budget.timeout():.0f} s" if rc is None else f"the child exited with {rc}"
        return rec | {"error": why, "stderr_tail": tail}
    try:
        return rec | json.loads(tail[-1])
    except (ValueError, IndexError):
        return rec | {"error": "the child printed no JSON line", "stderr_tail": tail}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    resolve(args)
    if args.model_only_child:
        print(json.dumps(model_only_step(args)))
        return 0
    budget = Budget(args.budget_s)
    keep = args.work is not None
    args.work = args.work or Path(tempfile.mkdtemp(prefix="bench_train_"))
    args.work.mkdir(parents=True, exist_ok=True)
    res: dict[str, Any] = {"machine": None, "date": time.strftime("%Y-%m-%d %H:%M"), "settings": _settings(args),
                           "dev_shm_gib": _shm_gib(), "workers_note": args.workers_note, "caches": {}, "runs": {}}
    try:
        for name in args.runs.split(","):
            if name == MODEL_ONLY:
                res["runs"][name] = model_only_run(args, budget)
            else:
                dtype = RUNS[name][0]
                if dtype not in res["caches"]:
                    res["caches"][dtype] = build_cache(args, dtype, budget)
                    _write(args.json, res)
                res["runs"][name] = one_run(args, name, res["caches"][dtype], budget)
            print(f"{name}: {_line(res['runs'][name])}", flush=True)
            _write(args.json, res)
    finally:
        if not keep:
            shutil.rmtree(args.work, ignore_errors=True)
    res["machine"] = describe_machine(("zarr", "numpy"))  # at the end: it opens a CUDA context in this process
    _write(args.json, res)
    print(json.dumps(res, indent=1))
    return 0 if all("samples_per_s" in r for r in res["runs"].values()) else 1


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    return {"config": str(args.config), "device": args.device, "steps": args.steps, "logs": args.logs,
            "frames_per_log": args.frames_per_log, "feature_dim": args.feature_dim,
            "image_size": list(args.image_wh), "global_batch_size": args.global_batch,
            "micro_batch_size": args.micro_batch, "log_every": args.log_every, "num_workers": args.workers,
            "compile_backend": args.compile_backend, "budget_s": args.budget_s}


def _shm_gib() -> float | None:
    try:
        st = os.statvfs("/dev/shm")
    except OSError:
        return None
    return st.f_frsize * st.f_blocks / 2**30


def _line(r: dict[str, Any]) -> str:
    if "samples_per_s" not in r:
        return f"FAILED ({r.get('mode')}): {r.get('error')}; " + " | ".join(r.get("stderr_tail", [])[-3:])
    mfu = f", MFU {r['mfu']:.1%}" if r.get("mfu") is not None else ""
    mem = f", peak {r['peak_mem_gib']:.1f} GiB" if r.get("peak_mem_gib") is not None else ""
    if "data_wait_frac" not in r:  # model_only: no loader, no compilation
        return f"{r['mode']}, model only: {r['samples_per_s']:.1f} samples/s{mem}"
    return (f"{r['mode']}: {r['samples_per_s']:.1f} samples/s, data wait {r['data_wait_frac']:.1%}{mfu}{mem}, "
            f"compile/warm-up {r['compile_warmup_s']:.1f} s")


def _write(path: Path | None, res: dict[str, Any]) -> None:
    if path is not None:
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(res, indent=1) + "\n")
        os.replace(tmp, path)


if __name__ == "__main__":
    sys.exit(main())
