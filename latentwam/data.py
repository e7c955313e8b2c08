"""Streaming a wam-cache into the trainer: the map-style dataset, the per-rank sampler and the DataLoader.

* ``CacheDataset`` keeps only the store path and its sample subset; the ``CacheReader`` is opened lazily in
  the process that reads (a spawn/forkserver DataLoader worker, or the main process), never pickled.
  ``__getitems__`` reads a whole micro-batch with one ``get_batch`` call, so the reader can fetch all frames
  of the batch with few storage calls (storage.md §5.3).
* ``EpochSampler`` gives each rank a disjoint share of one permutation per epoch (seed + epoch), and can
  start mid-epoch: the trainer saves (epoch, position) in the checkpoint and a resumed run continues with
  exactly the samples the interrupted one would have read next.
* Validation is carved out of the training cache by log, as NAVSIM carves its validation logs out of
  navtrain: listed log names, a NAVSIM split or scene-filter YAML, or a deterministic fraction of the logs.
"""

from __future__ import annotations

import gc
import hashlib
import math
import os
import sys
import weakref
from dataclasses import dataclass
from typing import Any, Iterator, Literal, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from wamcore.config import ConfigError
from wamcore.scene_filter import SceneFilterError, load_scene_filter, resolve_split

DEFAULT_CAMERAS = ("CAM_L0", "CAM_F0", "CAM_R0")


