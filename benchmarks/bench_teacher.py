"""Teacher throughput: frames/s of the geometry transformer with random weights (no checkpoint needed).

* FLOPs of the full WorldMirror configuration per 3-view 224x448 frame, counted with
  ``torch.utils.flop_counter`` on the meta device (no memory, no time) and analytically, compared with
  a quoted ~3.9 TFLOP per frame.
* CPU: the full configuration does not run in reasonable time on a few cores (3.2 TFLOP per frame), so a
  reduced configuration is timed, its achieved GFLOP/s measured, and the built-in ``tiny`` teacher timed;
  the full configuration's CPU time is an extrapolation at that rate and is labelled as such.
* GPU (when CUDA is available): the full configuration, bf16 autocast, a batch sweep over frames, time per
  frame and peak memory, plus the bf16-vs-fp32 agreement of the features.

All timings run the whole teacher path (uint8 crops + K' + cam2world -> features), as the cache build does.

    .venv/bin/python benchmarks/bench_teacher.py                # print results (JSON + markdown)
    .venv/bin/python benchmarks/bench_teacher.py --write-docs   # also update docs/benchmarks.md
    python3 benchmarks/bench_teacher.py --no-cpu --json teacher.json   # GPU only (scripts/gpu_checks.sh)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _common import cpu_model
from pipeline.teachers.base import TeacherInfo, build_teacher
from pipeline.teachers.geometry_teacher import GeometryTeacher
from pipeline.teachers.geometry_transformer import GeometryTransformerConfig, VisualGeometryTransformer

H, W, VIEWS = 224, 448, 3
QUOTED_TFLOP = 3.9  # a quoted per-frame cost of WorldMirror on 3 views, compared with our FLOP count
FULL = GeometryTransformerConfig(enable_cond=True)  # released WorldMirror: ViT-L/14 reg4 + 24 x (frame, global)
REDUCED = GeometryTransformerConfig(enable_cond=True, embed_dim=256, num_heads=4, depth=4, dino_depth=4,
                                    dino_num_heads=4)
SECTION = "## Teacher throughput"


def frame_inputs(b: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    images = torch.from_numpy(rng.integers(0, 256, (b, VIEWS, H, W, 3), dtype=np.uint8))
    k = torch.tensor([[300.0, 0, 224], [0, 300.0, 112], [0, 0, 1]]).expand(b, VIEWS, 3, 3).clone()
    c2w = torch.eye(4).expand(b, VIEWS, 4, 4).clone()
    c2w[:, :, 0, 3] = torch.arange(VIEWS, dtype=torch.float32) * 0.5
    return images, k, c2w


def random_teacher(cfg: GeometryTransformerConfig, device: str) -> GeometryTeacher:
    with torch.device(device):  # random init directly on the target device
        model = VisualGeometryTransformer(cfg)
    info = TeacherInfo(
        name="worldmirror-random", source="random weights (benchmark)", feature_dim=2 * cfg.embed_dim,
        patch_size=cfg.patch_size, patch_start_idx=cfg.patch_start_idx, layer="last", license_name="n/a",
        license_notice="n/a",
    )
    return GeometryTeacher(model, info, device=device, cond_flags=(1, 0, 1))


def count_flops(cfg: GeometryTransformerConfig, b: int = 1) -> float:
    """FLOPs (multiply-add = 2) of one forward over b frames, counted on the meta device."""
    with torch.device("meta"):
        model = VisualGeometryTransformer(cfg).eval()
        x = torch.rand(b, VIEWS, 3, H, W)
        pose, rays = torch.rand(b, VIEWS, 7), torch.rand(b, VIEWS, 4)
    counter = FlopCounterMode(display=False)
    with counter, torch.no_grad():
        model.patch_features(x, pose=pose, rays=rays, cond_flags=(1, 0, 1))
    return float(counter.get_total_flops())


def analytic_flops(cfg: GeometryTransformerConfig) -> dict[str, float]:
    """Matmul FLOPs per frame by part: 24 d^2 per token per block (qkv, proj, 4x MLP) + 4 T^2 d attention."""
    d = cfg.embed_dim
    p = (H // cfg.patch_size) * (W // cfg.patch_size)
    per_token = 2 * d * d * (3 + 1 + 2 * cfg.mlp_ratio)

    def blocks(n_blocks: int, tokens: int, seqs: int) -> float:
        return n_blocks * seqs * (tokens * per_token + 4 * tokens * tokens * d)

    tokens = cfg.patch_start_idx + p
    parts = {
        "patch_conv": VIEWS * p * 2 * 3 * cfg.patch_size**2 * d,
        "dinov2_blocks": blocks(cfg.dino_depth, 1 + cfg.dino_num_register_tokens + p, VIEWS),
        "frame_blocks": blocks(cfg.depth, tokens, VIEWS),
        "global_blocks": blocks(cfg.depth, VIEWS * tokens, 1),
    }
    parts["total"] = sum(parts.values())
    return parts


def time_calls(fn, repeats: int, sync=lambda: None) -> float:
    """Best (minimum) seconds per call after one warm-up call: the CPUs of this machine are shared."""
    fn()
    sync()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return min(times)


def bench_cpu(repeats: int) -> dict:
    threads = torch.get_num_threads()
    out = {"threads": threads, "runs": []}
    tiny = "tiny teacher (32 wide, 2+2 blocks, D=2048)"
    reduced = "reduced WorldMirror (256 wide, DINO 4 + 4x(frame, global))"
    for label, make, b, n_threads in (
        (tiny, lambda: build_teacher("tiny"), 1, 1),
        (tiny, lambda: build_teacher("tiny"), 1, threads),
        (tiny, lambda: build_teacher("tiny"), 4, threads),
        (reduced, lambda: random_teacher(REDUCED, "cpu"), 1, threads),
        (reduced, lambda: random_teacher(REDUCED, "cpu"), 2, threads),
    ):
        torch.manual_seed(0)
        torch.set_num_threads(n_threads)
        teacher = make()
        inputs = frame_inputs(b)
        sec = time_calls(lambda: teacher(*inputs), repeats)  # noqa: B023 (called at once, in this iteration)
        torch.set_num_threads(threads)
        run = {"model": label, "threads": n_threads, "batch_frames": b, "s_per_call": sec,
               "ms_per_frame": 1e3 * sec / b, "frames_per_s": b / sec}
        if label == reduced:
            run["gflop_per_frame"] = count_flops(REDUCED) / 1e9
            run["achieved_gflop_s"] = run["gflop_per_frame"] * run["frames_per_s"]
        out["runs"].append(run)
    rate = max(r["achieved_gflop_s"] for r in out["runs"] if "achieved_gflop_s" in r)
    out["full_config_extrapolated_s_per_frame"] = count_flops(FULL) / 1e9 / rate
    return out


def bench_gpu(batches: list[int], repeats: int) -> dict:
    dev = "cuda"
    props = torch.cuda.get_device_properties(0)
    out = {"device": props.name, "memory_gib": props.total_memory / 2**30, "runs": []}
    torch.manual_seed(0)
    teacher = random_teacher(FULL, dev)
    flop_per_frame = count_flops(FULL)
    sync = torch.cuda.synchronize
    for b in batches:
        inputs = frame_inputs(b)
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()
        try:
            sec = time_calls(lambda: teacher(*inputs), repeats, sync)  # noqa: B023 (called at once, in this iteration)
        except torch.OutOfMemoryError:
            out["runs"].append({"batch_frames": b, "error": "out of memory"})
            break
        out["runs"].append({
            "batch_frames": b, "ms_per_frame": 1e3 * sec / b, "frames_per_s": b / sec,
            "peak_memory_gib": torch.cuda.max_memory_allocated() / 2**30,
            "achieved_tflop_s": flop_per_frame / 1e12 * b / sec,
        })
    # bf16 autocast (what the cache stores) against an fp32 run of the same random weights.
    inputs = frame_inputs(1, seed=1)
    bf16 = teacher(*inputs)
    teacher.autocast_dtype = None
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    fp32 = teacher(*inputs)
    teacher.autocast_dtype = torch.bfloat16
    cos = torch.nn.functional.cosine_similarity(bf16.flatten(0, 2), fp32.flatten(0, 2), dim=-1)
    out["bf16_vs_fp32"] = {"mean_cosine": float(cos.mean()), "min_cosine": float(cos.min()),
                           "max_abs_diff": float((bf16 - fp32).abs().max()), "fp32_std": float(fp32.std())}
    return out


def markdown(res: dict) -> str:
    lines = _markdown_header(res) + _markdown_cpu(res["cpu"])
    lines += _markdown_gpu(res["gpu"]) if res.get("gpu") else [
        "**GPU**: not measured in this run (no CUDA device). The script's GPU branch runs the full "
        "configuration with a batch sweep when one is available.", ""]
    return "\n".join(lines)


def _markdown_header(res: dict) -> list[str]:
    """The machine, what is timed, and the FLOP count against the quoted figure."""
    m = res["machine"]
    parts = res["flops"]["analytic_parts_tflop"]
    return [
        SECTION,
        "",
        f"`benchmarks/bench_teacher.py`, {res['date']}. Machine: {m['nproc']} CPUs ({m['cpu']}), torch {m['torch']}, "
        f"{m['torch_threads']} torch threads, load average {m['load_average_at_start']:.1f} at the start "
        "(shared machine: times are the best of the repeats)"
        + (f"; GPU {res['gpu']['device']}" if res.get("gpu") else "; no GPU in this run") + ".",
        "Random weights (throughput does not depend on them); the whole teacher path is timed: uint8 crops + K' + "
        "cam2world -> priors -> geometry transformer -> last block's concat(frame, global) patch tokens.",
        "",
        "**FLOPs per 3-view 224x448 frame, full WorldMirror configuration** (ViT-L/14 reg4 patch embedding, 24 frame + "
        "24 global blocks, 1024 wide, 519 tokens per view):",
        "",
        "| count | TFLOP | vs quoted 3.9 |",
        "|---|---|---|",
        f"| torch.utils.flop_counter (meta device) | {res['flops']['counted_tflop']:.3f} | "
        f"{res['flops']['counted_tflop'] / QUOTED_TFLOP:.2f}x |",
        f"| analytic (24 d^2 per token per block + 4 T^2 d attention) | {res['flops']['analytic_tflop']:.3f} | "
        f"{res['flops']['analytic_tflop'] / QUOTED_TFLOP:.2f}x |",
        "",
        "The count covers the geometry transformer, which is all the teacher runs (DINOv2 ViT-L "
        f"{parts['dinov2_blocks']:.2f}, frame blocks {parts['frame_blocks']:.2f}, "
        f"global blocks {parts['global_blocks']:.2f} "
        f"TFLOP); the quoted ~3.9 is {QUOTED_TFLOP / res['flops']['counted_tflop']:.2f}x our count. Both counts agree "
        "with each other, so the quote was presumably made differently (e.g. including prediction heads); the quoted "
        "10-15 ms per frame on an H100 corresponds to 210-320 TFLOP/s on our count.",
        "",
    ]


def _markdown_cpu(cpu: dict) -> list[str]:
    """The CPU table (reduced configuration and tiny teacher) and the full configuration's extrapolated time."""
    runs = cpu["runs"]
    lines = [
        "**CPU**. The full configuration is not run on CPU; the reduced one is (256 wide, 4 heads, DINOv2 depth 4, "
        f"4 block pairs: {runs[-1]['gflop_per_frame']:.1f} GFLOP per frame).",
        "",
        "| model | torch threads | frames per call | ms / frame | frames / s | achieved GFLOP/s |",
        "|---|---|---|---|---|---|",
    ]
    for r in runs:
        gf = f"{r['achieved_gflop_s']:.1f}" if "achieved_gflop_s" in r else "-"
        lines.append(f"| {r['model']} | {r['threads']} | {r['batch_frames']} | {r['ms_per_frame']:.1f} | "
                     f"{r['frames_per_s']:.2f} | {gf} |")
    if runs[1]["threads"] != 1:
        lines += ["", f"Tiny teacher, one frame per call: {runs[0]['ms_per_frame']:.1f} ms on one torch thread vs "
                  f"{runs[1]['ms_per_frame']:.1f} ms on {runs[1]['threads']} "
                  f"(ratio {runs[1]['ms_per_frame'] / runs[0]['ms_per_frame']:.2f}); "
                  "on a busy machine a multi-threaded GEMM waits for its slowest thread."]
    return lines + [
        "",
        f"Extrapolated at the best achieved CPU rate, the full configuration would take about "
        f"{cpu['full_config_extrapolated_s_per_frame']:.0f} s per frame on this machine (an extrapolation, "
        "not a measurement): caches with the real teacher are built on a GPU.",
        "",
    ]


