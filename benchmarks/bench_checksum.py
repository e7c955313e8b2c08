"""Chunk checksums: what the per-chunk CRC-32C (schema version 2) costs a batch read.

One store built by the real build path from the synthetic world (tiny teacher at the real feature size) and an
unchecked copy of the same data (its image and feature shards rewritten without the 4-byte chunk checksums,
recorded as schema version 1; the same batches are read from both). The two are read in turn: one process's ms
per batch (warm page cache, best of 5) and the trainer's loader (cold and warm epochs interleaved); reported as
ratios checked / unchecked within the run, with the CRC-32C rate alone on one core (the cache's crc32c,
google_crc32c, memcpy). docs/benchmarks.md "Chunk checksums".

    .venv/bin/python benchmarks/bench_checksum.py --logs 2 --frames-per-log 30 --epochs 3 [--json out.json]
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _common import (PER_FRAME, build_demo_cache, describe_machine, finish, loader_arguments,
                     print_loader_rows, scratch, time_two_stores)
from cache import schema
from cache.checksum import crc32c
from cache.reader import CacheReader
from cache.shard_format import (CRC_NBYTES, EMPTY_ENTRY, encode_shard_index, parse_shard_index,
                                shard_index_nbytes)
from latentwam.dataset import CacheDataset
from latentwam.shared_slots import slot_bytes


def unchecked_copy(cache: Path, dst: Path) -> Path:
    """A copy of ``cache`` whose image and feature shards hold the same chunks without their CRC-32C trailers
    (index rebuilt, codecs without ``crc32c``, schema version 1): the store a version-1 build of the same data
    would read like, per batch."""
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
            chunks, entries, off = [], np.full((P, 2), EMPTY_ENTRY, np.uint64), 0
            for j, (o, nb) in enumerate(index):
                if int(o) == int(EMPTY_ENTRY):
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
    checked = build_demo_cache(work / "checked", args.logs, args.frames_per_log, args.feature_dim)
    unchecked = unchecked_copy(checked, work / "unchecked.zarr")
    assert CacheReader(checked).chunk_checksums and not CacheReader(unchecked).chunk_checksums
    stores = {"checked": checked, "unchecked": unchecked}
    sets = {k: CacheDataset(str(v)) for k, v in stores.items()}
    sets["checked"].read_batch(np.arange(args.batch), None)  # opened: the shard indexes are read once per process
    a, b = (sets[k].read_batch(np.arange(args.batch), None) for k in stores)
    assert all(np.array_equal(a[k], b[k]) for k in PER_FRAME), "the two stores must hold the same data"
    out: dict = {"crc32c_gb_per_s": crc_gb_per_s(), "num_samples": len(sets["checked"]),
                 "micro_batch_bytes": slot_bytes(sets["checked"].slot_shapes(), args.batch),
                 **time_two_stores(stores, sets, workers=args.workers, batch=args.batch, epochs=args.epochs,
                                   ratio=("checked", "unchecked"))}
    out["in_process_ratio_checked_vs_unchecked"] = (out["in_process_ms_per_batch"]["checked"]
                                                    / out["in_process_ms_per_batch"]["unchecked"])
    return out


def print_checksum_table(r: dict) -> None:
    ms = r["in_process_ms_per_batch"]
    rates = ", ".join(f"{k} {v:.1f} GB/s" for k, v in r["crc32c_gb_per_s"].items())
    print(f"one core: {rates}; micro-batch {r['micro_batch_bytes'] / 1e6:.1f} MB")
    print(f"| read | checked | unchecked | checked / unchecked |\n|---|---|---|---|\n"
          f"| one process, ms per batch (warm) | {ms['checked']:.2f} | {ms['unchecked']:.2f} "
          f"| {r['in_process_ratio_checked_vs_unchecked']:.3f} |")
    print_loader_rows(r, ("checked", "unchecked"), ("checked", "unchecked"))


def main(argv: list[str] | None = None) -> None:
    args = loader_arguments(__doc__).parse_args(argv)
    report: dict = {"machine": describe_machine(("zarr", "numpy")), "torch_threads": torch.get_num_threads()}
    with scratch(args.work, "bench_checksum_") as work:
        report["checksum_table"] = checksum_benchmark(work, args)
        print_checksum_table(report["checksum_table"])
    finish(report, args.json)


if __name__ == "__main__":
    main()
