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
difference of its trajectory from the eager one's; peak memory on CUDA. A failing variant records its error
and the others go on; the JSON is rewritten after each variant.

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

import torch  # noqa: E402

from _common import describe_machine  # noqa: E402
from latentwam.config import load_experiment  # noqa: E402
from latentwam.model import LatentWAM, build_model  # noqa: E402

VARIANTS = ("eager", "compile", "cudagraphs")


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


def time_variant(fn: Callable[..., dict[str, torch.Tensor]], x: tuple, args: argparse.Namespace,
                 device: torch.device, reference: torch.Tensor | None) -> dict[str, Any]:
    """First call, warm-up, then ``args.repeats`` synchronised calls (ms)."""
    autocast = torch.autocast(device.type, dtype=torch.bfloat16) if args.dtype == "bf16" else nullcontext()
    with torch.inference_mode(), autocast:
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        _sync(device)
        t0 = time.perf_counter()
        out = fn(*x)["trajectory"].float().clone()
        _sync(device)
        first_s = time.perf_counter() - t0
        for _ in range(args.warmup):
            fn(*x)
        ms = []
        for _ in range(args.repeats):
            _sync(device)
            t0 = time.perf_counter()
            fn(*x)
            _sync(device)
            ms.append((time.perf_counter() - t0) * 1e3)
    ms.sort()
    res: dict[str, Any] = {"first_call_s": first_s, "median_ms": statistics.median(ms),
                           "p90_ms": ms[min(len(ms) - 1, int(0.9 * len(ms)))], "mean_ms": statistics.fmean(ms),
                           "min_ms": ms[0], "calls": len(ms), "trajectory": out}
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
                           "repeats": args.repeats, "warmup": args.warmup, "variants": {}}
    x = inputs(model, device)
    reference = None
    for variant in args.variants:
        try:
            r = time_variant(planner(model, variant, args), x, args, device, reference)
        except Exception as exc:  # noqa: BLE001 - recorded; the other variants go on
            r = {"error": f"{type(exc).__name__}: {exc}"[:2000],
                 "traceback_tail": traceback.format_exc().splitlines()[-8:]}
        traj = r.pop("trajectory", None)
        if variant == "eager" and traj is not None:
            reference = traj
        res["variants"][variant] = r
        print(f"{variant}: " + (f"median {r['median_ms']:.2f} ms, p90 {r['p90_ms']:.2f} ms, first call "
                                f"{r['first_call_s']:.1f} s" if "error" not in r else f"FAILED: {r['error']}"),
              flush=True)
        if args.json:  # after each variant: a run stopped by a time limit keeps the finished ones
            tmp = args.json.with_name(args.json.name + ".tmp")
            tmp.write_text(json.dumps(res, indent=1) + "\n")
            os.replace(tmp, args.json)
    print(json.dumps(res, indent=1))
    return 0 if all("error" not in r for r in res["variants"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