def _markdown_gpu(g: dict) -> list[str]:
    """The GPU batch sweep and the bf16-vs-fp32 agreement."""
    lines = [
        f"**GPU** ({g['device']}, full configuration, bf16 autocast, fp32 weights):",
        "",
        "| frames per call | ms / frame | frames / s | peak memory GiB | achieved TFLOP/s |",
        "|---|---|---|---|---|",
    ]
    for r in g["runs"]:
        if "error" in r:
            lines.append(f"| {r['batch_frames']} | {r['error']} | | | |")
        else:
            lines.append(f"| {r['batch_frames']} | {r['ms_per_frame']:.2f} | {r['frames_per_s']:.1f} | "
                         f"{r['peak_memory_gib']:.2f} | {r['achieved_tflop_s']:.0f} |")
    a = g["bf16_vs_fp32"]
    return lines + ["", f"bf16 vs fp32 features (random weights): mean cosine {a['mean_cosine']:.5f}, min "
                    f"{a['min_cosine']:.5f}, max abs diff {a['max_abs_diff']:.3g} "
                    f"(feature std {a['fp32_std']:.3g}).", ""]


def write_section(path: Path, body: str) -> None:
    """Replace (or append) our own section, leaving the other helpers' headings untouched."""
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    start = text.find(SECTION + "\n")
    if start < 0:
        text = text.rstrip("\n") + "\n\n" + body.rstrip("\n") + "\n"
    else:
        nxt = text.find("\n## ", start + len(SECTION))
        end = len(text) if nxt < 0 else nxt + 1
        text = text[:start] + body.rstrip("\n") + "\n" + ("\n" + text[end:] if nxt >= 0 else "")
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batches", default="1,2,4,8,16,32", help="GPU batch sweep (frames per call)")
    ap.add_argument("--no-cpu", action="store_true", help="skip the CPU runs (e.g. on the GPU machine)")
    ap.add_argument("--write-docs", action="store_true", help="update the '## Teacher throughput' section")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    args = ap.parse_args(argv)
    res = {
        "date": time.strftime("%Y-%m-%d"),
        "machine": {"nproc": os.cpu_count(), "cpu": cpu_model(), "torch": torch.__version__,
                    "torch_threads": torch.get_num_threads(),
                    "load_average_at_start": os.getloadavg()[0] if hasattr(os, "getloadavg") else None},
        "flops": {"counted_tflop": count_flops(FULL) / 1e12, "analytic_tflop": analytic_flops(FULL)["total"] / 1e12,
                  "analytic_parts_tflop": {k: v / 1e12 for k, v in analytic_flops(FULL).items()},
                  "quoted_tflop": QUOTED_TFLOP},
    }
    if not args.no_cpu:
        res["cpu"] = bench_cpu(args.repeats)
    if torch.cuda.is_available():
        res["gpu"] = bench_gpu([int(b) for b in args.batches.split(",")], args.repeats)
    print(json.dumps(res, indent=2))
    if "cpu" in res:
        md = markdown(res)
        print(md)
        if args.write_docs:
            write_section(REPO / "docs" / "benchmarks.md", md)
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
