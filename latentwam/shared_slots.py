"""Shared-memory batch slots (``data.shared_batches``): DataLoader workers read the bulk arrays of a batch
(images, teacher features) straight into preallocated shared-memory slots and hand over only the slot's
number, instead of copying every batch into fresh shared memory.

* ``SharedBatchSlots`` holds the slots, ``SlotDataset`` fills them in a worker, ``SlotLoader`` turns a slot
  number back into tensors (views of the slot) in the reading process and guards against a batch that is still
  held when its slot is reused.
* ``plan_slots`` / ``size_slots`` size the slots within this rank's share of the node's /dev/shm budget;
  ``check_shared_memory`` is the last guard against slots that would not fit.
"""

from __future__ import annotations

import gc
import math
import logging
import os
import weakref
from collections import deque
from dataclasses import dataclass
from typing import Any, Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from cache.errors import CacheError
from wamcore.config import ConfigError

from latentwam.config import DataConfig
from latentwam.errors import LatentWAMError

logger = logging.getLogger(__name__)

SHM_BUDGET_FRACTION = 0.5
"""Share of /dev/shm's size the batch slots of a node's ranks may take when ``data.shm_budget_gb`` is null: the
rest stays for what else passes through /dev/shm (the DataLoader's transfer of the small arrays, NCCL's
intra-node buffers, other processes)."""


class SharedBatchSlots:
    """Preallocated shared-memory batches for the bulk arrays: ``arrays[name]`` is (W, slots, B, ...) for W
    DataLoader workers, created by the main process before the workers start and shared with them (torch
    shared memory: the segment lives as long as a process holds it). Worker w fills its slots in turn;
    ``generation[w, s]`` is the worker-local batch number the slot holds (-1 while it is being written)."""

    def __init__(self, shapes: dict[str, tuple[tuple[int, ...], np.dtype]], *, batch_size: int, num_workers: int,
                 slots_per_worker: int, shm_dir: str = "/dev/shm"):
        self.slots_per_worker = slots_per_worker
        check_shared_memory(num_workers * slots_per_worker * slot_bytes(shapes, batch_size), shm_dir)
        self.arrays = {name: torch.empty((num_workers, slots_per_worker, batch_size, *shape),
                                         dtype=_TORCH_DTYPES[np.dtype(dtype)]).share_memory_()
                       for name, (shape, dtype) in shapes.items()}
        self.generation = torch.full((num_workers, slots_per_worker), -1, dtype=torch.int64).share_memory_()
        _LIVE_SLOTS.add(self)  # counted against this rank's share while it lives (build_loader)

    @property
    def nbytes(self) -> int:
        return sum(a.numel() * a.element_size() for a in self.arrays.values())

    def register_pinned(self) -> bool:
        """Page-lock the slots in place with the CUDA driver (cudaHostRegister), once: host-to-device copies
        from slot views are then asynchronous DMA, with no per-batch pinned copy on the host. False where that
        is not possible (no CUDA, or the driver refuses); the slots stay as they were."""
        if not in_place_pinning_possible():
            return False
        cudart = torch.cuda.cudart()
        done: list[int] = []
        for a in self.arrays.values():
            if int(cudart.cudaHostRegister(a.data_ptr(), a.numel() * a.element_size(), 0)) != 0:
                for ptr in done:
                    cudart.cudaHostUnregister(ptr)
                return False
            done.append(a.data_ptr())
        weakref.finalize(self, _unregister, done)
        return True


def in_place_pinning_possible() -> bool:
    """Whether shared slots can be page-locked in place here (a CUDA build that sees a GPU)."""
    return torch.cuda.is_available() and hasattr(torch.cuda.cudart(), "cudaHostRegister")


def _unregister(ptrs: list[int]) -> None:
    cudart = torch.cuda.cudart()
    for ptr in ptrs:
        cudart.cudaHostUnregister(ptr)


_LIVE_SLOTS: "weakref.WeakSet[SharedBatchSlots]" = weakref.WeakSet()  # this process's slots (e.g. train + val)


def slot_bytes(shapes: dict[str, tuple[tuple[int, ...], np.dtype]], batch_size: int) -> int:
    """Bytes of one slot: a micro-batch of the bulk arrays."""
    return sum(batch_size * int(np.prod(shape)) * np.dtype(dt).itemsize for shape, dt in shapes.values())


