"""Planning latency of the NAVSIM agent's model path at batch 1: ``LatentWAM.plan_current``.

The agent (navsim_agent.agent) plans from the current frame alone: uint8 crops (1, 3, 224, 448, 3), ego status
(1, 8) and the driving command (1,), under ``torch.inference_mode``. This times that call on the configured
model (random init: latency does not depend on the weights), in bf16 weights under bf16 autocast on CUDA (fp32
on the CPU), for each variant:

* ``eager``: the module as it is;
* ``compile``: ``torch.compile(mode=--compile-mode)`` (default ``default``; ``max-autotune-no-cudagraphs``
  autotunes the GEMMs too, at minutes of compile time);
* ``cudagraphs``: ``torch.compile(mode="reduce-overhead")`` (CUDA graphs; CUDA only).

Each variant: its first call (compilation included) timed alone, then ``--warmup`` calls, then ``--repeats``
calls each timed between device synchronisations (perf_counter): median, p90, mean, min; the largest
difference of its trajectory from the eager one's; peak memory on CUDA. Right after the eager variant (before
any compiled one), the per-module latency: the encoder (SCWE on the frame's crops) and the trajectory decoder,
each called alone (eager) with the inputs ``plan_current`` gives it, timed the same way (paper App. C reports
these two at batch 1). A failing variant or module records its error and the others go on; the JSON is
rewritten after each.

    python benchmarks/bench_plan.py --json plan.json                                   # CUDA, paper config
    python benchmarks/bench_plan.py --device cpu --config configs/demo.yaml --repeats 5 # CPU smoke test
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
import traceback
from contextlib import nullcontext
from pathlib import Path
from typing import Any, Callable

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch

from _common import describe_machine
from latentwam.config import load_experiment
from latentwam.model import LatentWAM, build_model

VARIANTS = ("eager", "compile", "cudagraphs")
MODULES = ("encoder", "trajectory_decoder")  # timed alone with the inputs plan_current gives them


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=REPO / "configs" / "paper.yaml", help="experiment YAML")
    ap.add_argument("--device", default="auto", choices=("auto", "cuda", "cpu"))
    ap.add_argument("--dtype", choices=("bf16", "fp32"),
                    help="weights and autocast (default bf16 on CUDA, fp32 on CPU)")
    ap.add_argument("--repeats", type=int, default=100, help="timed calls per variant")
    ap.add_argument("--warmup", type=int, default=10, help="untimed calls after the first")
    ap.add_argument("--variants", help=f"comma-separated, of {', '.join(VARIANTS)} (default: all on CUDA, "
                    "eager,compile on CPU)")
    ap.add_argument("--compile-mode", default="default", help="torch.compile mode of the 'compile' variant")
    ap.add_argument("--backend", help="torch.compile backend (default inductor on CUDA, aot_eager on CPU)")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)
    if args.device == "auto":
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    cuda = args.device == "cuda"
    args.dtype = args.dtype or ("bf16" if cuda else "fp32")
    args.backend = args.backend or ("inductor" if cuda else "aot_eager")
    args.variants = (args.variants or ",".join(VARIANTS if cuda else VARIANTS[:2])).split(",")
    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variants {unknown}; choose from {list(VARIANTS)}")
    if args.repeats < 1 or args.warmup < 0:
        ap.error("--repeats must be >= 1 and --warmup >= 0")
    return args


def inputs(model: LatentWAM, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One frame's crops, ego status and command as the agent builds them (batch 1, fixed seed)."""
    cfg = model.config
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (1, cfg.num_cameras, *cfg.encoder.crop_hw, 3), generator=g, dtype=torch.uint8)
    ego = torch.zeros(1, cfg.ego.status_dim)
    ego[0, 1] = 1.0  # command one-hot: forward
    ego[0, 4] = 8.0  # 8 m/s
    return images.to(device), ego.to(device), torch.ones(1, dtype=torch.long, device=device)


def planner(model: LatentWAM, variant: str, args: argparse.Namespace) -> Callable[..., dict[str, torch.Tensor]]:
    """``plan_current`` as the variant runs it."""
    if variant == "eager":
        return model.plan_current
    torch._dynamo.reset()  # each variant compiles afresh
    if args.backend != "inductor":
        return torch.compile(model.plan_current, backend=args.backend)
    mode = "reduce-overhead" if variant == "cudagraphs" else args.compile_mode
    return torch.compile(model.plan_current, mode=None if mode == "default" else mode)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _autocast(args: argparse.Namespace, device: torch.device):
    return torch.autocast(device.type, dtype=torch.bfloat16) if args.dtype == "bf16" else nullcontext()


def _timed_calls(fn: Callable[[], Any], args: argparse.Namespace, device: torch.device) -> list[float]:
    """``args.repeats`` calls of ``fn`` after ``args.warmup``, each timed between device synchronisations (ms)."""
    for _ in range(args.warmup):
        fn()
    ms = []
    for _ in range(args.repeats):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        ms.append((time.perf_counter() - t0) * 1e3)
    return sorted(ms)


