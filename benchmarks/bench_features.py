"""8-bit teacher features (cache.quant): what each scheme saves in bytes and costs in fidelity.

* Bytes at the paper's sizes (M=3 cameras, S=512 patches = a 16x32 grid of 14-px patches on 224x448 crops,
  D=2048; crops 3 x 224 x 448 x 3 uint8): features fp16 vs int8 codes + scales, the whole frame (features +
  crops), and the bytes the loader moves per sample (its frames at offsets -3, 0, +4, +8). Every count is the
  ``.nbytes`` of the arrays ``cache.quant.quantize`` returns (token scale float32 (M, S), channel scale
  float32 (M, D)), as the cache stores them.
* Fidelity on three feature distributions: the tiny teacher's features at D=2048 on the synthetic world's crops
  (a demo cache built by the real build path), N(0, 1), and N(0, 1) with 1% of channels at 100x and 4 tokens
  per camera at 10x norm (the "massive activations" of ViTs with registers). Per scheme: the cosine per token
  of LN(dequantised) and LN(original) (LayerNorm over channels, no affine, as L_align applies it), mean and
  worst; and |L_align(student, dequantised) - L_align(student, original)| from the real
  ``latentwam.losses.alignment_loss``, the student being the original plus Gaussian noise of 0.5x each
  channel's std (fixed seed), so L_align is near 0.1, neither 0 nor 1.

    .venv/bin/python benchmarks/bench_features.py [--frames 8] [--json out.json]
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import build_demo_cache, describe_machine, parse_image_size
from cache.quant import QUANT_SCHEMES, dequantize, quantize
from cache.reader import CacheReader
from cache.sample import CAMERAS, FRAME_OFFSETS
from latentwam.losses import alignment_loss

M, S, D = len(CAMERAS), 512, 2048  # the paper's cache: 3 cameras, 16 x 32 patches, WorldMirror's 2048 channels
CROP_HW = (224, 448)
FEATURE_RATIO_TARGET = 0.52  # int8 features (codes + scales) vs fp16
FRAME_RATIO_TARGET = 0.6  # whole frame (features + crops) vs fp16 features + crops
DL_TARGET = 1e-3  # |dL_align|
COS_TARGET = 0.999  # worst token's cosine
STUDENT_NOISE = 0.5  # student = original + N(0, (0.5 std_channel)^2)
OUTLIER_CHANNEL_FRACTION, OUTLIER_CHANNEL_GAIN = 0.01, 100.0
OUTLIER_TOKENS, OUTLIER_TOKEN_GAIN = 4, 10.0  # per (frame, camera)


# -- bytes ---------------------------------------------------------------------------------------------------

def measure_bytes(seed: int = 0) -> dict:
    """Bytes per frame and per sample, from the arrays ``quantize`` returns for one sample's frames."""
    t = len(FRAME_OFFSETS)
    x = np.random.default_rng(seed).standard_normal((t, M, S, D), dtype=np.float32)
    fp16 = x.astype(np.float16)
    crops = np.zeros((t, M, *CROP_HW, 3), np.uint8)
    rows: dict[str, dict] = {"fp16": {"codes": fp16[0].nbytes, "token_scale": 0, "channel_scale": 0,
                                      "sample_features": fp16.nbytes}}
    for scheme in QUANT_SCHEMES:
        codes, scale, channel = quantize(x, scheme)
        rows[scheme] = {"codes": codes[0].nbytes, "token_scale": scale[0].nbytes,
                        "channel_scale": 0 if channel is None else channel[0].nbytes,
                        "sample_features": codes.nbytes + scale.nbytes + (0 if channel is None else channel.nbytes)}
    base = rows["fp16"]
    for r in rows.values():
        r["features"] = r["codes"] + r["token_scale"] + r["channel_scale"]
        r["frame"] = r["features"] + crops[0].nbytes
        r["sample"] = r["sample_features"] + crops.nbytes
        r["features_ratio"] = r["features"] / base["codes"]
        r["frame_ratio"] = r["frame"] / (base["codes"] + crops[0].nbytes)
        r["features_met"] = r["features_ratio"] <= FEATURE_RATIO_TARGET
        r["frame_met"] = r["frame_ratio"] <= FRAME_RATIO_TARGET
    return {"shape": {"cameras": M, "patches": S, "channels": D, "crop_hw": list(CROP_HW), "frames_per_sample": t},
            "crops_per_frame": crops[0].nbytes, "rows": rows}


