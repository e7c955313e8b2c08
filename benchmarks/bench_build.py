"""Benchmark of ``wam-cache build`` on the synthetic world with the tiny teacher.

Measures, in one run:

* build throughput (frames/s over the shard-processing phase);
* time per stage: decode and preprocess (summed over the decode workers, and per worker), teacher, write;
* the ratio of the build's wall time to its slowest stage (the stages overlap: target <= 1.15). Each stage
  is also run alone on the same frames after the build (decode+preprocess with the same pool, the teacher
  on the stored crops, the writer into a scratch store), so "slowest stage" is a standalone time, not one
  inflated by sharing the CPU with the other stages. ``--repeats`` builds (default 3), each followed by its
  stages alone: the ratio is the best build wall over the best slowest stage (same work varies by +-20%
  between minutes on a shared VM), and each repeat's own ratio is listed beside it;
* storage: bytes per stored frame vs raw, and vs storing each sample's frames separately, as a per-sample
  cache would (dedupe target >= 3.5x at the paper's offsets -3, 0, +4, +8; NAVSIM logs are long, so the
  default world uses 100-frame logs: ~87 samples per log, as navtrain has on average).

    .venv/bin/python benchmarks/bench_build.py [--logs 2] [--frames-per-log 100] [--feature-dim 2048]
                                               [--workers 1] [--device cpu] [--repeats 3] [--json out.json]

Images are rendered at NAVSIM's 1920x1080 so decode and resize cost what they cost on real data.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
import zarr

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import describe_machine
from cache import sample as contract
from cache import schema
from cache.create import create_store
from cache.plan import FrameStatus
from cache.reader import CacheReader
from cache.shard_writer import CacheWriter
from cache.summary import describe
from pipeline.build import run_build
from pipeline.build_config import BuildConfig
from pipeline.build_plan import num_patches_for, plan_build, resolve_inputs
from pipeline.decode import DecodeTask, Decoder
from pipeline.frame_pipeline import build_teacher_for, run_teacher
from demoworld.dataset import write_demo_dataset
from wamcore.device import DeviceError, resolve_device

CAMERAS = contract.CAMERAS


def machine() -> str:
    return describe_machine(("zarr", "numcodecs", "opencv-python-headless"))


def standalone_stages(cfg: BuildConfig, store: Path, work: Path) -> tuple[dict[str, float], dict[str, float]]:
    """Each stage alone over the build's frames: decode+preprocess (same pool), teacher, write."""
    teacher = build_teacher_for(cfg)
    info = teacher.info.to_dict()
    plan = plan_build(cfg, info, num_patches=num_patches_for(info, cfg.preprocess.crop_hw), inputs=resolve_inputs(cfg))
    L = plan.cache_plan.layout
    tasks = [DecodeTask(i, f.token, tuple(f.record.cameras[c].data_path for c in L.cameras))
             for i, f in enumerate(plan.frames)]
    t0 = time.perf_counter()
    dec = Decoder(tasks, plan.sensor_root, cfg.preprocess, cfg.workers,
                   cfg.prefetch_frames or max(4 * cfg.batch_size, 4 * cfg.workers), cfg.mp_context)
    parts = np.zeros(2)
    for _ in tasks:
        d = dec.next()
        parts += (d.decode_s, d.preprocess_s)
    dec.close()
    t_decode = time.perf_counter() - t0  # includes starting the pool, as the build does

    images = zarr.open_group(str(store), mode="r")[schema.IMAGES][...]
    cp = plan.cache_plan
    feats = np.full((L.num_frames, L.num_cameras, L.num_patches, L.feature_dim), np.nan, L.feature_dtype)
    t0 = time.perf_counter()
    for k in range(L.num_shards):  # the build's batches, cast into the storage dtype as the build does
        a, b = L.shard_range(k)
        for s0 in range(a, b, cfg.batch_size):
            s1 = min(s0 + cfg.batch_size, b)
            run_teacher(teacher, images[s0:s1], cp.intrinsics[s0:s1], cp.cam2ego[s0:s1], cfg.device, out=feats[s0:s1])
    t_teacher = time.perf_counter() - t0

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
    split = {"decode_summed_over_workers": float(parts[0]), "preprocess_summed_over_workers": float(parts[1])}
    return {f"decode+preprocess ({cfg.workers} workers)": t_decode, "teacher": t_teacher, "write": t_write}, split


