"""Loader throughput: samples/s and GB/s of the trainer's DataLoader on the cache against the same tensors as
raw files and as NAVSIM's gzip-pickle feature cache, plus the data-wait fraction of a short demo training run.

The synthetic world is built by the real build path with the tiny teacher at the real feature size (S = 512,
D = 2048, fp16) twice: ``zarr`` (crops uncompressed, the default) and ``zarr-images-zstd`` (``--image-codec
zstd``). Its tensors are also written as ``raw`` per-frame files (read with ``readinto`` into the same shared
slots: the reference the cache must approach, target >= 0.8x) and as ``gzip-pickle`` per-sample files (NAVSIM's
``CacheOnlyDataset``; target: the cache >= 5x faster); the ``*-plain-handoff`` rows take the DataLoader's own
batch transfer instead of shared slots. Every store's loader (``latentwam.dataset.build_loader``, as the trainer
builds it) runs one untimed epoch, then the stores' epochs are taken in turn, cold (page cache evicted) and
warm. Reported: best and median samples/s, GB/s, the ratios zarr/raw and zarr/gzip-pickle, one process's ms per
batch; then the data-wait fraction of configs/demo.yaml trained ``--train-steps`` steps (0: not run).

    .venv/bin/python benchmarks/bench_loader.py --epochs 6 [--logs 4] [--frames-per-log 40] [--json out.json]
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import os
import pickle
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _common import (PER_FRAME, TimedLoader, build_demo_cache, describe_machine, finish,
                     in_process_ms_per_batch, loader_arguments, scratch, time_interleaved, trainer_loader_config)
from cache import schema
from cache.reader import CacheReader
from latentwam.dataset import CacheDataset
from latentwam.shared_slots import SlotDataset


def write_raw_and_gzip(cache: Path, work: Path) -> tuple[Path, Path]:
    """The same tensors as flat per-frame files and as NAVSIM-style per-sample gzip-1 pickles."""
    reader = CacheReader(cache)
    L = reader.layout
    group = reader.group
    raw = work / "raw"
    raw.mkdir()
    for f in range(L.num_frames):
        with open(raw / f"{f:06d}.bin", "wb") as fh:
            for name in PER_FRAME:
                fh.write(np.ascontiguousarray(group[name][f]).tobytes())
    gz = work / "gzip_pickle"
    gz.mkdir()
    for i in range(len(reader)):
        sample = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in reader[i].items()}
        with gzip.open(gz / f"{i:06d}.gz", "wb", compresslevel=1) as fh:
            pickle.dump(sample, fh)
    meta = {"frames": np.asarray(group[schema.SAMPLE_FRAMES][...]).tolist(),
            "image_shape": [L.num_cameras, *L.crop_hw, 3],
            "feature_shape": [L.num_cameras, L.num_patches, L.feature_dim], "feature_dtype": L.feature_dtype}
    (raw / "meta.json").write_text(json.dumps(meta))
    return raw, gz


class RawFrames(SlotDataset):
    """Reads a sample's T frame files (images + features, raw bytes) with one ``readinto`` per array, into the
    loader's shared slots like the cache (or into fresh arrays); missing frames zero."""

    def __init__(self, root: Path):
        self.root = root
        meta = json.loads((root / "meta.json").read_text())
        self.frames = np.asarray(meta["frames"])
        self.img_shape, self.feat_shape = tuple(meta["image_shape"]), tuple(meta["feature_shape"])
        self.dtype = np.dtype(meta["feature_dtype"])

    def __len__(self) -> int:
        return len(self.frames)

    def slot_shapes(self):
        T = self.frames.shape[1]
        return {"images": ((T, *self.img_shape), np.dtype(np.uint8)), "features": ((T, *self.feat_shape), self.dtype)}

    def read_batch(self, items, out):
        B, T = len(items), self.frames.shape[1]
        out = out or {}
        images = out["images"][:B] if "images" in out else np.empty((B, T, *self.img_shape), np.uint8)
        feats = out["features"][:B] if "features" in out else np.empty((B, T, *self.feat_shape), self.dtype)
        for b, i in enumerate(items):
            for t, f in enumerate(self.frames[i]):
                if f < 0:
                    images[b, t], feats[b, t] = 0, 0
                    continue
                with open(self.root / f"{int(f):06d}.bin", "rb", buffering=0) as fh:
                    fh.readinto(memoryview(images[b, t]).cast("B"))
                    fh.readinto(memoryview(feats[b, t]).cast("B"))
        return {"images": images, "features": feats, "sample_index": np.asarray(items)}


class GzipPickles(torch.utils.data.Dataset):
    """NAVSIM's CacheOnlyDataset access pattern: gunzip + unpickle one file per sample."""

    def __init__(self, root: Path):
        self.files = sorted(root.glob("*.gz"))

    def __len__(self) -> int:
        return len(self.files)

    def __getitems__(self, items):
        samples = []
        for i in items:
            with gzip.open(self.files[i], "rb") as fh:
                samples.append(pickle.load(fh))
        return {k: np.stack([s[k].numpy() for s in samples]) for k in samples[0]}


