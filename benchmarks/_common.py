"""Shared by the benchmarks: the machine description for docs/benchmarks.md, the synthetic demo cache, the
command-line options and JSON output of the loader benchmarks (bench_loader, bench_slots, bench_checksum,
bench_int8), and their timing of the trainer's DataLoader (``TimedLoader``, epochs of several stores in turn)."""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import shutil
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

import numpy as np

from cache.sample import CAMERAS

if TYPE_CHECKING:
    from latentwam.config import DataConfig
    from latentwam.shared_slots import SlotDataset, SlotPlan

PER_FRAME = ("images", "features")  # the per-frame arrays a loader benchmark times (their bytes per batch)


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def describe_machine(packages: tuple[str, ...] = ()) -> str:
    """CPUs and model, RAM, GPU, load at the start, Python, torch (+ threads) and the named packages' versions."""
    import torch

    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    gpu = f"GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else "no GPU"
    versions = "".join(f", {p} {importlib.metadata.version(p)}" for p in packages)
    return (f"{os.cpu_count()} CPUs ({cpu_model()}), {mem:.0f} GiB RAM, {gpu}, load average {os.getloadavg()[0]:.1f} "
            f"at the start; Python {platform.python_version()}, torch {torch.__version__} "
            f"({torch.get_num_threads()} threads){versions}")


def parse_image_size(parser, text: str) -> tuple[int, int]:
    """``WxH`` (e.g. 1920x1080) as (width, height); an argparse error naming --image-size otherwise."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        parser.error(f"--image-size must be WxH, got {text!r}")
    return w, h


def build_demo_cache(work: Path, logs: int, frames_per_log: int, feature_dim: int,
                     image_size: tuple[int, int] = (1920, 1080), image_codec: str = "none",
                     feature_dtype: str = "float16", world_workers: int = 2) -> Path:
    """The synthetic world (L0/F0/R0 images only, its logs rendered by ``world_workers`` processes) built into
    ``work/cache.zarr`` by the real build path, with every log in one split, using the tiny teacher at
    ``feature_dim``."""
    import yaml

    from pipeline.build import run_build
    from pipeline.build_config import BuildConfig
    from demoworld.dataset import write_demo_dataset

    ds = write_demo_dataset(work / "data", num_logs=logs, frames_per_log=frames_per_log, seed=0, image_size=image_size,
                            image_cameras=CAMERAS, workers=world_workers)
    split = work / "all_logs.yaml"
    split.write_text(yaml.safe_dump({"num_history_frames": 4, "num_future_frames": 10, "frame_interval": 1,
                                     "has_route": True, "log_names": ds.train_logs + ds.test_logs}))
    out = work / "cache.zarr"
    run_build(BuildConfig(out=str(out), split_file=str(split), data_split=ds.data_split, data_root=str(ds.root),
                          teacher="tiny", teacher_options={"feature_dim": feature_dim}, workers=1,
                          image_codec=image_codec, feature_dtype=feature_dtype,
                          preprocess=ds.preprocess_config(), progress=False))
    return out


def evict(path: Path) -> None:
    """Drop a store's files (or one file) from the page cache: clean pages only, no root needed."""
    files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
    for p in files:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


# ---------------------------------------------------------------------------------------------- loader benchmarks


def loader_arguments(description: str) -> argparse.ArgumentParser:
    """The options every loader benchmark has: the synthetic world's size, the loader's settings, the epochs
    timed per store and page-cache state, ``--json`` and ``--work``."""
    ap = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=int, default=4, help="logs of the synthetic world")
    ap.add_argument("--frames-per-log", type=int, default=40)
    ap.add_argument("--feature-dim", type=int, default=2048, help="the tiny teacher's D (the paper's: 2048)")
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers")
    ap.add_argument("--batch", type=int, default=4, help="samples per batch")
    ap.add_argument("--epochs", type=int, default=2, help="timed epochs per store and page-cache state")
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--work", type=Path, help="scratch directory, kept (default: a temporary one, removed)")
    return ap