def check_shared_memory(nbytes: int, shm_dir: str = "/dev/shm") -> None:
    """Refuse slots that do not fit in shared memory now: tmpfs pages are only claimed when first written, so
    an oversized request would otherwise kill a worker with SIGBUS mid-epoch (a container's default /dev/shm
    is 64 MB). ``build_loader`` sizes its slots within the node's budget first; this is the last guard."""
    free = shm_space(shm_dir)[1]
    if free is not None and nbytes > free:
        raise ConfigError(
            f"shared batch slots need {nbytes / 2**30:.2f} GiB of shared memory but {shm_dir} has "
            f"{free / 2**30:.2f} GiB free; enlarge it (docker: --shm-size), lower data.num_workers / "
            f"data.prefetch_factor / train.micro_batch_size, or set data.shared_batches: false",
            key="data.shared_batches")


def shm_space(shm_dir: str = "/dev/shm") -> tuple[int | None, int | None]:
    """(size, free bytes) of the shared-memory filesystem; (None, None) where there is none (not Linux: torch
    picks its own shared memory, nothing to size against)."""
    try:
        st = os.statvfs(shm_dir)
    except OSError:
        return None, None
    return st.f_blocks * st.f_frsize, st.f_bavail * st.f_frsize


@dataclass(frozen=True)
class SlotPlan:
    """How one loader hands batches over: ``slots_per_worker`` shared slots with the DataLoader's
    ``prefetch_factor`` (0 slots: the DataLoader's own transfer, at the configured prefetch); ``share_bytes``
    is what this rank could give it, ``min_bytes`` what the fewest working slots take."""

    slots_per_worker: int
    prefetch_factor: int
    share_bytes: float
    min_bytes: int


def slots_needed(prefetch_factor: int, num_workers: int, *, pin: bool = False) -> int:
    """Slots per worker that keep a handed-out batch intact until the batch after the next is requested (what
    SlotLoader's guard enforces). The DataLoader asks a worker for its batch k + prefetch_factor when it returns
    that worker's batch k, so the worker writes it while batches k .. k + prefetch_factor - 1 still count:
    prefetch_factor + 1 slots. A single unpinned worker needs one more, for its batch k - 1, which the caller
    may still hold; with several workers the held batch is another worker's, and pinning copies it out first."""
    return prefetch_factor + (2 if num_workers == 1 and not pin else 1)


