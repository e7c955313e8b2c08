"""Benchmark of ``wam-cache build`` on the synthetic world with the tiny teacher.

Measures, in one run:

* build throughput (frames/s over the shard-processing phase);
* time per stage: decode and preprocess (summed over the decode workers, and per worker), teacher, write;
* the ratio of the build's wall time to its slowest stage (the stages overlap: target <= 1.15). Each stage
  is also run alone on the same frames after the build (decode+preprocess with the same pool, the teacher
  on the stored crops, the writer into a scratch store), so "slowest stage" is a standalone time, not one
  inflated by sharing the CPU with the other stages;
* storage: bytes per stored frame vs raw, and vs storing each sample's frames separately, as a per-sample
  cache would (dedupe target >= 3.5x at the paper's offsets -3, 0, +4, +8; NAVSIM logs are long, so the
  default world uses 100-frame logs: ~87 samples per log, as navtrain has on average).

    .venv/bin/python benchmarks/bench_build.py [--logs 2] [--frames-per-log 100] [--feature-dim 2048]
                                               [--workers 1] [--device cpu] [--json out.json]

Images are rendered at NAVSIM's 1920x1080 so decode and resize cost what they cost on real data.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cache import schema  # noqa: E402
from cache.summary import describe  # noqa: E402
from cache.reader import CacheReader  # noqa: E402
from cache.writer import CacheWriter, FrameStatus, create_store  # noqa: E402
from pipeline.build import (  # noqa: E402
    BuildConfig, DecodeTask, _Decoder, build_teacher_for, num_patches_for, plan_build, resolve_inputs, run_build,
    run_teacher,
)
from pipeline.demo_world import write_demo_dataset  # noqa: E402
from pipeline.geometry import PreprocessConfig  # noqa: E402

CAMERAS = ("CAM_L0", "CAM_F0", "CAM_R0")


def machine() -> str:
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        kb = int(Path("/proc/meminfo").read_text().split()[1])
        mem = f", {kb / 2**20:.0f} GiB RAM"
    except (OSError, ValueError, IndexError):
        pass
    gpu = f", GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ""
    return (f"{os.cpu_count()} vCPU {cpu}{mem}{gpu}; Python {platform.python_version()}, torch {torch.__version__}, "
            f"torch threads {torch.get_num_threads()}")


def standalone_stages(cfg: BuildConfig, store: Path, work: Path) -> dict[str, float]:
    """Each stage alone over the build's frames: decode+preprocess (same pool), teacher, write."""
    teacher = build_teacher_for(cfg)
    info = teacher.info.to_dict()
    plan = plan_build(cfg, info, num_patches=num_patches_for(info, cfg.preprocess.crop_size), inputs=resolve_inputs(cfg))
    L = plan.cache_plan.layout
    tasks = [DecodeTask(i, f.token, tuple(f.record.cameras[c].data_path for c in L.cameras))
             for i, f in enumerate(plan.frames)]
    t0 = time.perf_counter()
    dec = _Decoder(tasks, plan.sensor_root, cfg.preprocess, cfg.workers,
                   cfg.prefetch_frames or max(2 * cfg.batch_size, 4 * cfg.workers), cfg.mp_context)
    for _ in tasks:
        dec.next()
    dec.close()
    t_decode = time.perf_counter() - t0  # includes starting the pool, as the build does

    g = CacheReader(store)._open()
    images = g["images"][...]
    cp = plan.cache_plan
    t0 = time.perf_counter()
    feats = []
    for k in range(L.num_shards):
        a, b = L.shard_range(k)
        for s0 in range(a, b, cfg.batch_size):
            sel = list(range(s0, min(s0 + cfg.batch_size, b)))
            feats.append(run_teacher(teacher, images[sel], cp.intrinsics[sel], cp.cam2ego[sel]).astype(L.feature_dtype))
    t_teacher = time.perf_counter() - t0
    feats = np.concatenate(feats)

    scratch = work / "scratch.zarr"
    shutil.rmtree(scratch, ignore_errors=True)
    create_store(scratch, cp)
    w = CacheWriter(scratch)
    t0 = time.perf_counter()
    for k in range(L.num_shards):
        a, b = L.shard_range(k)
        w.write_shard(k, images[a:b], feats[a:b], [FrameStatus(True)] * (b - a), check_finite=False)
    t_write = time.perf_counter() - t0
    shutil.rmtree(scratch, ignore_errors=True)
    return {f"decode+preprocess ({cfg.workers} workers)": t_decode, "teacher": t_teacher, "write": t_write}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=int, default=2)
    ap.add_argument("--frames-per-log", type=int, default=100)
    ap.add_argument("--feature-dim", type=int, default=2048)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--frames-per-shard", type=int, default=32)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--workdir", default=None, help="where to put the world and the cache (default: a temp dir)")
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args()

    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench_build_"))
    data = work / "data"
    t0 = time.perf_counter()
    ds = write_demo_dataset(data, num_logs=args.logs, frames_per_log=args.frames_per_log, seed=0,
                            image_cameras=CAMERAS, workers=min(args.logs, os.cpu_count() or 1))
    t_world = time.perf_counter() - t0
    # One scene filter over every log of the world (train + test): NAVSIM windows, stride 1.
    filt = yaml.safe_load((ds.split_dir / "scene_filter" / f"{ds.train_split}.yaml").read_text())
    filt["log_names"] = list(ds.train_logs) + list(ds.test_logs)
    split_file = work / "all_logs.yaml"
    split_file.write_text(yaml.safe_dump(filt))

    out = work / "bench.zarr"
    shutil.rmtree(out, ignore_errors=True)
    cfg = BuildConfig(out=str(out), split_file=str(split_file), data_split=ds.data_split, data_root=str(ds.root),
                      teacher="tiny", teacher_options={"feature_dim": args.feature_dim}, device=args.device,
                      batch_size=args.batch_size, workers=args.workers, frames_per_shard=args.frames_per_shard,
                      preprocess=PreprocessConfig(source_size=ds.image_size), progress=False)
    res = run_build(cfg, log=lambda s: None)
    st = res.stages
    standalone = standalone_stages(cfg, out, work)
    slowest_name, slowest = max(standalone.items(), key=lambda kv: kv[1])

    d = describe(out)
    F, N = d["num_frames"], d["num_samples"]
    arrays = d["arrays"]
    per_frame_names = [n for n in arrays if n not in schema.SAMPLE_PLAN_ARRAYS]
    stored = sum(arrays[n]["bytes_stored"] for n in per_frame_names)
    raw = sum(arrays[n]["bytes_raw"] for n in per_frame_names)
    sample_refs = int((np.asarray(__import__("zarr").open_group(str(out), mode="r")[schema.SAMPLE_FRAMES][...]) >= 0).sum())
    per_sample = stored / F * sample_refs  # each sample storing its own copies of its frames
    results = {
        "machine": machine(),
        "world": {"logs": args.logs, "frames_per_log": args.frames_per_log, "image_size": list(ds.image_size),
                  "cameras": list(CAMERAS), "render_s": round(t_world, 1)},
        "config": {"feature_dim": args.feature_dim, "workers": args.workers, "batch_size": args.batch_size,
                   "frames_per_shard": args.frames_per_shard, "device": args.device, "feature_dtype": "float16"},
        "frames": F, "samples": N, "frame_references": sample_refs,
        "frames_per_s": round(res.frames_per_s, 2),
        "process_wall_s": round(res.process_s, 2),
        "stage_s_standalone": {k: round(v, 2) for k, v in standalone.items()},
        "stage_s_in_build": {"decode_summed": round(st["decode_s"], 2), "preprocess_summed": round(st["preprocess_s"], 2),
                             "decode+preprocess_per_worker": round(st["decode_pool_s"], 2),
                             "teacher": round(st["teacher_s"], 2), "write": round(st["write_s"], 2),
                             "main_waiting_for_decode": round(st["wait_decode_s"], 2),
                             "main_waiting_for_writer": round(st["wait_write_s"], 2)},
        "slowest_stage": slowest_name,
        "wall_over_slowest_stage": round(res.process_s / slowest, 3) if slowest > 0 else None,
        "bytes_per_frame_stored": round(stored / F),
        "bytes_per_frame_raw": round(raw / F),
        "stored_over_raw": round(stored / raw, 4),
        "images_stored_over_raw": round(arrays["images"]["bytes_stored"] / arrays["images"]["bytes_raw"], 4),
        "per_sample_storage_over_dedupe": round(per_sample / stored, 3),
    }
    print(json.dumps(results, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    if args.workdir is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