@dataclass
class DataConfig:
    """The ``data:`` section: what the trainer expects of the cache and how it streams it."""

    cameras: tuple[str, ...] = DEFAULT_CAMERAS
    """Camera order the model was built for (paper §4.1: left, front, right); the cache must match."""
    resize_hw: tuple[int, int] = (256, 455)
    """Resize of the 1080x1920 source before cropping (App. B.1); the cache's preprocessing must match."""
    crop_hw: tuple[int, int] = (224, 448)
    """Centre crop fed to the encoder (App. B.1); must equal model.encoder.image_size_hw."""
    interpolation: str = "area"
    """Resize filter the cache must have been built with (the pipeline's default, cv2 INTER_AREA)."""
    val_logs: tuple[str, ...] = ()
    """Logs held out for validation (e.g. NAVSIM's val_logs). At most one of val_logs, val_split,
    val_scene_filter and val_fraction may be set."""
    val_split: str | None = None
    """NAVSIM split name whose scene filter names the held-out logs, read from the devkit checkout
    ($NAVSIM_DEVKIT_ROOT) as `wam-cache build --split` reads it (see split_by_log)."""
    val_scene_filter: str | None = None
    """Path of a NAVSIM scene-filter YAML naming the held-out logs (see split_by_log)."""
    val_fraction: float = 0.0
    """Fraction of the cache's logs held out, picked by sha256 of the log name."""
    num_workers: int = 4
    """DataLoader worker processes per rank (storage.md §5.5: 4-8 per GPU); 0 reads in the main process."""
    prefetch_factor: int = 2
    """Micro-batches each worker keeps in flight."""
    start_method: Literal["spawn", "forkserver"] = "forkserver"
    """Worker start method; fork is unsafe with zarr's event-loop thread (storage.md §5.1)."""
    pin_memory: bool = True
    """Page-locked host batches for asynchronous copies; only used on CUDA."""
    persistent_workers: bool = True
    """Keep workers (and their open store) across epochs."""
    shared_batches: bool = True
    """Workers read images and features straight into preallocated shared-memory slots and hand over only the
    slot's number, instead of copying every batch into fresh shared memory (the DataLoader's own path: an
    allocation, page faults and a full copy per batch, 1-1.5 GB/s on the benchmark machine). The slots are sized
    within ``shm_budget_gb``; when even the fewest that work do not fit, this run uses the DataLoader's own
    transfer (one warning line). On CPU a batch's arrays are reused after the next batch has been returned:
    keep copies of what you keep."""
    shm_budget_gb: float | None = None
    """GiB of /dev/shm the shared batch slots of all ranks on this node may take together, split evenly between
    the node's LOCAL_WORLD_SIZE ranks (torchrun sets it; 1 otherwise); null: SHM_BUDGET_FRACTION of /dev/shm's
    size. Per worker a rank takes prefetch_factor + 1 micro-batch slots (prefetch_factor + 2 for a single
    unpinned worker) when they fit, fewer with a lower prefetch_factor when not."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"must be in [0, 1), got {self.val_fraction}", key="data.val_fraction")
        for key in ("val_split", "val_scene_filter"):
            if getattr(self, key) == "":
                raise ConfigError("must be null or a non-empty string", key=f"data.{key}")
        held_out = [f"data.{key}" for key, on in (
            ("val_logs", bool(self.val_logs)), ("val_split", self.val_split is not None),
            ("val_scene_filter", self.val_scene_filter is not None), ("val_fraction", self.val_fraction > 0)) if on]
        if len(held_out) > 1:
            raise ConfigError(f"{' and '.join(held_out)} are set together; they are alternative ways to choose "
                              "the validation logs, set at most one", key=held_out[0])
        if self.num_workers < 0:
            raise ConfigError(f"must be >= 0, got {self.num_workers}", key="data.num_workers")
        if self.prefetch_factor < 1:
            raise ConfigError(f"must be >= 1, got {self.prefetch_factor}", key="data.prefetch_factor")
        if self.shm_budget_gb is not None and not self.shm_budget_gb > 0:
            raise ConfigError(f"must be > 0 or null, got {self.shm_budget_gb}", key="data.shm_budget_gb")
        if len(set(self.cameras)) != len(self.cameras) or not self.cameras:
            raise ConfigError(f"must be a non-empty list of distinct cameras, got {list(self.cameras)}",
                              key="data.cameras")
        (rh, rw), (ch, cw) = self.resize_hw, self.crop_hw
        if ch > rh or cw > rw:
            raise ConfigError(f"crop_hw {self.crop_hw} must fit inside resize_hw {self.resize_hw}", key="data.crop_hw")


class CacheMismatchError(ValueError):
    """The cache was built for another model/config; ``fields`` lists (config field, config value, cache value)."""

    def __init__(self, path: str, fields: list[tuple[str, Any, Any]]):
        self.path = path
        self.fields = fields
        lines = "; ".join(f"{name}: config {want!r}, cache {got!r}" for name, want, got in fields)
        super().__init__(
            f"{path}: the cache does not match the config ({lines}); rebuild the cache with matching settings "
            f"or set these config fields to the cache's values")


def _hw(wh: Any) -> list[int] | None:
    """The cache records sizes as (W, H) (pipeline.geometry.PreprocessConfig); the config uses (H, W)."""
    return None if wh is None else [int(wh[1]), int(wh[0])]


def check_cache_compatible(path: str, layout: Any, attrs: dict[str, Any], data: DataConfig, model: Any) -> None:
    """Refuse a cache whose preprocessing, camera order, frame offsets or teacher feature size differ from the
    config; the error names every differing field. ``layout`` is a ``cache.schema.CacheLayout``, ``attrs``
    the store's root attributes, ``model`` a ``ModelConfig``."""
    diffs: list[tuple[str, Any, Any]] = []

    def check(name: str, want: Any, got: Any) -> None:
        if want != got:
            diffs.append((name, want, got))

    check("data.cameras", list(data.cameras), list(layout.cameras))
    check("model.num_cameras", model.num_cameras, len(layout.cameras))
    check("model.world_model.frame_offsets", list(model.world_model.frame_offsets), list(layout.frame_offsets))
    if model.geometry.mode != "off":
        check("model.geometry.teacher_feature_dim", model.geometry.teacher_feature_dim, layout.feature_dim)
    check("model.encoder.image_size_hw", list(model.encoder.image_size_hw), list(layout.crop_hw))
    pre = attrs.get("preprocess") or {}
    check("data.resize_hw", list(data.resize_hw), _hw(pre.get("resize_size_wh")))
    check("data.crop_hw", list(data.crop_hw), _hw(pre.get("crop_size_wh")))
    check("data.interpolation", data.interpolation, pre.get("interpolation"))
    if diffs:
        raise CacheMismatchError(str(path), diffs)


def check_config_consistent(data: DataConfig, model: Any) -> None:
    """Cross-section checks of the config itself, before any cache is opened."""
    if tuple(data.crop_hw) != tuple(model.encoder.image_size_hw):
        raise ConfigError(f"data.crop_hw {list(data.crop_hw)} differs from model.encoder.image_size_hw "
                          f"{list(model.encoder.image_size_hw)}; set both to the crop the cache holds",
                          key="data.crop_hw")
    if len(data.cameras) != model.num_cameras:
        raise ConfigError(f"data.cameras lists {len(data.cameras)} cameras but model.num_cameras is "
                          f"{model.num_cameras}; make them agree", key="model.num_cameras")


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


