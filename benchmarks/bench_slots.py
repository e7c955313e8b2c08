"""Shared batch slots per worker: samples/s of the trainer's loader on one cache against the shared-memory slots
each worker gets (the ``data.shm_budget_gb`` sizing, docs/design.md "Trainer data path").

One store built by the real build path from the synthetic world (tiny teacher at the real feature size); one
loader per row, each built with its slot count (``SlotPlan``): the fewest that work (prefetch lowered to 1),
one more (the configured prefetch 2: what the budget takes when it fits), prefetch_factor + 2 (the count before
the budget), and the DataLoader's own transfer (the fallback when no slots fit). The rows' epochs are taken in
turn, cold (page cache evicted) then warm; reported: best and median samples/s and /dev/shm per rank.
docs/benchmarks.md "Slots per worker".

    .venv/bin/python benchmarks/bench_slots.py --epochs 6 [--logs 4] [--frames-per-log 40] [--json out.json]
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _common import (TimedLoader, build_demo_cache, describe_machine, finish, loader_arguments, parse_image_size,
                     scratch, time_interleaved, trainer_loader_config)
from latentwam.dataset import CacheDataset
from latentwam.shared_slots import SlotPlan, slot_bytes, slots_needed


def slots_table_benchmark(cache: Path, args) -> dict:
    """samples/s of the trainer's loader on one store against its shared slots per worker: the fewest that work
    (prefetch 1), one more (the configured prefetch 2: what the budget gives when it fits), prefetch_factor + 2
    (the count before the budget: one slot the DataLoader never fills), and the DataLoader's own transfer (the
    fallback when no slots fit). Epochs taken in turn, cold then warm, as bench_loader's."""
    cfg = trainer_loader_config(args.workers)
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


def main(argv: list[str] | None = None) -> None:
    ap = loader_arguments(__doc__)
    ap.add_argument("--image-size", default="1920x1080", help="source images WxH (the crops are 224x448 anyway)")
    args = ap.parse_args(argv)
    image_wh = parse_image_size(ap, args.image_size)
    report: dict = {"machine": describe_machine(("zarr", "numpy")), "torch_threads": torch.get_num_threads()}
    with scratch(args.work, "bench_slots_") as work:
        cache = build_demo_cache(work / "loader", args.logs, args.frames_per_log, args.feature_dim,
                                 image_size=image_wh)
        os.sync()
        report["slots_table"] = slots_table_benchmark(cache, args)
        print_slots_table(report["slots_table"])
    finish(report, args.json)


if __name__ == "__main__":
    main()
