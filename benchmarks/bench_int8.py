"""8-bit features on the data path: samples/s of the trainer's loader on an int8 store (codes + token and
channel scales, ``--feature-dtype int8``, token_channel) against a float16 store of the same world.

Both stores are built by the real build path from the synthetic world with the tiny teacher at the real
feature size; read in turn: one process's ms per batch (warm page cache, best of 5) and the trainer's loader,
cold (page cache evicted) and warm epochs interleaved; reported with the bytes per sample and the ratios
int8 / float16. docs/benchmarks.md "8-bit features" (loader samples/s).

    .venv/bin/python benchmarks/bench_int8.py --logs 2 --frames-per-log 30 --epochs 3 [--json out.json]
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _common import (build_demo_cache, describe_machine, finish, loader_arguments, print_loader_rows,
                     scratch, time_two_stores)
from latentwam.dataset import CacheDataset
from latentwam.shared_slots import slot_bytes


def int8_benchmark(work: Path, args) -> dict:
    """Loader samples/s of an int8 store (token_channel codes + scales) against a float16 store of the same
    world, built by the real build path, epochs in turn; bytes per sample and one-process ms per batch."""
    stores = {dt: build_demo_cache(work / dt, args.logs, args.frames_per_log, args.feature_dim, feature_dtype=dt)
              for dt in ("float16", "int8")}
    sets = {k: CacheDataset(str(v)) for k, v in stores.items()}
    return {"num_samples": len(sets["float16"]),
            "sample_bytes": {k: slot_bytes(s.slot_shapes(), 1) for k, s in sets.items()},
            **time_two_stores(stores, sets, workers=args.workers, batch=args.batch, epochs=args.epochs,
                              ratio=("int8", "float16"))}


def print_int8_table(r: dict) -> None:
    b, ms = r["sample_bytes"], r["in_process_ms_per_batch"]
    print(f"| read | float16 | int8 (token_channel) | int8 / float16 |\n|---|---|---|---|\n"
          f"| bytes per sample (images + feature arrays, 4 frames) | {b['float16'] / 1e6:.2f} MB | "
          f"{b['int8'] / 1e6:.2f} MB | {b['int8'] / b['float16']:.3f} |\n"
          f"| one process, ms per batch (warm) | {ms['float16']:.2f} | {ms['int8']:.2f} | "
          f"{ms['int8'] / ms['float16']:.3f} |")
    print_loader_rows(r, ("float16", "int8"), ("int8", "float16"))


def main(argv: list[str] | None = None) -> None:
    args = loader_arguments(__doc__).parse_args(argv)
    report: dict = {"machine": describe_machine(("zarr", "numpy")), "torch_threads": torch.get_num_threads()}
    with scratch(args.work, "bench_int8_") as work:
        report["int8_table"] = int8_benchmark(work, args)
        print_int8_table(report["int8_table"])
    finish(report, args.json)


if __name__ == "__main__":
    main()