def loader_benchmark(work: Path, cache: Path, cache_zstd: Path, args) -> dict:
    raw, gz = write_raw_and_gzip(cache, work)
    os.sync()  # the 3.5 GB just written must not be flushed to disk during the first cold epochs
    cfg = trainer_loader_config(args.workers)
    plain = dataclasses.replace(cfg, shared_batches=False)
    stores = {  # name: (dataset, files, loader settings)
        "zarr": (CacheDataset(str(cache)), cache, cfg),  # the trainer's loader (shared batch slots)
        "zarr-images-zstd": (CacheDataset(str(cache_zstd)), cache_zstd, cfg),  # wam-cache build --image-codec zstd
        "zarr-plain-handoff": (CacheDataset(str(cache)), cache, plain),  # the DataLoader's own batch transfer
        "raw": (RawFrames(raw), raw, cfg),  # the same bytes, read into the same slots
        "raw-plain-handoff": (RawFrames(raw), raw, plain),
        "gzip-pickle": (GzipPickles(gz), gz, cfg),
    }
    sizes = {k: sum(p.stat().st_size for p in s.rglob("*") if p.is_file())
             for k, (_, s, _) in stores.items() if not k.endswith("plain-handoff")}
    out = {"store_bytes": sizes, "num_samples": len(stores["zarr"][0])}
    out["in_process_ms_per_batch"] = {name: in_process_ms_per_batch(stores[name][0], batch=args.batch)
                                      for name in ("zarr", "zarr-images-zstd", "raw")}
    loaders = {name: TimedLoader(ds, store, batch=args.batch, cfg=c) for name, (ds, store, c) in stores.items()}
    for mode in ("cold", "warm"):
        out[mode] = time_interleaved(loaders, epochs=args.epochs, cold=mode == "cold")
        r = out[mode]
        out[mode]["ratio_zarr_vs_raw"] = r["zarr"]["samples_per_s"] / r["raw"]["samples_per_s"]
        out[mode]["ratio_zarr_images_zstd_vs_raw"] = r["zarr-images-zstd"]["samples_per_s"] / r["raw"]["samples_per_s"]
        out[mode]["ratio_zarr_vs_gzip_pickle"] = r["zarr"]["samples_per_s"] / r["gzip-pickle"]["samples_per_s"]
        out[mode]["median_ratio_zarr_vs_raw"] = r["zarr"]["median_samples_per_s"] / r["raw"]["median_samples_per_s"]
        out[mode]["median_ratio_zarr_images_zstd_vs_raw"] = (r["zarr-images-zstd"]["median_samples_per_s"]
                                                            / r["raw"]["median_samples_per_s"])
    return out


def data_wait_benchmark(work: Path, steps: int) -> dict:
    """A demo-config training run (the demo world's cache at feature size 64), data-wait from metrics.jsonl."""
    from latentwam.config import load_experiment
    from latentwam.train import run

    cache = build_demo_cache(work / "demo", logs=3, frames_per_log=30, feature_dim=64)
    exp = load_experiment(REPO / "configs/demo.yaml", [f"train.max_steps={steps}", "train.checkpoint_every=100000"])
    run(exp, cache, work / "demo_run", progress=False)
    recs = [json.loads(x) for x in (work / "demo_run" / "metrics.jsonl").read_text().splitlines()]
    steps_recs = [r for r in recs if "data_wait_frac" in r][1:]  # step 1 includes the workers' first batch
    waits = np.array([r["data_wait_frac"] for r in steps_recs])
    return {"steps": len(steps_recs), "data_wait_frac_mean": float(waits.mean()),
            "data_wait_frac_p90": float(np.percentile(waits, 90)),
            "samples_per_s": float(np.mean([r["samples_per_s"] for r in steps_recs])),
            "workers": exp.data.num_workers, "global_batch": exp.train.global_batch_size}


def loader_section(work: Path, args) -> dict:
    """Build the plain and the images-zstd caches, run loader_benchmark on them and print its rows."""
    t0 = time.perf_counter()
    cache = build_demo_cache(work / "loader", args.logs, args.frames_per_log, args.feature_dim)
    part = {"cache_build_s": time.perf_counter() - t0}
    cache_zstd = build_demo_cache(work / "loader_zstd", args.logs, args.frames_per_log, args.feature_dim,
                                  image_codec="zstd")
    part["loader"] = loader_benchmark(work / "loader", cache, cache_zstd, args)
    stores_order = ("zarr", "zarr-images-zstd", "zarr-plain-handoff", "raw", "raw-plain-handoff", "gzip-pickle")
    print("one process, ms per batch (warm):", json.dumps(part["loader"]["in_process_ms_per_batch"]))
    for mode in ("cold", "warm"):
        r = part["loader"][mode]
        print(f"[{mode}] " + ", ".join(f"{k} {r[k]['samples_per_s']:.1f} samples/s {r[k]['gb_per_s']:.2f} GB/s"
                                       for k in stores_order)
              + f"; zarr/raw best {r['ratio_zarr_vs_raw']:.2f} median {r['median_ratio_zarr_vs_raw']:.2f} (images zstd "
              f"{r['ratio_zarr_images_zstd_vs_raw']:.2f} / {r['median_ratio_zarr_images_zstd_vs_raw']:.2f}), "
              f"zarr/gzip-pickle {r['ratio_zarr_vs_gzip_pickle']:.1f}")
    return part


def main(argv: list[str] | None = None) -> None:
    ap = loader_arguments(__doc__)
    ap.add_argument("--train-steps", type=int, default=30,
                    help="steps of the demo training run for the data-wait fraction (0: not run)")
    args = ap.parse_args(argv)
    report: dict = {"machine": describe_machine(("zarr", "numpy")), "torch_threads": torch.get_num_threads()}
    with scratch(args.work, "bench_loader_") as work:
        report.update(loader_section(work, args))
        if args.train_steps > 0:
            report["data_wait"] = data_wait_benchmark(work, args.train_steps)
            print(f"demo training: data-wait fraction {report['data_wait']['data_wait_frac_mean']:.3f} (mean), "
                  f"{report['data_wait']['data_wait_frac_p90']:.3f} (p90)")
    finish(report, args.json)


if __name__ == "__main__":
    main()