def read_benchmark(store: Path, batch_size: int, batches: int = 12) -> dict:
    """Random training batches through CacheReader.get_batch: samples/s, MB/s delivered, storage calls."""
    r = CacheReader(store)
    rng = np.random.default_rng(0)
    r.get_batch(rng.choice(len(r), batch_size, replace=False))  # open + load the small arrays
    r.storage_reads = 0
    nbytes, t0 = 0, time.perf_counter()
    for _ in range(batches):
        b = r.get_batch(rng.choice(len(r), batch_size, replace=False))
        nbytes += b["features"].nbytes + b["images"].nbytes
    dt = time.perf_counter() - t0
    frames = batches * batch_size * len(r.layout.frame_offsets)
    return {"batch_size": batch_size, "samples_per_s": round(batches * batch_size / dt, 1),
            "MB_per_s_delivered": round(nbytes / dt / 1e6, 1),
            "storage_calls_per_batch": round(r.storage_reads / batches, 1),
            "frame_reads_per_batch_if_per_sample": round(2 * frames / batches, 1)}


def main() -> None:
    args = parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench_build_"))
    t0 = time.perf_counter()
    ds = write_demo_dataset(work / "data", num_logs=args.logs, frames_per_log=args.frames_per_log, seed=0,
                            image_cameras=CAMERAS, workers=min(args.logs, os.cpu_count() or 1))
    t_world = time.perf_counter() - t0
    split_file = write_all_logs_split(ds, work)
    runs = run_repeats(args, ds, split_file, work)
    out = runs[0]["out"]
    for run in runs[1:]:
        shutil.rmtree(run["out"], ignore_errors=True)
    read = read_benchmark(out, args.batch_size)
    counts, sizes = storage_results(out)
    results = {
        "machine": machine(),
        "world": {"logs": args.logs, "frames_per_log": args.frames_per_log, "image_size": list(ds.image_size),
                  "cameras": list(CAMERAS), "render_s": round(t_world, 1)},
        "config": {"feature_dim": args.feature_dim, "workers": args.workers, "batch_size": args.batch_size,
                   "frames_per_shard": args.frames_per_shard, "device": args.device, "feature_dtype": "float16",
                   "image_codec": args.image_codec},
        **counts,
        **timing_results(runs, args.device),
        "read": read,
        **sizes,
    }
    print(json.dumps(results, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    if args.workdir is None:
        shutil.rmtree(work, ignore_errors=True)


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=int, default=2)
    ap.add_argument("--frames-per-log", type=int, default=100)
    ap.add_argument("--feature-dim", type=int, default=2048)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--frames-per-shard", type=int, default=32)
    ap.add_argument("--device", default="cpu", help="teacher device: auto, cpu, cuda or cuda:N")
    ap.add_argument("--image-codec", default="none", choices=("none", "zstd"), help="how the crops are stored")
    ap.add_argument("--workdir", default=None, help="where to put the world and the cache (default: a temp dir)")
    ap.add_argument("--repeats", type=int, default=3, help="builds (each followed by the stages alone)")
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args()
    try:  # the resolved device (auto -> cpu or cuda) is what the numbers and the report are for
        args.device = str(resolve_device(args.device))
    except DeviceError as exc:
        ap.error(str(exc))
    return args


def write_all_logs_split(ds, work: Path) -> Path:
    """One scene filter over every log of the world (train + test): NAVSIM windows, stride 1."""
    filt = yaml.safe_load((ds.split_dir / "scene_filter" / f"{ds.train_split}.yaml").read_text())
    filt["log_names"] = list(ds.train_logs) + list(ds.test_logs)
    split_file = work / "all_logs.yaml"
    split_file.write_text(yaml.safe_dump(filt))
    return split_file


def cpu_s() -> float:
    """CPU seconds of this process and its waited-for children (the decode pool, once it exits)."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def run_repeats(args: argparse.Namespace, ds, split_file: Path, work: Path) -> list[dict]:
    """Each repeat builds a fresh store and then runs each stage alone on its frames."""
    runs = []
    for r in range(args.repeats):
        out = work / f"bench_{r}.zarr"
        shutil.rmtree(out, ignore_errors=True)
        cfg = BuildConfig(out=str(out), split_file=str(split_file), data_split=ds.data_split, data_root=str(ds.root),
                          teacher="tiny", teacher_options={"feature_dim": args.feature_dim}, device=args.device,
                          batch_size=args.batch_size, workers=args.workers, frames_per_shard=args.frames_per_shard,
                          preprocess=ds.preprocess_config(), progress=False,
                          # spawn: the decode workers are our children, so rusage counts them
                          image_codec=args.image_codec, mp_context="spawn")
        c0, l0 = cpu_s(), os.getloadavg()[0]
        res = run_build(cfg)
        build_cpu = cpu_s() - c0  # includes planning (small) besides shard processing
        standalone, standalone_split = standalone_stages(cfg, out, work)
        runs.append({"res": res, "build_cpu": build_cpu, "load": l0, "standalone": standalone,
                     "split": standalone_split, "out": out})
    return runs


def timing_results(runs: list[dict], device: str) -> dict:
    """Build throughput and stage times. On a shared VM the same work varies by +-20% from minute to minute,
    so the headline ratio is best build wall over best slowest stage, each the best of the repeats; every
    repeat's own ratio is reported too."""
    best = min(runs, key=lambda run: run["res"].process_s)
    res, build_cpu, l0 = best["res"], best["build_cpu"], runs[0]["load"]
    st = res.stages
    standalone = {k: min(run["standalone"][k] for run in runs) for k in runs[0]["standalone"]}
    standalone_split = {k: min(run["split"][k] for run in runs) for k in runs[0]["split"]}
    slowest_name, slowest = max(standalone.items(), key=lambda kv: kv[1])
    # With fewer cores than busy stages, the stages cannot all run at full speed at once: the wall time
    # can be no lower than the total standalone work spread over the cores.
    cores = os.cpu_count() or 1
    lower_bound = max(slowest, sum(standalone.values()) / cores) if device == "cpu" else slowest
    per_repeat = [{"process_wall_s": round(run["res"].process_s, 2),
                   "slowest_stage_s": round(max(run["standalone"].values()), 2),
                   "wall_over_slowest_stage": round(run["res"].process_s / max(run["standalone"].values()), 3),
                   "load_average_before": round(run["load"], 2)} for run in runs]
    return {
        "frames_per_s": round(res.frames_per_s, 2),
        "process_wall_s": round(res.process_s, 2),
        "stage_s_standalone": {k: round(v, 2) for k, v in {**standalone, **standalone_split}.items()},
        "stage_s_in_build": {"decode_summed": round(st["decode_s"], 2),
                             "preprocess_summed": round(st["preprocess_s"], 2),
                             "decode+preprocess_per_worker": round(st["decode_pool_s"], 2),
                             "teacher": round(st["teacher_s"], 2), "write": round(st["write_s"], 2),
                             "main_waiting_for_decode": round(st["wait_decode_s"], 2),
                             "main_waiting_for_writer": round(st["wait_write_s"], 2)},
        "slowest_stage": slowest_name,
        "wall_over_slowest_stage": round(res.process_s / slowest, 3) if slowest > 0 else None,
        "repeats": per_repeat,
        "cpu_bound_lower_bound_s": round(lower_bound, 2),
        "wall_over_lower_bound": round(res.process_s / lower_bound, 3) if lower_bound > 0 else None,
        "build_cpu_s": round(build_cpu, 2),
        "build_mean_busy_cores": round(build_cpu / res.wall_s, 2),
        "load_average_before": round(l0, 2),
    }


def storage_results(out: Path) -> tuple[dict, dict]:
    """(frame and sample counts, bytes per stored frame against raw and against storing each sample's frames
    separately)."""
    d = describe(out)
    F = d["num_frames"]
    arrays = d["arrays"]
    per_frame_names = [n for n in arrays if n not in schema.SAMPLE_PLAN_ARRAYS]
    stored = sum(arrays[n]["bytes_stored"] for n in per_frame_names)
    raw = sum(arrays[n]["bytes_raw"] for n in per_frame_names)
    sample_refs = int((zarr.open_group(str(out), mode="r")[schema.SAMPLE_FRAMES][...] >= 0).sum())
    per_sample = stored / F * sample_refs  # each sample storing its own copies of its frames
    counts = {"frames": F, "samples": d["num_samples"], "frame_references": sample_refs}
    return counts, {
        "bytes_per_frame_stored": round(stored / F),
        "bytes_per_frame_raw": round(raw / F),
        "stored_over_raw": round(stored / raw, 4),
        "images_stored_over_raw": round(arrays["images"]["bytes_stored"] / arrays["images"]["bytes_raw"], 4),
        "per_sample_storage_over_dedupe": round(per_sample / stored, 3),
    }


if __name__ == "__main__":
    main()
