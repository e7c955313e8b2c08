"""Benchmark of the trainer's data path, and (on a GPU) of the model at the paper's size.

Loader throughput, measured in one run with the real DataLoader settings (``latentwam.dataset.build_loader``:
workers, start method, prefetch, persistent workers, ``__getitems__`` batch reads), on three stores (each also read the DataLoader's way, see below) holding
the same per-sample tensors:

* ``zarr``: the wam-cache built by the real build path (``pipeline.build.run_build``) from the synthetic world
  with the tiny teacher at the real feature size (S = 512, D = 2048, fp16) — frames stored once — read as the
  trainer reads it (workers fill shared batch slots, ``data.shared_batches``); ``zarr-plain-handoff`` is the
  same with the DataLoader's own transfer (each batch copied into fresh shared memory), for comparison;
  ``zarr-images-zstd`` is the same world built with ``--image-codec zstd`` (the crops zstd-compressed);
* ``raw``: the same bytes with no format at all: one flat file per frame (images, then features), a sample
  reads its T frame files with ``readinto`` straight into the same shared slots (the reference the cache must
  approach: target >= 0.8x); ``raw-plain-handoff`` with the DataLoader's own transfer;
* ``gzip-pickle``: NAVSIM's own feature cache layout (its ``CacheOnlyDataset``): one ``gzip.open(compresslevel=1)`` pickle of the
  sample's torch tensors per sample (target: the cache >= 5x faster).

Each store is read ``--epochs`` times, the stores' epochs taken in turn (persistent workers of every store
started first) so that drift of a shared machine falls on all of them alike; "cold" runs first evict the store's files from the page cache with
posix_fadvise(DONTNEED), "warm" runs read them from memory. Reported: samples/s and GB/s of delivered tensor
bytes, and the ratios zarr/raw and zarr/gzip-pickle (of the best and of the median epochs).

Slots table (``--slots-table``, only this part): samples/s of the zarr store's loader against its shared slots per
worker (the fewest that work, one more, prefetch_factor + 2) and the DataLoader's own transfer, epochs in turn.

Checksum table (``--checksum-table``, only this part): the cost of the per-chunk CRC-32C (schema version 2) per
batch. One store built by the real build path, and an unchecked copy of the same data (its image and feature
shards rewritten without the 4-byte chunk checksums, recorded as schema version 1); each read in one process
(ms per batch, warm page cache, best of 5, the two stores in turn) and through the trainer's loader (cold and
warm epochs in turn); reported as ratios checked/unchecked within the run, with the CRC-32C rate alone.

Int8 table (``--int8-table``, only this part): samples/s of the trainer's loader on an int8 store (8-bit codes +
token and channel scales, ``--feature-dtype int8``) against a float16 store of the same world, both built by the
real build path, cold and warm epochs in turn; with the bytes per sample and one-process ms per batch.

Data-wait fraction: a short training run of configs/demo.yaml on the demo cache, from its metrics.jsonl.

GPU (only with CUDA): per-module inference latency of the paper configuration at batch 1 in bf16 (3 warm-up
passes, mean of 10, as paper App. C) and training samples/s per GPU with synthetic inputs of the paper's shapes.

    .venv/bin/python benchmarks/bench_loader.py [--logs 4] [--frames-per-log 40] [--workers 2] [--batch 4]
                                                [--epochs 2] [--train-steps 30] [--json out.json]
                                                [--slots-table] [--checksum-table] [--int8-table]
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import json
import math
import os
import pickle
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _common import build_demo_cache, describe_machine, evict  # noqa: E402
from cache.reader import CacheReader  # noqa: E402
from latentwam.config import DataConfig  # noqa: E402
from latentwam.dataset import CacheDataset, batch_bytes, build_loader  # noqa: E402
from latentwam.sampling import EpochSampler  # noqa: E402
from latentwam.shared_slots import SharedBatchSlots, SlotDataset, SlotPlan, slot_bytes, slots_needed  # noqa: E402

PER_FRAME = ("images", "features")


def machine() -> str:
    return describe_machine(("zarr", "numpy"))


def build_zarr_cache(work: Path, logs: int, frames_per_log: int, feature_dim: int, image_codec: str = "none") -> Path:
    return build_demo_cache(work, logs, frames_per_log, feature_dim, image_codec=image_codec)


def write_raw_and_gzip(cache: Path, work: Path) -> tuple[Path, Path]:
    """The same tensors as flat per-frame files and as NAVSIM-style per-sample gzip-1 pickles."""
    from cache import schema

    reader = CacheReader(cache)
    L = reader.layout
    group = reader._open()["group"]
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
    meta = {"frames": np.asarray(group[schema.SAMPLE_FRAMES][...]).tolist(), "image_shape": [L.num_cameras, *L.crop_hw, 3],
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


# ---------------------------------------------------------------------------------------------- timing


class TimedLoader:
    """One store's loader, built as the trainer builds it, its persistent workers started before any timing."""

    def __init__(self, dataset, store: Path, *, batch: int, cfg: DataConfig, plan: SlotPlan | None = None):
        self.store = store
        self.sampler = EpochSampler(len(dataset), seed=0, epoch_length=(len(dataset) // batch) * batch)
        self.loader = build_loader(dataset, self.sampler, batch_size=batch, cfg=cfg, device=torch.device("cpu"),
                                   plan=plan)
        # One untimed epoch: starts the workers (as a persistent-worker training run has them) and ends with
        # them idle; a partly consumed epoch would leave them prefetching while another store is timed.
        for _ in self.loader:
            pass
        self.epochs = 0

    def epoch(self, cold: bool) -> tuple[float, float]:
        """(samples/s, GB/s) of one epoch; ``cold`` evicts the store from the page cache first."""
        if cold:
            evict(self.store)
        self.epochs += 1
        self.sampler.set_state(self.epochs, 0)
        n = nbytes = 0
        t0 = time.perf_counter()
        for b in self.loader:
            n += int(b["images"].shape[0])
            nbytes += batch_bytes({k: v for k, v in b.items() if k in PER_FRAME})
        dt = time.perf_counter() - t0
        return n / dt, nbytes / dt / 1e9


def time_interleaved(loaders: dict[str, TimedLoader], *, epochs: int, cold: bool) -> dict[str, dict]:
    """Round-robin epochs over the stores (the order rotated each round), so that the machine's drift over
    minutes (+-20% on this shared VM) falls on every store alike; best epoch per store."""
    names = list(loaders)
    results: dict[str, list] = {k: [] for k in names}
    for e in range(epochs):
        for name in names[e % len(names):] + names[: e % len(names)]:
            results[name].append(loaders[name].epoch(cold))
    return {k: {"samples_per_s": max(r)[0], "gb_per_s": max(r)[1],
                "median_samples_per_s": float(np.median([e[0] for e in r])), "epochs": r}
            for k, r in results.items()}


def in_process_ms_per_batch(dataset: SlotDataset, *, batch: int, repeats: int = 3) -> float:
    """One process, no DataLoader: mean ms to read a batch into page-aligned shared slots (as a worker's),
    warm page cache, over one epoch's batches; best of ``repeats``. The CPU a worker spends per batch."""
    slots = SharedBatchSlots(dataset.slot_shapes(), batch_size=batch, num_workers=1, slots_per_worker=1)
    out = {k: v[0, 0].numpy() for k, v in slots.arrays.items()}
    order = EpochSampler(len(dataset), seed=0, epoch_length=(len(dataset) // batch) * batch).epoch_indices(0)
    batches = order.reshape(-1, batch)
    dataset.read_batch(batches[0], out)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for items in batches:
            dataset.read_batch(items, out)
        best = min(best, (time.perf_counter() - t0) / len(batches) * 1e3)
    return best


def loader_benchmark(work: Path, cache: Path, cache_zstd: Path, args) -> dict:
    raw, gz = write_raw_and_gzip(cache, work)
    os.sync()  # the 3.5 GB just written must not be flushed to disk during the first cold epochs
    cfg = DataConfig(num_workers=args.workers, prefetch_factor=2, start_method="forkserver", persistent_workers=True)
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


def slots_table_benchmark(cache: Path, args) -> dict:
    """samples/s of the trainer's loader on one store against its shared slots per worker: the fewest that work
    (prefetch 1), one more (the configured prefetch 2: what the budget gives when it fits), prefetch_factor + 2
    (the count before the budget: one slot the DataLoader never fills), and the DataLoader's own transfer (the
    fallback when no slots fit). Epochs taken in turn, cold then warm, as ``loader_benchmark``."""
    cfg = DataConfig(num_workers=args.workers, prefetch_factor=2, start_method="forkserver", persistent_workers=True)
    fewest = slots_needed(1, args.workers)
    one = slot_bytes(CacheDataset(str(cache)).slot_shapes(), args.batch)
    rows = {  # name: (slots per worker, prefetch in effect); 0 slots: the DataLoader's own transfer
        f"{fewest} slots (fewest), prefetch 1": (fewest, 1),
        f"{fewest + 1} slots, prefetch 2": (fewest + 1, 2),
        f"{cfg.prefetch_factor + 2} slots (prefetch_factor + 2), prefetch 2": (cfg.prefetch_factor + 2, 2),
        "DataLoader's own transfer, prefetch 2": (0, 2),
    }
    loaders = {}
    for name, (n, prefetch) in rows.items():
        c = cfg if n else dataclasses.replace(cfg, shared_batches=False)
        plan = SlotPlan(n, prefetch, share_bytes=math.inf, min_bytes=0) if n else None
        loaders[name] = TimedLoader(CacheDataset(str(cache)), cache, batch=args.batch, cfg=c, plan=plan)
    out: dict = {"micro_batch_bytes": one, "workers": args.workers, "batch": args.batch,
                 "rows": {name: {"slots_per_worker": n, "prefetch_factor": p, "shm_bytes": n * args.workers * one}
                          for name, (n, p) in rows.items()}}
    for mode in ("cold", "warm"):
        out[mode] = time_interleaved(loaders, epochs=args.epochs, cold=mode == "cold")
    return out


def print_slots_table(r: dict) -> None:
    print(f"| slots per worker ({r['workers']} workers, batch {r['batch']}) | /dev/shm per rank | cold samples/s "
          f"| warm samples/s |\n|---|---|---|---|")
    for name, row in r["rows"].items():
        cold, warm = r["cold"][name], r["warm"][name]
        shm = f"{row['shm_bytes'] / 1e6:.0f} MB" if row["slots_per_worker"] else "(per batch)"
        print(f"| {name} | {shm} | {cold['samples_per_s']:.1f} ({cold['median_samples_per_s']:.1f}) "
              f"| {warm['samples_per_s']:.1f} ({warm['median_samples_per_s']:.1f}) |")


def data_wait_benchmark(work: Path, steps: int) -> dict:
    """A demo-config training run (the demo world's cache at feature size 64), data-wait from metrics.jsonl."""
    from latentwam.config import load_experiment
    from latentwam.train import run

    cache = build_zarr_cache(work / "demo", logs=3, frames_per_log=30, feature_dim=64)
    exp = load_experiment(REPO / "configs/demo.yaml", [f"train.max_steps={steps}", "train.checkpoint_every=100000"])
    run(exp, cache, work / "demo_run", progress=False)
    recs = [json.loads(x) for x in (work / "demo_run" / "metrics.jsonl").read_text().splitlines()]
    steps_recs = [r for r in recs if "data_wait_frac" in r][1:]  # step 1 includes the workers' first batch
    waits = np.array([r["data_wait_frac"] for r in steps_recs])
    return {"steps": len(steps_recs), "data_wait_frac_mean": float(waits.mean()),
            "data_wait_frac_p90": float(np.percentile(waits, 90)),
            "samples_per_s": float(np.mean([r["samples_per_s"] for r in steps_recs])),
            "workers": exp.data.num_workers, "global_batch": exp.train.global_batch_size}


def unchecked_copy(cache: Path, dst: Path) -> Path:
    """A copy of ``cache`` whose image and feature shards hold the same chunks without their CRC-32C trailers
    (index rebuilt, codecs without ``crc32c``, schema version 1): the store a version-1 build of the same data
    would read like, per batch."""
    from cache import schema
    from cache._ranges import CRC_NBYTES, encode_shard_index, parse_shard_index, shard_index_nbytes

    shutil.copytree(cache, dst)
    layout = CacheReader(dst).layout
    P, n = layout.frames_per_shard, shard_index_nbytes(layout.frames_per_shard)
    for name in PER_FRAME:
        meta_path = dst / name / "zarr.json"
        meta = json.loads(meta_path.read_text())
        inner = meta["codecs"][0]["configuration"]
        inner["codecs"] = [c for c in inner["codecs"] if c["name"] != "crc32c"]
        meta_path.write_text(json.dumps(meta))
        for k in range(layout.num_shards):
            f = dst / schema.shard_chunk_key(schema.array_specs(layout)[name], k)
            data = f.read_bytes()
            index = parse_shard_index(data[-n:], P, k, str(f))
            chunks, entries, off = [], np.full((P, 2), 2**64 - 1, np.uint64), 0
            for j, (o, nb) in enumerate(index):
                if int(o) == 2**64 - 1:
                    continue
                chunks.append(data[int(o) : int(o) + int(nb) - CRC_NBYTES])
                entries[j] = off, len(chunks[-1])
                off += len(chunks[-1])
            f.write_bytes(b"".join(chunks) + encode_shard_index(entries))
    root = json.loads((dst / "zarr.json").read_text())
    root["attributes"][schema.ATTR_SCHEMA_VERSION] = 1
    for name in PER_FRAME:  # the consolidated copy of the arrays' metadata, which the reader opens from
        root["consolidated_metadata"]["metadata"][name] = json.loads((dst / name / "zarr.json").read_text())
    (dst / "zarr.json").write_text(json.dumps(root))
    return dst


def crc_gb_per_s(nbytes: int = 256 << 20, repeats: int = 5) -> dict[str, float]:
    """CRC-32C rate on one core over a buffer larger than the CPU's caches (best of ``repeats``; a buffer that
    fits the cache would measure the cache): the cache's (cache.checksum) and google_crc32c's (zarr's codec),
    with a memcpy of the same bytes for scale."""
    import google_crc32c

    from cache.checksum import crc32c

    buf = np.random.default_rng(0).integers(0, 255, nbytes, np.uint8)
    dst = np.empty_like(buf)
    fns = {"cache.checksum": lambda: crc32c(buf.data), "google_crc32c": lambda: google_crc32c.value(buf.data),
           "memcpy": lambda: np.copyto(dst, buf)}
    out = {}
    for name, fn in fns.items():
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - t0)
        out[name] = nbytes / best / 1e9
    return out


def checksum_benchmark(work: Path, args) -> dict:
    """Per-batch cost of the chunk checksums: checked vs unchecked copy of one store, in turn, as ratios."""
    checked = build_zarr_cache(work / "checked", args.logs, args.frames_per_log, args.feature_dim)
    unchecked = unchecked_copy(checked, work / "unchecked.zarr")
    assert CacheReader(checked).chunk_checksums and not CacheReader(unchecked).chunk_checksums
    stores = {"checked": checked, "unchecked": unchecked}
    sets = {k: CacheDataset(str(v)) for k, v in stores.items()}
    sets["checked"].read_batch(np.arange(args.batch), None)  # opened: the shard indexes are read once per process
    a, b = (sets[k].read_batch(np.arange(args.batch), None) for k in stores)
    assert all(np.array_equal(a[k], b[k]) for k in PER_FRAME), "the two stores must hold the same data"
    out: dict = {"crc32c_gb_per_s": crc_gb_per_s(), "num_samples": len(sets["checked"]),
                 "micro_batch_bytes": slot_bytes(sets["checked"].slot_shapes(), args.batch),
                 **time_two_stores(stores, sets, args, ("checked", "unchecked"))}
    out["in_process_ratio_checked_vs_unchecked"] = (out["in_process_ms_per_batch"]["checked"]
                                                    / out["in_process_ms_per_batch"]["unchecked"])
    return out


def time_two_stores(stores: dict[str, Path], sets: dict[str, CacheDataset], args, ratio: tuple[str, str]) -> dict:
    """Two stores read in turn: one-process ms per warm batch (best of 5 rounds), then the trainer's loader,
    cold and warm epochs interleaved, with samples/s ratios ``ratio[0] / ratio[1]`` (best and median)."""
    a, b = ratio
    ms: dict[str, list[float]] = {k: [] for k in stores}
    for _ in range(5):  # in turn, so drift of a shared machine falls on both alike
        for k in stores:
            ms[k].append(in_process_ms_per_batch(sets[k], batch=args.batch, repeats=1))
    out: dict = {"in_process_ms_per_batch": {k: min(v) for k, v in ms.items()}}
    cfg = DataConfig(num_workers=args.workers, prefetch_factor=2, start_method="forkserver", persistent_workers=True)
    loaders = {k: TimedLoader(CacheDataset(str(v)), v, batch=args.batch, cfg=cfg) for k, v in stores.items()}
    for mode in ("cold", "warm"):
        r = out[mode] = time_interleaved(loaders, epochs=args.epochs, cold=mode == "cold")
        r[f"ratio_{a}_vs_{b}"] = r[a]["samples_per_s"] / r[b]["samples_per_s"]
        r[f"median_ratio_{a}_vs_{b}"] = r[a]["median_samples_per_s"] / r[b]["median_samples_per_s"]
    return out


def int8_benchmark(work: Path, args) -> dict:
    """Loader samples/s of an int8 store (token_channel codes + scales) against a float16 store of the same
    world, built by the real build path, epochs in turn; bytes per sample and one-process ms per batch."""
    stores = {dt: build_demo_cache(work / dt, args.logs, args.frames_per_log, args.feature_dim, feature_dtype=dt)
              for dt in ("float16", "int8")}
    sets = {k: CacheDataset(str(v)) for k, v in stores.items()}
    return {"num_samples": len(sets["float16"]),
            "sample_bytes": {k: slot_bytes(s.slot_shapes(), 1) for k, s in sets.items()},
            **time_two_stores(stores, sets, args, ("int8", "float16"))}


def print_int8_table(r: dict) -> None:
    b, ms = r["sample_bytes"], r["in_process_ms_per_batch"]
    print(f"| read | float16 | int8 (token_channel) | int8 / float16 |\n|---|---|---|---|\n"
          f"| bytes per sample (images + feature arrays, 4 frames) | {b['float16'] / 1e6:.2f} MB | "
          f"{b['int8'] / 1e6:.2f} MB | {b['int8'] / b['float16']:.3f} |\n"
          f"| one process, ms per batch (warm) | {ms['float16']:.2f} | {ms['int8']:.2f} | "
          f"{ms['int8'] / ms['float16']:.3f} |")
    print_loader_rows(r, ("float16", "int8"), ("int8", "float16"))


def print_loader_rows(r: dict, columns: tuple[str, str], ratio: tuple[str, str]) -> None:
    """The cold and warm loader rows of a two-store table: samples/s of the stores ``columns`` and the ratio
    ``ratio[0] / ratio[1]`` (as the table's benchmark stored it)."""
    for mode in ("cold", "warm"):
        cells = [f"{r[mode][c]['samples_per_s']:.1f} ({r[mode][c]['median_samples_per_s']:.1f})" for c in columns]
        best, median = r[mode][f"ratio_{ratio[0]}_vs_{ratio[1]}"], r[mode][f"median_ratio_{ratio[0]}_vs_{ratio[1]}"]
        print(f"| loader {mode}, samples/s best (median) | {cells[0]} | {cells[1]} | {best:.3f} ({median:.3f}) |")


def print_checksum_table(r: dict) -> None:
    ms = r["in_process_ms_per_batch"]
    rates = ", ".join(f"{k} {v:.1f} GB/s" for k, v in r["crc32c_gb_per_s"].items())
    print(f"one core: {rates}; micro-batch {r['micro_batch_bytes'] / 1e6:.1f} MB")
    print(f"| read | checked | unchecked | checked / unchecked |\n|---|---|---|---|\n"
          f"| one process, ms per batch (warm) | {ms['checked']:.2f} | {ms['unchecked']:.2f} "
          f"| {r['in_process_ratio_checked_vs_unchecked']:.3f} |")
    print_loader_rows(r, ("checked", "unchecked"), ("checked", "unchecked"))


# ---------------------------------------------------------------------------------------------- GPU


def gpu_benchmark(train_batch: int, train_steps: int, *, config: Path = REPO / "configs/paper.yaml",
                  device: str = "cuda") -> dict:
    """Paper configuration on CUDA: per-module latency (batch 1, bf16) and training samples/s per GPU.
    (``device="cpu"`` with the demo config runs the same code as a smoke test; its numbers mean nothing.)"""
    from latentwam.config import load_experiment
    from latentwam.model import build_model

    exp = load_experiment(config)
    dev = torch.device(device)
    torch.manual_seed(0)
    model = build_model(exp.model).to(dev)
    res: dict = {"device": torch.cuda.get_device_name(0) if dev.type == "cuda" else "cpu", "config": str(config)}
    res.update(_plan_latency(model, exp, dev))
    res.update(_train_throughput(model, exp, dev, train_batch, train_steps))
    return res


def _random_batch(exp, dev: torch.device, b: int) -> dict:
    """A training batch of ``b`` random samples shaped as ``exp``'s model expects."""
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


def _timed_ms(fn, dev: torch.device, warmup: int = 3, reps: int = 10) -> float:
    """Mean milliseconds per call after ``warmup`` calls (paper App. C: 3 warm-up, mean of 10)."""
    for _ in range(warmup):
        fn()
    _sync(dev)
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    _sync(dev)
    return (time.perf_counter() - t0) / reps * 1e3


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize()


def _reset_peak_memory(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()


def _peak_memory_gb(dev: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated() / 1e9 if dev.type == "cuda" else None


def _plan_latency(model, exp, dev: torch.device) -> dict:
    """Batch-1 bf16 latency of the encoder, the trajectory decoder and the whole plan, in eval mode."""
    model.eval()
    b1 = _random_batch(exp, dev, 1)
    cur = exp.model.current_index
    res = {}
    with torch.no_grad(), torch.autocast(dev.type, dtype=torch.bfloat16):
        res["encoder_ms"] = _timed_ms(lambda: model.encoder(b1["images"][:, cur]), dev)
        e = model.encoder(b1["images"][:, cur])
        world = model._world_status(e, b1["ego_status"][:, cur : cur + 1], model.ego_encoder)[:, 0]
        res["trajectory_decoder_ms"] = _timed_ms(lambda: model.trajectory_decoder(world, b1["command"]), dev)
        _reset_peak_memory(dev)
        res["plan_total_ms"] = _timed_ms(lambda: model.plan(b1), dev)
        res["plan_peak_memory_gb"] = _peak_memory_gb(dev)
    return res


def _train_throughput(model, exp, dev: torch.device, train_batch: int, train_steps: int) -> dict:
    """Training steps (bf16 forward + losses, backward, AdamW, EMA) on one random micro-batch."""
    from latentwam.losses import compute_losses

    model.train()
    opt = torch.optim.AdamW(model.optimizer_param_groups(0.05), lr=2e-4, fused=(dev.type == "cuda") or None)
    bt = _random_batch(exp, dev, train_batch)

    def step():
        with torch.autocast(dev.type, dtype=torch.bfloat16):
            loss = compute_losses(model(bt), bt, exp.loss)["total"]
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        model.update_ema(0.996)

    _reset_peak_memory(dev)
    ms = _timed_ms(step, dev, warmup=3, reps=train_steps)
    return {"train_micro_batch": train_batch, "train_step_ms": ms, "train_samples_per_s": train_batch / ms * 1e3,
            "train_peak_memory_gb": _peak_memory_gb(dev)}


def loader_section(work: Path, args) -> dict:
    """Build the plain and the images-zstd caches, run loader_benchmark on them and print its rows."""
    t0 = time.perf_counter()
    cache = build_zarr_cache(work / "loader", args.logs, args.frames_per_log, args.feature_dim)
    part = {"cache_build_s": time.perf_counter() - t0}
    cache_zstd = build_zarr_cache(work / "loader_zstd", args.logs, args.frames_per_log, args.feature_dim,
                                  image_codec="zstd")
    part["loader"] = loader_benchmark(work / "loader", cache, cache_zstd, args)
    stores_order = ("zarr", "zarr-images-zstd", "zarr-plain-handoff", "raw", "raw-plain-handoff", "gzip-pickle")
    print("one process, ms per batch (warm):", json.dumps(part["loader"]["in_process_ms_per_batch"]))
    for mode in ("cold", "warm"):
        r = part["loader"][mode]
        print(f"[{mode}] " + ", ".join(f"{k} {r[k]['samples_per_s']:.1f} samples/s {r[k]['gb_per_s']:.2f} GB/s"
                                       for k in stores_order)
              + f"; zarr/raw best {r['ratio_zarr_vs_raw']:.2f} median {r['median_ratio_zarr_vs_raw']:.2f} (images zstd "
              f"{r['ratio_zarr_images_zstd_vs_raw']:.2f} / {r['median_ratio_zarr_images_zstd_vs_raw']:.2f}), zarr/gzip-pickle {r['ratio_zarr_vs_gzip_pickle']:.1f}")
    return part


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=int, default=4)
    ap.add_argument("--frames-per-log", type=int, default=40)
    ap.add_argument("--feature-dim", type=int, default=2048)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--train-steps", type=int, default=30, help="demo-config steps for the data-wait fraction")
    ap.add_argument("--gpu-train-batch", type=int, default=16)
    ap.add_argument("--skip-loader", action="store_true")
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--slots-table", action="store_true",
                    help="only samples/s against shared slots per worker and the DataLoader's own transfer")
    ap.add_argument("--checksum-table", action="store_true",
                    help="only the per-batch cost of the chunk checksums: a checked store against an unchecked copy")
    ap.add_argument("--int8-table", action="store_true",
                    help="only loader samples/s of an int8 store against a float16 store of the same world")
    ap.add_argument("--gpu-smoke-on-cpu", action="store_true",
                    help="run the GPU section's code on CPU with the demo config (checks the code; numbers mean nothing)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--work", type=Path, help="scratch directory (default: a temp dir, removed)")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_loader_"))
    work.mkdir(parents=True, exist_ok=True)
    report: dict = {"machine": machine(), "torch_threads": torch.get_num_threads()}
    only_part = args.slots_table or args.checksum_table or args.int8_table  # the sections below are skipped
    try:
        if args.int8_table:
            report["int8_table"] = int8_benchmark(work, args)
            print_int8_table(report["int8_table"])
        elif args.checksum_table:
            report["checksum_table"] = checksum_benchmark(work, args)
            print_checksum_table(report["checksum_table"])
        elif args.slots_table:
            cache = build_zarr_cache(work / "loader", args.logs, args.frames_per_log, args.feature_dim)
            os.sync()
            report["slots_table"] = slots_table_benchmark(cache, args)
            print_slots_table(report["slots_table"])
        elif not args.skip_loader:
            report.update(loader_section(work, args))
        if not args.skip_train and not only_part:
            report["data_wait"] = data_wait_benchmark(work, args.train_steps)
            print(f"demo training: data-wait fraction {report['data_wait']['data_wait_frac_mean']:.3f} (mean), "
                  f"{report['data_wait']['data_wait_frac_p90']:.3f} (p90)")
        if args.gpu_smoke_on_cpu:
            report["gpu_smoke_cpu"] = gpu_benchmark(2, 2, config=REPO / "configs/demo.yaml", device="cpu")
            print("gpu code path on cpu (smoke test):", json.dumps(report["gpu_smoke_cpu"]))
        if torch.cuda.is_available() and not only_part:
            report["gpu"] = gpu_benchmark(args.gpu_train_batch, 10)
            print("gpu:", json.dumps(report["gpu"]))
        elif not only_part:
            report["gpu"] = "not run: CUDA is not available on this machine"
            print("gpu: not run (no CUDA)")
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(report, indent=1))
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