@contextmanager
def scratch(work: Path | None, prefix: str) -> Iterator[Path]:
    """``work`` (created, kept), or a temporary directory removed at the end."""
    path = work or Path(tempfile.mkdtemp(prefix=prefix))
    path.mkdir(parents=True, exist_ok=True)
    try:
        yield path
    finally:
        if work is None:
            shutil.rmtree(path, ignore_errors=True)


def finish(report: dict[str, Any], path: Path | None) -> None:
    """Print the report as JSON and write it to ``path`` (``--json``) when given."""
    print(json.dumps(report, indent=1))
    if path:
        path.write_text(json.dumps(report, indent=1))


def trainer_loader_config(workers: int) -> DataConfig:
    """The trainer's loader settings the benchmarks time: forkserver workers, prefetch 2, persistent workers,
    shared batch slots (``data.shared_batches``, the default)."""
    from latentwam.config import DataConfig

    return DataConfig(num_workers=workers, prefetch_factor=2, start_method="forkserver", persistent_workers=True)


class TimedLoader:
    """One store's loader, built as the trainer builds it, its persistent workers started before any timing."""

    def __init__(self, dataset, store: Path, *, batch: int, cfg: DataConfig, plan: SlotPlan | None = None):
        import torch

        from latentwam.dataset import build_loader
        from latentwam.sampling import EpochSampler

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
        from latentwam.dataset import batch_bytes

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
    from latentwam.sampling import EpochSampler
    from latentwam.shared_slots import SharedBatchSlots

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


def time_two_stores(stores: dict[str, Path], sets: dict[str, Any], *, workers: int, batch: int, epochs: int,
                    ratio: tuple[str, str]) -> dict:
    """Two stores read in turn: one-process ms per warm batch (best of 5 rounds), then the trainer's loader,
    cold and warm epochs interleaved, with samples/s ratios ``ratio[0] / ratio[1]`` (best and median)."""
    from latentwam.dataset import CacheDataset

    a, b = ratio
    ms: dict[str, list[float]] = {k: [] for k in stores}
    for _ in range(5):  # in turn, so drift of a shared machine falls on both alike
        for k in stores:
            ms[k].append(in_process_ms_per_batch(sets[k], batch=batch, repeats=1))
    out: dict = {"in_process_ms_per_batch": {k: min(v) for k, v in ms.items()}}
    cfg = trainer_loader_config(workers)
    loaders = {k: TimedLoader(CacheDataset(str(v)), v, batch=batch, cfg=cfg) for k, v in stores.items()}
    for mode in ("cold", "warm"):
        r = out[mode] = time_interleaved(loaders, epochs=epochs, cold=mode == "cold")
        r[f"ratio_{a}_vs_{b}"] = r[a]["samples_per_s"] / r[b]["samples_per_s"]
        r[f"median_ratio_{a}_vs_{b}"] = r[a]["median_samples_per_s"] / r[b]["median_samples_per_s"]
    return out


def print_loader_rows(r: dict, columns: tuple[str, str], ratio: tuple[str, str]) -> None:
    """The cold and warm loader rows of a two-store table: samples/s of the stores ``columns`` and the ratio
    ``ratio[0] / ratio[1]`` (as ``time_two_stores`` stored it)."""
    for mode in ("cold", "warm"):
        cells = [f"{r[mode][c]['samples_per_s']:.1f} ({r[mode][c]['median_samples_per_s']:.1f})" for c in columns]
        best, median = r[mode][f"ratio_{ratio[0]}_vs_{ratio[1]}"], r[mode][f"median_ratio_{ratio[0]}_vs_{ratio[1]}"]
        print(f"| loader {mode}, samples/s best (median) | {cells[0]} | {cells[1]} | {best:.3f} ({median:.3f}) |")