_TORCH_DTYPES = {np.dtype(np.uint8): torch.uint8, np.dtype(np.float16): torch.float16,
                 np.dtype(np.float32): torch.float32, np.dtype(np.bool_): torch.bool}
SLOT_KEY = "_slot"  # (worker, slot, generation) of a batch whose bulk arrays are in SharedBatchSlots


class SharedBatchRetainedError(RuntimeError):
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

    def __getitems__(self, items: Sequence[int]) -> dict[str, np.ndarray]:
        # One batch read per micro-batch; the DataLoader hands the result to `collate` as is.
        items = np.asarray(items, np.int64)
        info = torch.utils.data.get_worker_info()
        if self.slots is None or info is None:
            return self.read_batch(items, None)
        # The DataLoader keeps at most prefetch_factor batches per worker in flight and returns them in
        # order, so with slots_needed(prefetch_factor) slots a batch's slot is rewritten only once the batch
        # after the next has been requested (build_loader sizes them).
        w, n = info.id, self._calls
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


class CacheDataset(SlotDataset):
    """Samples ``indices`` of the cache at ``path``, as dicts of numpy arrays (docs/design.md "Reader")."""

    def __init__(self, path: str, indices: Sequence[int] | np.ndarray | None = None, *, features: bool = True):
        self.path = str(path)
        self.features = features
        self._reader = None  # opened lazily in the reading process
        if indices is None:
            indices = np.arange(len(self.reader), dtype=np.int64)
        self.indices = np.asarray(indices, np.int64)

    @property
    def reader(self):
        if getattr(self, "_reader", None) is None:
            from cache.reader import CacheReader

            # features=False (geometry off) never touches the 2048-d feature array, the bulk of the bytes.
            self._reader = CacheReader(self.path, features=self.features)
        return self._reader

    def slot_shapes(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        L = self.reader.layout
        shapes = {"images": ((L.num_offsets, L.num_cameras, *L.crop_hw, 3), np.dtype(np.uint8))}
        if self.features:
            shapes["features"] = ((L.num_offsets, L.num_cameras, L.num_patches, L.feature_dim),
                                  np.dtype(L.feature_dtype))
        return shapes

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        return self.reader[int(self.indices[i])]

    def read_batch(self, items: np.ndarray, out: dict[str, np.ndarray] | None) -> dict[str, np.ndarray]:
        return self.reader.get_batch(self.indices[items], out=out)

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        state["_reader"] = None  # workers open their own reader (storage.md §5.2)
        return state


def collate(batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """numpy batch (from ``__getitems__``) -> tensors, zero-copy."""
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}


class EpochSampler(Sampler[int]):
    """This rank's share of a per-epoch permutation of ``num_samples`` indices, resumable mid-epoch.

    Epoch e draws one permutation with seed (seed, e) (identity when ``shuffle`` is off), cuts it to
    ``epoch_length * world_size`` (every rank gets the same count, so DDP steps stay in lock-step), and
    gives rank r the slice ``[r::world_size]``: the ranks' shares are disjoint. Iteration starts at
    ``position`` (samples of this epoch already consumed by the trainer).
    """

    def __init__(self, num_samples: int, *, rank: int = 0, world_size: int = 1, seed: int = 0,
                 shuffle: bool = True, epoch_length: int | None = None):
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} not in [0, {world_size})")
        per_rank = num_samples // world_size
        if epoch_length is None:
            epoch_length = per_rank
        if epoch_length > per_rank:
            raise ValueError(f"epoch_length {epoch_length} exceeds the {per_rank} samples per rank")
        self.num_samples, self.rank, self.world_size = num_samples, rank, world_size
        self.seed, self.shuffle, self.epoch_length = seed, shuffle, epoch_length
        self.epoch = 0
        self.position = 0

    def epoch_indices(self, epoch: int) -> np.ndarray:
        if self.shuffle:
            order = np.random.default_rng([self.seed, epoch]).permutation(self.num_samples)
        else:
            order = np.arange(self.num_samples)
        return order[: self.epoch_length * self.world_size][self.rank :: self.world_size]

    def set_state(self, epoch: int, position: int) -> None:
        if not 0 <= position <= self.epoch_length:
            raise ValueError(f"sampler position {position} not in [0, {self.epoch_length}]")
        self.epoch, self.position = epoch, position

    def __iter__(self) -> Iterator[int]:
        return iter(self.epoch_indices(self.epoch)[self.position :].tolist())

    def __len__(self) -> int:
        return self.epoch_length - self.position