def _stats(ms: list[float]) -> dict[str, Any]:
    """Median, p90, mean and min of sorted milliseconds."""
    return {"median_ms": statistics.median(ms), "p90_ms": ms[min(len(ms) - 1, int(0.9 * len(ms)))],
            "mean_ms": statistics.fmean(ms), "min_ms": ms[0], "calls": len(ms)}


def module_inputs(model: LatentWAM, x: tuple) -> dict[str, tuple[tuple, dict]]:
    """The (args, kwargs) each of MODULES is called with in one eager ``plan_current(*x)`` (forward pre-hooks)."""
    got: dict[str, tuple[tuple, dict]] = {}

    def catch(name: str):
        def hook(module, hook_args, hook_kwargs) -> None:
            got.setdefault(name, (hook_args, hook_kwargs))
        return hook

    hooks = [getattr(model, n).register_forward_pre_hook(catch(n), with_kwargs=True) for n in MODULES]
    try:
        model.plan_current(*x)
    finally:
        for h in hooks:
            h.remove()
    return got


def time_modules(model: LatentWAM, x: tuple, args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    """Per-module latency (eager): each of MODULES called alone with its inputs from ``plan_current``."""
    out: dict[str, Any] = {}
    with torch.inference_mode(), _autocast(args, device):
        inputs_of = module_inputs(model, x)
        for name in MODULES:
            try:
                call_args, call_kwargs = inputs_of[name]
                module = getattr(model, name)
                out[name] = _stats(_timed_calls(lambda: module(*call_args, **call_kwargs), args, device))  # noqa: B023 (called at once)
            except Exception as exc:
                out[name] = {"error": f"{type(exc).__name__}: {exc}"[:2000]}
    return out


def time_variant(fn: Callable[..., dict[str, torch.Tensor]], x: tuple, args: argparse.Namespace,
                 device: torch.device, reference: torch.Tensor | None) -> dict[str, Any]:
    """First call, warm-up, then ``args.repeats`` synchronised calls (ms)."""
    with torch.inference_mode(), _autocast(args, device):
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        _sync(device)
        t0 = time.perf_counter()
        out = fn(*x)["trajectory"].float().clone()
        _sync(device)
        first_s = time.perf_counter() - t0
        ms = _timed_calls(lambda: fn(*x), args, device)
    res: dict[str, Any] = {"first_call_s": first_s, **_stats(ms), "trajectory": out}
    if reference is not None:
        res["max_abs_diff_vs_eager_m"] = float((out - reference).abs().max())
    if device.type == "cuda":
        res["peak_mem_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
    return res


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    device = torch.device(args.device)
    exp = load_experiment(args.config)
    torch.manual_seed(0)
    model = build_model(exp.model).eval()
    model = model.to(device, torch.bfloat16 if args.dtype == "bf16" else torch.float32)
    res: dict[str, Any] = {"machine": describe_machine(), "date": time.strftime("%Y-%m-%d %H:%M"),
                           "config": str(args.config), "device": args.device,
                           "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
                           "dtype": args.dtype, "backend": args.backend, "compile_mode": args.compile_mode,
                           "repeats": args.repeats, "warmup": args.warmup, "variants": {}, "modules": {}}
    x = inputs(model, device)
    reference = None
    for variant in args.variants:
        try:
            r = time_variant(planner(model, variant, args), x, args, device, reference)
        except Exception as exc:
            r = {"error": f"{type(exc).__name__}: {exc}"[:2000],
                 "traceback_tail": traceback.format_exc().splitlines()[-8:]}
        traj = r.pop("trajectory", None)
        if variant == "eager" and traj is not None:
            reference = traj
        res["variants"][variant] = r
        print(f"{variant}: " + (f"median {r['median_ms']:.2f} ms, p90 {r['p90_ms']:.2f} ms, first call "
                                f"{r['first_call_s']:.1f} s" if "error" not in r else f"FAILED: {r['error']}"),
              flush=True)
        _write(args.json, res)  # after each variant: a run stopped by a time limit keeps the finished ones
        # Before the compiled variants: after one, eager calls of the modules ran ~1.5x slower (CPU, aot_eager).
        if variant == "eager" or (variant == args.variants[-1] and not res["modules"]):
            modules(model, x, args, device, res)
    print(json.dumps(res, indent=1))
    parts = list(res["variants"].values()) + list(res["modules"].values())
    return 0 if all("error" not in r for r in parts) else 1


def modules(model: LatentWAM, x: tuple, args: argparse.Namespace, device: torch.device, res: dict[str, Any]) -> None:
    """Time MODULES into ``res["modules"]``, print them and rewrite the JSON."""
    res["modules"] = time_modules(model, x, args, device)
    print("modules (eager): " + ", ".join(f"{n} " + (f"median {m['median_ms']:.2f} ms" if "error" not in m else
                                                     f"FAILED: {m['error']}") for n, m in res["modules"].items()),
          flush=True)
    _write(args.json, res)


def _write(path: Path | None, res: dict[str, Any]) -> None:
    if path is not None:
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(res, indent=1) + "\n")
        os.replace(tmp, path)


if __name__ == "__main__":
    sys.exit(main())
