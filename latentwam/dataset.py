"""Streaming a wam-cache into the trainer: the map-style dataset and its DataLoader.

``CacheDataset`` keeps only the store path and its sample subset; the ``CacheReader`` is opened lazily in the
process that reads (a spawn/forkserver DataLoader worker, or the main process), never pickled.
``__getitems__`` reads a whole micro-batch with one ``get_batch`` call, so the reader can fetch all frames of
the batch with few storage calls. ``build_loader`` gives the DataLoader the configured workers, start method,
pinning and prefetch, and the shared batch slots of ``latentwam.shared_slots`` when they fit.
"""

from __future__ import annotations

import functools
import multiprocessing
import os
from typing import Any, Callable, Sequence, cast

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from cache.reader import CacheReader, feature_batch_shapes

from latentwam.config import DataConfig
from latentwam.shared_slots import (CheckedLoader, SharedBatchSlots, SlotDataset, SlotLoader, SlotPlan, collate,
                                    in_place_pinning_possible, size_slots)
from wamcore.processes import die_with_parent


class CacheDataset(SlotDataset):
    """Samples ``indices`` of the cache at ``path``, as dicts of numpy arrays (docs/design.md "Reader")."""

    def __init__(self, path: str, indices: Sequence[int] | np.ndarray | None = None, *, features: bool = True):
        self.path = str(path)
        self.features = features
        self._reader: CacheReader | None = None  # opened lazily in the reading process
        if indices is None:
            indices = np.arange(len(self.reader), dtype=np.int64)
        self.indices = np.asarray(indices, np.int64)

    @property
    def reader(self) -> CacheReader:
        reader = getattr(self, "_reader", None)
        if reader is None:
            # features=False (geometry off) never touches the 2048-d feature array, the bulk of the bytes.
            reader = self._reader = CacheReader(self.path, features=self.features)
        return reader

    def slot_shapes(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        L = self.reader.layout
        shapes: dict[str, tuple[tuple[int, ...], np.dtype]] = {
            "images": ((L.num_offsets, L.num_cameras, *L.crop_hw, 3), np.dtype(np.uint8))}
        if self.features:  # an int8 store's scales too: they travel with the codes (cache.reader)
            shapes.update({name: ((L.num_offsets, *shape), dtype)
                           for name, (shape, dtype) in feature_batch_shapes(L).items()})
        return shapes

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        return self.reader[int(self.indices[i])]

    def read_batch(self, items: np.ndarray, out: dict[str, np.ndarray] | None) -> dict[str, np.ndarray]:
        return self.reader.get_batch(self.indices[items], out=out)

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        state["_reader"] = None  # workers open their own reader: open files and zarr's
        # event loop do not survive pickling into another process
        return state


def _worker_init(_worker_id: int, owner_pid: int) -> None:
    """DataLoader worker start: die with the training process (a SIGKILLed run leaves no worker behind)."""
    die_with_parent(owner_pid)


def _as_is(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return batch


FORKSERVER_PRELOAD = ("__main__", "torch")
"""What the forkserver imports once, before it forks any DataLoader worker: Python's default (the main module)
and torch, so that a worker starts without importing torch again (~1.3 s of CPU each on a small VM). torch's
import starts no threads, so forking from the server stays as safe as without it; zarr, whose I/O thread must
never be forked, is not preloaded (each worker opens its own store)."""


def preload_torch_in_forkserver() -> None:
    """Ask for ``FORKSERVER_PRELOAD`` in the forkserver; no effect once this process's forkserver runs (it then
    serves as it was started)."""
    multiprocessing.set_forkserver_preload(list(FORKSERVER_PRELOAD))


def build_loader(dataset: Dataset, sampler: Sampler | Sequence[int] | None, *, batch_size: int, cfg: DataConfig,
                 device: torch.device, seed: int = 0, drop_last: bool = True,
                 plan: SlotPlan | None = None) -> DataLoader | CheckedLoader:
    """The DataLoader with the configured workers, start method, pinning and prefetch; for a SlotDataset
    (CacheDataset) with workers and ``cfg.shared_batches``, wrapped in a SlotLoader with the slots of
    ``size_slots`` (or of ``plan`` when given), else (with workers) in a CheckedLoader, so that a worker's
    read error reaches the caller as itself.

    The loader gets its own generator so that creating an iterator never draws from the global torch RNG
    (the base seed of the workers would otherwise consume it and break bit-exact resume).
    """
    workers = cfg.num_workers
    pin = cfg.pin_memory and device.type == "cuda"
    prefetch = cfg.prefetch_factor
    slots = None
    if isinstance(dataset, SlotDataset):
        dataset.slots = None  # a previous loader's slots are not this one's
        if workers > 0 and cfg.shared_batches:
            if plan is None:
                # Slots page-locked in place hand out views, which the prefetcher reads until its copy has
                # ended: they need the slot count of unpinned views, not of a pinned copy.
                plan = size_slots(dataset, batch_size=batch_size, cfg=cfg, pin=pin and not in_place_pinning_possible())
            if plan.slots_per_worker:
                slots = SharedBatchSlots(dataset.slot_shapes(), batch_size=batch_size, num_workers=workers,
                                         slots_per_worker=plan.slots_per_worker)
                prefetch = plan.prefetch_factor
            dataset.slots = slots
    kwargs: dict[str, Any] = {}
    if workers > 0:
        if cfg.start_method == "forkserver":
            preload_torch_in_forkserver()
        kwargs = dict(multiprocessing_context=cfg.start_method, prefetch_factor=prefetch,
                      persistent_workers=cfg.persistent_workers,
                      worker_init_fn=functools.partial(_worker_init, owner_pid=os.getpid()))
    loader = DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        shuffle=False,
        drop_last=drop_last,
        num_workers=workers,
        # With slots the worker sends the small arrays as numpy, pickled by value with the slot number: as
        # torch tensors each would get a shared-memory segment and a file descriptor of its own (~10 per
        # batch, a cost the trainer's process pays too). SlotLoader makes them tensors (zero-copy).
        # (the DataLoader's annotation says list; with __getitems__ our datasets hand it one batch dict)
        collate_fn=cast(Callable[[list[Any]], Any], collate if slots is None else _as_is),
        pin_memory=pin and slots is None,
        generator=torch.Generator().manual_seed(seed),
        **kwargs,
    )
    if slots is not None:
        return SlotLoader(loader, slots, pin=pin)
    return CheckedLoader(loader) if workers > 0 and isinstance(dataset, SlotDataset) else loader


def batch_bytes(batch: dict[str, torch.Tensor]) -> int:
    return sum(v.numel() * v.element_size() for v in batch.values())


__all__ = ["CacheDataset", "batch_bytes", "build_loader"]