def bytes_markdown(res: dict) -> str:
    mb = 1e6
    offsets = ", ".join(f"{o:+d}" if o else "0" for o in FRAME_OFFSETS)
    lines = [f"Per frame: {M} cameras x {S} patches x {D} channels; crops {M} x {CROP_HW[0]} x {CROP_HW[1]} x 3 "
             f"uint8 = {res['crops_per_frame'] / mb:.3f} MB. Per sample: {res['shape']['frames_per_sample']} "
             f"frames (offsets {offsets}): features + crops, the bytes the loader moves.", "",
             f"| features | codes (B) | token scale (B) | channel scale (B) | features/frame | vs fp16 "
             f"(<= {FEATURE_RATIO_TARGET}) | frame (+ crops) | vs fp16 (<= {FRAME_RATIO_TARGET}) | per sample |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]

    def verdict(r: dict, key: str) -> str:
        return "" if r is res["rows"]["fp16"] else f" ({'met' if r[key] else 'not met'})"

    for name, r in res["rows"].items():
        label = "fp16" if name == "fp16" else f"int8 `{name}`"
        lines.append(f"| {label} | {r['codes']:,} | {r['token_scale']:,} | {r['channel_scale']:,} | "
                     f"{r['features'] / mb:.3f} MB | {r['features_ratio']:.4f}x{verdict(r, 'features_met')} | "
                     f"{r['frame'] / mb:.3f} MB | {r['frame_ratio']:.4f}x{verdict(r, 'frame_met')} | "
                     f"{r['sample'] / mb:.2f} MB |")
    return "\n".join(lines)


# -- feature distributions -----------------------------------------------------------------------------------

def tiny_teacher_features(work: Path, frames: int, feature_dim: int, image_size: tuple[int, int]) -> np.ndarray:
    """(frames, M, S, D) float32: the first distinct valid frames of a demo cache built with the tiny teacher,
    read as a trainer reads them (``CacheReader.get_batch``)."""
    # The smallest demo world: 2 logs (one train, one held-out), 14 frames each (a NAVSIM scene is 4 + 10).
    cache = build_demo_cache(work, logs=2, frames_per_log=max(14, frames), feature_dim=feature_dim,
                             image_size=image_size)
    reader = CacheReader(cache, images=False)
    seen: set[bytes] = set()
    out: list[np.ndarray] = []
    for i in range(len(reader)):  # samples overlap: a frame appears in several, keep it once
        batch = reader.get_batch([i])
        for f, ok in zip(batch["features"][0], batch["frame_mask"][0]):
            key = hashlib.sha1(f.tobytes()).digest()
            if ok and key not in seen:
                seen.add(key)
                out.append(np.asarray(f, np.float32))
        if len(out) >= frames:
            break
    if len(out) < frames:
        raise RuntimeError(f"the demo cache at {cache} has {len(out)} distinct valid frames, {frames} asked for")
    return np.stack(out[:frames])


def gaussian(frames: int, dim: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((frames, M, S, dim), dtype=np.float32)


def gaussian_outliers(frames: int, dim: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """N(0, 1) with a fixed 1% of channels at 100x (the same channels in every token, as massive activations
    are) and 4 random tokens per (frame, camera) at 10x norm; and the mask of the ordinary channels."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((frames, M, S, dim), dtype=np.float32)
    n_out = max(1, round(OUTLIER_CHANNEL_FRACTION * dim))
    ordinary = np.ones(dim, bool)
    ordinary[rng.choice(dim, n_out, replace=False)] = False
    x[..., ~ordinary] *= OUTLIER_CHANNEL_GAIN
    for f in range(frames):
        for m in range(M):
            x[f, m, rng.choice(S, OUTLIER_TOKENS, replace=False)] *= OUTLIER_TOKEN_GAIN
    return x, ordinary


# -- fidelity ------------------------------------------------------------------------------------------------

def token_cosine(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """cos(LN(a), LN(b)) per token, LayerNorm over channels without affine (as L_align normalises)."""
    d = a.shape[-1]
    return F.cosine_similarity(F.layer_norm(a, (d,)), F.layer_norm(b, (d,)), dim=-1, eps=1e-6)


def align(pred: torch.Tensor, feats: torch.Tensor) -> float:
    """The trainer's L_align of student ``pred`` against teacher ``feats``, both (B, T, M, S, D), every
    frame valid."""
    valid = torch.ones(feats.shape[:2], dtype=torch.bool)
    return float(alignment_loss({"geometry_pred": pred}, {"features": feats}, valid))


def student_output(x: torch.Tensor, seed: int) -> torch.Tensor:
    """The original plus Gaussian noise of 0.5x each channel's std over all tokens (fixed seed)."""
    std = x.reshape(-1, x.shape[-1]).std(dim=0)
    gen = torch.Generator().manual_seed(seed)
    return x + STUDENT_NOISE * std * torch.randn(x.shape, generator=gen)


def fidelity(x: np.ndarray, ordinary: np.ndarray | None, seed: int) -> dict:
    """Per scheme: token cosines (mean, worst), L_align and |dL_align| for features ``x`` (F, M, S, D)."""
    orig = torch.from_numpy(x)[None]  # (B=1, T=F, M, S, D): one batch of all frames
    pred = student_output(orig, seed)
    l_orig = align(pred, orig)
    out: dict = {"frames": x.shape[0], "tokens": int(np.prod(x.shape[:-1])), "l_align_original": l_orig}
    for scheme in QUANT_SCHEMES:
        deq = torch.from_numpy(dequantize(*quantize(x, scheme)))[None]
        cos = token_cosine(deq, orig)
        l_deq = align(pred, deq)
        r = {"cos_mean": float(cos.mean()), "cos_worst": float(cos.min()), "l_align": l_deq,
             "dl_align": abs(l_deq - l_orig)}
        if ordinary is not None:
            keep = torch.from_numpy(ordinary)
            cos_o = token_cosine(deq[..., keep], orig[..., keep])
            r["ordinary_cos_mean"], r["ordinary_cos_worst"] = float(cos_o.mean()), float(cos_o.min())
        r["dl_met"] = r["dl_align"] < DL_TARGET
        r["cos_met"] = r["cos_worst"] >= COS_TARGET
        out[scheme] = r
        del deq, cos
    return out


def pick_scheme(fid: dict, nbytes: dict) -> str | None:
    """The scheme meeting every target on every distribution; of several, the one with fewer bytes."""
    ok = [s for s in QUANT_SCHEMES if all(d[s]["dl_met"] and d[s]["cos_met"] for d in fid.values())
          and nbytes["rows"][s]["features_met"] and nbytes["rows"][s]["frame_met"]]
    return min(ok, key=lambda s: nbytes["rows"][s]["features"]) if ok else None


def fidelity_markdown(fid: dict, picked: str | None) -> str:
    lines = [f"| distribution | scheme | L_align (orig) | \\|dL_align\\| (< {DL_TARGET:g}) | token cos mean | "
             f"token cos worst (>= {COS_TARGET}) | ordinary channels cos mean / worst | targets |",
             "|---|---|---:|---:|---:|---:|---:|---|"]
    for name, d in fid.items():
        for scheme in QUANT_SCHEMES:
            r = d[scheme]
            ordinary = (f"{r['ordinary_cos_mean']:.5f} / {r['ordinary_cos_worst']:.5f}"
                        if "ordinary_cos_mean" in r else "-")
            met = "met" if r["dl_met"] and r["cos_met"] else "not met: " + ", ".join(
                k for k, v in (("dL", r["dl_met"]), ("cos", r["cos_met"])) if not v)
            frames = f"{d['frames']} frame{'s' if d['frames'] != 1 else ''}"
            lines.append(f"| {name} ({frames}, {d['tokens']:,} tokens) | `{scheme}` | "
                         f"{d['l_align_original']:.5f} | {r['dl_align']:.2e} | {r['cos_mean']:.6f} | "
                         f"{r['cos_worst']:.5f} | {ordinary} | {met} |")
    lines += ["", f"Scheme the numbers pick: {f'`{picked}`' if picked else 'none (no scheme meets every target)'}."]
    return "\n".join(lines)


# -- main ----------------------------------------------------------------------------------------------------

def device_dequant_ms(device: str, batch: int = 16, repeats: int = 20) -> dict:
    """ms per micro-batch to dequantise int8 codes + scales on ``device`` (latentwam.teacher_features, the
    trainer's path) at the paper's shapes (B = micro_batch_size 16, T = 4, M = 3, S = 512, D = 2048), against
    L_align itself on the same batch; CUDA events on a GPU, mean of ``repeats`` after 3 warm-up runs."""
    from cache import schema
    from latentwam.teacher_features import teacher_features

    g = torch.Generator(device="cpu").manual_seed(0)
    shape = (batch, len(FRAME_OFFSETS), len(CAMERAS), S, D)
    b = {schema.FEATURES: torch.randint(-127, 128, shape, generator=g, dtype=torch.int8).to(device),
         schema.FEATURE_SCALE: torch.rand(shape[:-1], generator=g).to(device),
         schema.FEATURE_CHANNEL_SCALE: torch.rand((*shape[:3], D), generator=g).to(device)}
    pred = torch.randn(shape, generator=g).to(device, torch.bfloat16)
    valid = torch.ones(shape[:2], dtype=torch.bool, device=device)
    out = {"geometry_pred": pred, "geometry_frames": torch.arange(shape[1], device=device)}

    def timed(fn) -> float:
        for _ in range(3):
            fn()
        if device.startswith("cuda"):
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            for _ in range(repeats):
                fn()
            end.record()
            torch.cuda.synchronize()
            return start.elapsed_time(end) / repeats
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        return (time.perf_counter() - t0) / repeats * 1e3

    return {"device": torch.cuda.get_device_name(0) if device.startswith("cuda") else "cpu", "batch": batch,
            "dequant_ms": timed(lambda: teacher_features(b)),
            "align_loss_ms_int8": timed(lambda: alignment_loss(out, b, valid)),
            "align_loss_ms_float16": timed(lambda: alignment_loss(out, {schema.FEATURES: pred.half()}, valid))}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    p.add_argument("--frames", type=int, default=8, help="frames of each feature distribution (default 8)")
    p.add_argument("--feature-dim", type=int, default=D,
                   help="channels of the fidelity features (default 2048; the byte counts always use 2048)")
    p.add_argument("--image-size", default="1920x1080", help="demo world image size WxH (default NAVSIM's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, help="write every table's numbers here")
    p.add_argument("--device-dequant", metavar="DEVICE",
                   help="only the dequantisation cost per micro-batch on DEVICE (cuda: the GPU check)")
    p.add_argument("--dequant-batch", type=int, default=16, help="--device-dequant: micro-batch (paper: 16)")
    p.add_argument("--dequant-repeats", type=int, default=20, help="--device-dequant: timed runs")
    args = p.parse_args(argv)
    if args.frames < 1 or args.feature_dim < 2:
        p.error("--frames must be >= 1 and --feature-dim >= 2")
    args.image_wh = parse_image_size(p, args.image_size)
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.device_dequant:
        r = device_dequant_ms(args.device_dequant, batch=args.dequant_batch, repeats=args.dequant_repeats)
        print(f"{r['device']}, micro-batch {r['batch']} x 4 frames x 3 x 512 x 2048: "
              f"dequantise {r['dequant_ms']:.2f} ms; "
              f"L_align {r['align_loss_ms_int8']:.2f} ms from int8 (dequantisation included), "
              f"{r['align_loss_ms_float16']:.2f} ms from float16")
        if args.json:
            args.json.write_text(json.dumps(r, indent=2))
        return 0
    started = time.perf_counter()
    res: dict = {"machine": describe_machine(("numpy",)),
                 "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                 "bytes": measure_bytes(args.seed)}
    with tempfile.TemporaryDirectory(prefix="bench_features_") as tmp:
        t0 = time.perf_counter()
        tiny = tiny_teacher_features(Path(tmp), args.frames, args.feature_dim, args.image_wh)
        res["demo_cache_s"] = time.perf_counter() - t0
    fid = {"tiny teacher": fidelity(tiny, None, args.seed)}
    del tiny
    fid["N(0, 1)"] = fidelity(gaussian(args.frames, args.feature_dim, args.seed), None, args.seed)
    x, ordinary = gaussian_outliers(args.frames, args.feature_dim, args.seed)
    fid["N(0, 1) + outliers"] = fidelity(x, ordinary, args.seed)
    del x
    res["fidelity"] = fid
    res["picked"] = pick_scheme(fid, res["bytes"])
    res["total_s"] = time.perf_counter() - started
    print(f"Machine: {res['machine']}\nDate: {res['date']}; total {res['total_s']:.0f} s "
          f"(demo cache {res['demo_cache_s']:.0f} s)\n")
    print("**Bytes**\n\n" + bytes_markdown(res["bytes"]) + "\n")
    print(f"**Fidelity** (D={args.feature_dim}; outliers: {OUTLIER_CHANNEL_FRACTION:.0%} of channels at "
          f"{OUTLIER_CHANNEL_GAIN:g}x, {OUTLIER_TOKENS} tokens per camera at {OUTLIER_TOKEN_GAIN:g}x; student = "
          f"original + noise of {STUDENT_NOISE}x each channel's std)\n\n" + fidelity_markdown(fid, res["picked"]))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