def plan_slots(budget_bytes: float, *, local_world_size: int, slot_bytes: int, num_workers: int,
               prefetch_factor: int, pin: bool = False, free_bytes: float | None = None,
               held_bytes: int = 0) -> SlotPlan:
    """Slots per worker within this rank's share of a node budget: ``budget / local_world_size`` less the
    slots this process already holds, and at most its share of the free space (every local rank sizes against
    the same free /dev/shm). The configured prefetch's slots when they fit; else the most that fit, at the
    prefetch they allow (down to 1); else none."""
    share = budget_bytes / local_world_size - held_bytes
    if free_bytes is not None:
        share = min(share, free_bytes / local_world_size)
    share = max(share, 0.0)
    full = slots_needed(prefetch_factor, num_workers, pin=pin)
    fewest = slots_needed(1, num_workers, pin=pin)
    per_slot = num_workers * slot_bytes  # one slot on every worker
    fit = full if math.isinf(share) else int(share // per_slot)
    if fit >= full:
        return SlotPlan(full, prefetch_factor, share, fewest * per_slot)
    if fit >= fewest:
        return SlotPlan(fit, prefetch_factor - (full - fit), share, fewest * per_slot)
    return SlotPlan(0, prefetch_factor, share, fewest * per_slot)


def local_world_size() -> int:
    """Ranks on this node (torchrun's LOCAL_WORLD_SIZE; 1 when unset)."""
    raw = os.environ.get("LOCAL_WORLD_SIZE", "1")
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise ConfigError(f"must be a positive integer, got {raw!r}", key="LOCAL_WORLD_SIZE (environment)")
    return n


_TORCH_DTYPES = {np.dtype(np.uint8): torch.uint8, np.dtype(np.int8): torch.int8, np.dtype(np.float16): torch.float16,
                 np.dtype(np.float32): torch.float32, np.dtype(np.bool_): torch.bool}
SLOT_KEY = "_slot"  # (worker, slot, generation) of a batch whose bulk arrays are in SharedBatchSlots
WORKER_ERROR_KEY = "_worker_error"  # the batch of a worker whose read failed: the error, raised by CheckedLoader


class SharedBatchRetainedError(LatentWAMError, RuntimeError):
    """A batch handed out from shared slots was still referenced after its slot had been reused."""


class SlotDataset(Dataset):
    """A map-style dataset whose batches can be read into SharedBatchSlots (``data.shared_batches``).

    Subclasses give ``slot_shapes()`` (the bulk arrays' per-sample shapes) and ``read_batch(items, out)``
    (the batch as a dict of arrays, reading the bulk arrays into ``out[name][:B]`` when ``out`` is given);
    ``__getitems__`` does the rest: in a DataLoader worker with slots it reads into slot (worker, n mod
    slots) and sends only the slot's number; elsewhere it returns ``read_batch(items, None)``."""

    slots: SharedBatchSlots | None = None  # set by build_loader
    _calls = 0  # batches this process has read (a worker's slot counter)

    def slot_shapes(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        raise NotImplementedError

    def read_batch(self, items: np.ndarray, out: dict[str, np.ndarray] | None) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def __getitems__(self, indices: Sequence[int]) -> dict[str, Any]:
        # One batch read per micro-batch; the DataLoader hands the result to `collate` as is.
        items = np.asarray(indices, np.int64)
        info = torch.utils.data.get_worker_info()
        if info is None:
            return self.read_batch(items, None)
        try:
            return self._read_in_worker(items, info.id)
        except (CacheError, OSError) as exc:
            # Sent as the batch, raised as itself in the reading process (CheckedLoader): the DataLoader
            # would re-raise it as a new error whose message is the worker's whole traceback.
            return {WORKER_ERROR_KEY: exc}

    def _read_in_worker(self, items: np.ndarray, worker: int) -> dict[str, np.ndarray]:
        if self.slots is None:
            return self.read_batch(items, None)
        # The DataLoader keeps at most prefetch_factor batches per worker in flight and returns them in
        # order, so with slots_needed(prefetch_factor) slots a batch's slot is rewritten only once the batch
        # after the next has been requested (build_loader sizes them).
        w, n = worker, self._calls
        self._calls = n + 1
        s = n % self.slots.slots_per_worker
        self.slots.generation[w, s] = -1
        dst = {name: a[w, s].numpy() for name, a in self.slots.arrays.items()}
        batch = self.read_batch(items, dst)
        for name in dst:
            del batch[name]
        self.slots.generation[w, s] = n
        batch[SLOT_KEY] = np.array([w, s, n], np.int64)
        return batch

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_calls"] = 0
        return state


def collate(batch: dict[str, Any]) -> dict[str, Any]:
    """numpy batch (from ``__getitems__``) -> tensors, zero-copy; a worker's error passes through as is."""
    if WORKER_ERROR_KEY in batch:
        return batch
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}


class CheckedLoader:
    """A DataLoader with workers whose read errors (a damaged or missing shard: ``CacheError``; ``OSError``)
    are raised in the reading process as the very error the worker hit, with its path, array and frame,
    instead of the DataLoader's re-raise of the worker's traceback text. Iterates like the DataLoader it
    wraps and forwards its attributes."""

    def __init__(self, loader: DataLoader):
        self.loader = loader

    def __len__(self) -> int:
        return len(self.loader)

    def __getattr__(self, name: str) -> Any:  # dataset, sampler, batch_size, num_workers, ...
        if "loader" not in self.__dict__:
            raise AttributeError(name)
        return getattr(self.__dict__["loader"], name)

    def _batches(self) -> Iterator[dict[str, Any]]:
        for batch in self.loader:
            if WORKER_ERROR_KEY in batch:
                raise batch[WORKER_ERROR_KEY]
            yield batch

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return self._batches()



class SlotLoader(CheckedLoader):
    """The DataLoader of a dataset with shared slots: batches arrive with their slot number, and the bulk
    arrays are put back in as views of the slot (zero-copy). With ``pin`` (CUDA) the slots are page-locked in
    place once, so the views are pinned and copy to the GPU asynchronously (``latentwam.prefetch``); where that
    is not possible each batch is copied into pinned memory instead, and its slot is free at once. Iterates
    like the DataLoader it wraps.

    Guard: a batch's slot is rewritten once the batch after the next has been requested (``slots_needed``).
    If a handed-out view is still referenced two batches later (someone kept it, e.g. ``list(loader)``),
    iteration stops with SharedBatchRetainedError instead of letting that data change under its holder
    unnoticed."""

    def __init__(self, loader: DataLoader, slots: SharedBatchSlots, *, pin: bool):
        super().__init__(loader)
        self.slots, self.pin = slots, pin
        self.pinned_in_place = pin and slots.register_pinned()
        if pin and not self.pinned_in_place:
            _warn("shared batch slots could not be page-locked in place (cudaHostRegister): each batch is copied "
                  "into pinned memory on the main thread instead")

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        handed: deque = deque()  # (batch number, weakrefs of its slot views), the last two batches
        for n, batch in enumerate(self._batches()):
            w, s, gen = (int(x) for x in batch.pop(SLOT_KEY))
            assert int(self.slots.generation[w, s]) == gen, (w, s, gen)  # our own invariant (in-order, bounded)
            batch = collate(batch)  # the small arrays came as numpy (pickled by value), see build_loader
            size = int(batch["sample_index"].shape[0])
            views = {name: a[w, s, :size] for name, a in self.slots.arrays.items()}
            if self.pin:  # the small arrays (KB): pinned so that their copies are asynchronous too
                batch = {k: v.pin_memory() for k, v in batch.items()}
            if self.pin and not self.pinned_in_place:
                batch.update({name: v.pin_memory() for name, v in views.items()})
            else:
                batch.update(views)
                while handed and handed[0][0] <= n - 2:
                    old, refs = handed.popleft()
                    if any(r() is not None for r in refs):
                        raise SharedBatchRetainedError(
                            f"batch {old} of this loader is still referenced after batch {n - 1} was returned, "
                            f"but its shared slot is being reused: copy (tensor.clone()) what you keep, or "
                            f"set data.shared_batches: false")
                handed.append((n, [weakref.ref(v) for v in views.values()]))
            del views
            yield batch


def size_slots(dataset: SlotDataset, *, batch_size: int, cfg: DataConfig, pin: bool,
               shm_dir: str = "/dev/shm") -> SlotPlan:
    """The slot plan of a loader of ``dataset`` in this rank's share of ``data.shm_budget_gb``; says so in one
    line on stderr when it lowers the prefetch or falls back to the DataLoader's own transfer."""
    size, free = shm_space(shm_dir)
    if cfg.shm_budget_gb is not None:
        budget, where = cfg.shm_budget_gb * 2**30, f"data.shm_budget_gb {cfg.shm_budget_gb:g} GiB"
    elif size is not None:
        budget, where = SHM_BUDGET_FRACTION * size, f"{SHM_BUDGET_FRACTION:g} x {shm_dir}'s {size / 2**30:.2f} GiB"
    else:
        budget, where = math.inf, "unbounded"
    if _LIVE_SLOTS:
        gc.collect()  # slots of loaders already dropped but still in a reference cycle are not held
    held = sum(s.nbytes for s in _LIVE_SLOTS)
    lws, one = local_world_size(), slot_bytes(dataset.slot_shapes(), batch_size)
    plan = plan_slots(budget, local_world_size=lws, slot_bytes=one, num_workers=cfg.num_workers,
                      prefetch_factor=cfg.prefetch_factor, pin=pin, free_bytes=free, held_bytes=held)
    free_binds = free is not None and free / lws < budget / lws - held
    share = (f"this rank's share is {plan.share_bytes / 2**30:.2f} GiB ({where} / LOCAL_WORLD_SIZE {lws}"
             + (f", less {held / 2**30:.2f} GiB of this process's other loaders" if held else "")
             + (f", capped at its share of {free / 2**30:.2f} GiB free" if free is not None and free_binds else "")
             + ")")
    W, gib = cfg.num_workers, lambda n: f"{n / 2**30:.2f} GiB"
    if plan.slots_per_worker and plan.prefetch_factor < cfg.prefetch_factor:
        _warn(f"data.prefetch_factor lowered from {cfg.prefetch_factor} to {plan.prefetch_factor} for this loader: "
              f"{plan.slots_per_worker} shared batch slots per worker fit, {share}; raise data.shm_budget_gb or "
              f"{shm_dir} (docker: --shm-size) for the configured prefetch")
    elif not plan.slots_per_worker:
        fewest = slots_needed(1, W, pin=pin)
        plain = (cfg.prefetch_factor * W + 1) * one  # batches in flight + the one held, each in /dev/shm too
        short = (f"; the DataLoader's own transfer also keeps ~{gib(plain)} of batches in {shm_dir} "
                 f"(prefetch_factor x num_workers + 1), more than this rank's share of the {gib(free)} free: its "
                 f"workers will fail to allocate them; lower data.num_workers or train.micro_batch_size"
                 if free is not None and plain > free / lws else "")
        _warn(f"data.shared_batches is off for this run (the DataLoader's own transfer instead): shared batch "
              f"slots need at least {gib(plan.min_bytes)} of {shm_dir} per rank ({W} workers x {fewest} slots x "
              f"{one / 1e6:.1f} MB micro-batch) but {share}; raise data.shm_budget_gb or {shm_dir} "
              f"(docker: --shm-size){short}")
    return plan


_WARNED: set[str] = set()


def _warn(message: str) -> None:
    """A warning, once per process (a train and a val loader that fall back alike say it once)."""
    if message not in _WARNED:
        _WARNED.add(message)
        logger.warning(message)


__all__ = [
    "SHM_BUDGET_FRACTION", "SharedBatchRetainedError", "SharedBatchSlots", "SlotDataset", "SlotLoader", "SlotPlan",
    "check_shared_memory", "collate", "in_place_pinning_possible", "local_world_size", "plan_slots", "shm_space",
    "size_slots", "slot_bytes", "slots_needed",
]