def split_by_log(logs: Sequence[str], cfg: DataConfig, *, tokens: Sequence[str] | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) sample indices given each sample's log name (and token); validation logs never enter
    training, because neighbouring samples of one log share frames.

    The held-out logs are ``data.val_logs``, a deterministic ``data.val_fraction`` of the logs, or the
    ``log_names`` of the scene filter of ``data.val_split`` / ``data.val_scene_filter``. Of a scene filter
    only ``log_names`` and ``tokens`` are used, as NAVSIM applies them: validation is the samples whose log
    is listed and, if ``tokens`` is listed too, whose token is listed (the other samples of those logs are
    in neither set). A filter that lists tokens but no logs holds out every log holding a listed token and
    validates on exactly the listed tokens. Its windowing fields (frame counts, frame_interval, has_route,
    max_scenes) describe how scenes are cut from logs, which the cache build already did; they are ignored.
    ``tokens`` (the samples' tokens) is needed when the filter lists tokens.
    """
    logs = np.asarray(logs, dtype=object)
    unique = sorted(set(logs.tolist()))
    val_tokens: set[str] | None = None
    if cfg.val_logs:
        val = set(cfg.val_logs) & set(unique)
        if not val:
            raise ConfigError(f"none of the {len(cfg.val_logs)} val_logs is in the cache (its logs: "
                              f"{unique[:5]}{'...' if len(unique) > 5 else ''})", key="data.val_logs")
    elif cfg.val_fraction > 0:
        ranked = sorted(unique, key=lambda s: hashlib.sha256(s.encode()).hexdigest())
        n_val = max(1, round(cfg.val_fraction * len(unique)))
        if n_val >= len(unique):
            raise ConfigError(f"val_fraction {cfg.val_fraction} leaves no training log out of {len(unique)}",
                              key="data.val_fraction")
        val = set(ranked[:n_val])
    elif cfg.val_split is not None or cfg.val_scene_filter is not None:
        val, val_tokens = _held_out_by_filter(logs.tolist(), tokens, cfg)
    else:
        val = set()
    in_val_log = np.array([log in val for log in logs.tolist()], dtype=bool)
    is_val = in_val_log
    if val_tokens is not None:
        is_val = in_val_log & np.array([t in val_tokens for t in tokens], dtype=bool)
    return np.flatnonzero(~in_val_log), np.flatnonzero(is_val)


def _held_out_by_filter(logs: list[str], tokens: Sequence[str] | None, cfg: DataConfig
                        ) -> tuple[set[str], set[str] | None]:
    """(held-out logs, validation tokens or None) of data.val_split / data.val_scene_filter on this cache."""
    key = "data.val_split" if cfg.val_split is not None else "data.val_scene_filter"
    try:
        if cfg.val_split is not None:
            where = f"split {cfg.val_split!r}"
            _, scene_filter = resolve_split(cfg.val_split, hint="or give data.val_scene_filter a scene-filter YAML")
        else:
            where = str(cfg.val_scene_filter)
            scene_filter = load_scene_filter(cfg.val_scene_filter)
    except SceneFilterError as exc:
        raise ConfigError(str(exc), key=key) from exc
    unique = sorted(set(logs))
    shown = f"{unique[:5]}{'...' if len(unique) > 5 else ''}"
    listed_tokens = set(scene_filter.tokens) if scene_filter.tokens else None
    if listed_tokens is not None and tokens is None:
        raise TypeError("split_by_log needs the samples' tokens: the validation scene filter lists tokens")
    if scene_filter.log_names:
        val = set(scene_filter.log_names) & set(unique)
        if not val:
            raise ConfigError(f"{where}: none of its {len(scene_filter.log_names)} log_names is in the cache "
                              f"(its logs: {shown})", key=key)
    elif listed_tokens is not None:
        val = {log for log, token in zip(logs, tokens) if token in listed_tokens}
        if not val:
            raise ConfigError(f"{where}: none of its {len(listed_tokens)} tokens is a sample of the cache", key=key)
    else:
        raise ConfigError(f"{where}: the scene filter lists no log_names and no tokens, so it names no "
                          "validation logs", key=key)
    return val, listed_tokens


def _as_is(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return batch


class SlotLoader:
    """The DataLoader of a dataset with shared slots: batches arrive with their slot number, and the bulk
    arrays are put back in as views of the slot (zero-copy; on CUDA with pinning, a pinned copy, so the
    slot is free at once). Iterates like the DataLoader it wraps.

    Guard: a batch's slot is rewritten once the batch after the next has been requested (``slots_needed``).
    If a handed-out view is still referenced two batches later (someone kept it, e.g. ``list(loader)``),
    iteration stops with SharedBatchRetainedError instead of letting that data change under its holder
    unnoticed."""

    def __init__(self, loader: DataLoader, slots: SharedBatchSlots, *, pin: bool):
        self.loader, self.slots, self.pin = loader, slots, pin

    def __len__(self) -> int:
        return len(self.loader)

    def __getattr__(self, name: str) -> Any:  # dataset, sampler, batch_size, num_workers, ...
        if "loader" not in self.__dict__:
            raise AttributeError(name)
        return getattr(self.__dict__["loader"], name)

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        import weakref
        from collections import deque

        handed: deque = deque()  # (batch number, weakrefs of its slot views), the last two batches
        for n, batch in enumerate(self.loader):
            w, s, gen = (int(x) for x in batch.pop(SLOT_KEY))
            assert int(self.slots.generation[w, s]) == gen, (w, s, gen)  # our own invariant (in-order, bounded)
            batch = collate(batch)  # the small arrays came as numpy (pickled by value), see build_loader
            size = int(batch["sample_index"].shape[0])
            views = {name: a[w, s, :size] for name, a in self.slots.arrays.items()}
            if self.pin:
                batch = {k: v.pin_memory() for k, v in batch.items()}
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
             + (f", capped at its share of {free / 2**30:.2f} GiB free" if free_binds else "") + ")")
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
    """One line on stderr, once per process (a train and a val loader that fall back alike say it once)."""
    if message not in _WARNED:
        _WARNED.add(message)
        print(f"warning: {message}", file=sys.stderr, flush=True)


def build_loader(dataset: Dataset, sampler: Sampler | None, *, batch_size: int, cfg: DataConfig,
                 device: torch.device, seed: int = 0, drop_last: bool = True,
                 plan: SlotPlan | None = None) -> DataLoader | SlotLoader:
    """The DataLoader with the configured workers, start method, pinning and prefetch; for a SlotDataset
    (CacheDataset) with workers and ``cfg.shared_batches``, wrapped in a SlotLoader with the slots of
    ``size_slots`` (or of ``plan`` when given), or the plain DataLoader when none fit.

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
                plan = size_slots(dataset, batch_size=batch_size, cfg=cfg, pin=pin)
            if plan.slots_per_worker:
                slots = SharedBatchSlots(dataset.slot_shapes(), batch_size=batch_size, num_workers=workers,
                                         slots_per_worker=plan.slots_per_worker)
                prefetch = plan.prefetch_factor
            dataset.slots = slots
    kwargs: dict[str, Any] = {}
    if workers > 0:
        kwargs = dict(multiprocessing_context=cfg.start_method, prefetch_factor=prefetch,
                      persistent_workers=cfg.persistent_workers)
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
        collate_fn=collate if slots is None else _as_is,
        pin_memory=pin and slots is None,
        generator=torch.Generator().manual_seed(seed),
        **kwargs,
    )
    return loader if slots is None else SlotLoader(loader, slots, pin=pin)


def batch_bytes(batch: dict[str, torch.Tensor]) -> int:
    return sum(v.numel() * v.element_size() for v in batch.values())


def steps_per_epoch(num_train_samples: int, world_size: int, samples_per_rank_step: int) -> int:
    """Optimiser steps per epoch when each rank consumes ``samples_per_rank_step`` samples per step."""
    return (num_train_samples // world_size) // samples_per_rank_step


__all__ = [
    "DataConfig", "CacheDataset", "EpochSampler", "SHM_BUDGET_FRACTION", "SharedBatchRetainedError",
    "SharedBatchSlots", "SlotDataset", "SlotLoader", "SlotPlan",
    "build_loader", "collate", "plan_slots", "size_slots", "slots_needed", "split_by_log", "steps_per_epoch",
]
