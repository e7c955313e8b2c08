"""The experiment config: one YAML in configs/ = one ExperimentConfig of sections. The model and the loss own
their sections' dataclasses (``latentwam.model.config``, ``latentwam.losses``); the trainer's ``data:`` and
``train:`` sections are defined here. Each component receives only its own section.

Recorded configs (a checkpoint's ``config``) may be of an older form; ``migrate_recorded`` brings them to this
one. A user YAML with a retired key gets the usual unknown-key error plus a hint naming what replaced it.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from wamcore.config import ConfigError, apply_overrides, from_dict, load_yaml, to_dict

from latentwam.losses import LossConfig
from latentwam.model.config import ModelConfig


@dataclass
class DataConfig:
    """The ``data:`` section: which logs are held out for validation and how the trainer streams the cache.
    What the cache holds (cameras, resize, crop, filter) is the cache's own record (its layout and
    ``preprocess`` attributes), never re-declared here."""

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
    """DataLoader worker processes per rank (4-8 per GPU is the usual range for
    image-heavy loaders); 0 reads in the main process."""
    prefetch_factor: int = 2
    """Micro-batches each worker keeps in flight."""
    start_method: Literal["spawn", "forkserver"] = "forkserver"
    """Worker start method; fork is unsafe with zarr's event-loop thread (a forked
    child inherits the thread's state but not the thread, and can deadlock)."""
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


@dataclass
class TrainConfig:
    """The ``train:`` section."""

    global_batch_size: int = 512
    """Samples per optimiser step over all ranks (§4.1: total batch 512)."""
    micro_batch_size: int = 16
    """Samples per forward pass per rank (§4.1: 512 over 32 A100s = 16); accumulation fills the rest."""
    epochs: int = 100
    """§4.1: 100 epochs."""
    max_steps: int | None = None
    """Stop after this many optimiser steps; the LR and EMA schedules then span max_steps."""
    pause_after_step: int | None = None
    """End this invocation after this step with a checkpoint, schedules unchanged (e.g. to fit a Slurm time
    slot); ``--resume`` continues exactly. A runtime field: it may change on resume."""
    lr: float = 2e-4
    """Peak learning rate (§4.1: AdamW, 2e-4)."""
    min_lr: float = 1e-6
    """Cosine annealing end value (§4.1: 1e-6)."""
    warmup_fraction: float = 0.1
    """Linear warm-up over the first 10% of the steps (§4.1)."""
    lr_schedule: Literal["paper", "release"] = "paper"
    """paper: warm-up from lr / warmup_steps to lr over ceil(warmup_fraction x steps), then cosine to min_lr at
    the last step (§4.1). release: the public Latent-WAM release's per-step schedule, warm-up from 0.01 x lr
    over int(warmup_fraction x steps) (at least 1), then cosine with period steps - warm-up towards min_lr."""
    weight_decay: float = 0.05
    """AdamW weight decay (§4.1: 0.05)."""
    betas: tuple[float, float] = (0.9, 0.999)
    """AdamW betas; paper silent: PyTorch's defaults."""
    decay_norms_and_biases: bool = False
    """Paper silent; the common practice (DINOv2, timm) exempts biases, norms, tokens and queries from decay."""
    grad_clip: float | None = 1.0
    """Max global gradient norm (None = off); paper silent: 1.0 as in DINOv2 / most ViT recipes."""
    precision: Literal["bf16", "fp32"] = "bf16"
    """§4.1: BF16 mixed precision (autocast; weights and optimiser state stay fp32)."""
    bf16_on_cpu: bool = False
    """Autocast to bf16 on CPU too (slow on most CPUs; off by default)."""
    seed: int = 0
    """Seeds model init (same on every rank) and the data order."""
    device: Literal["auto", "cuda", "cpu"] = "auto"
    """auto = cuda when torch can use a GPU here (each torchrun rank its LOCAL_RANK's GPU), else cpu."""
    checkpoint_every: int = 1000
    """Save every N optimiser steps (and always at the end). A runtime field."""
    keep_checkpoints: int = 3
    """Keep the latest k checkpoints (0 = all). A runtime field."""
    log_every: int = 1
    """Write a metrics line every N steps. A runtime field."""
    val_every: int | None = None
    """Validate on the held-out logs every N steps and at the end (None: only at the end). A runtime field."""
    val_batches: int | None = None
    """Limit validation to this many micro-batches (None: all). A runtime field."""
    find_unused_parameters: bool = False
    """DDP option; needed only by ablations that leave modules without gradient."""
    compile: Literal["auto", "on", "off"] = "auto"
    """torch.compile the repeated ViT block (regional: one compiled block serves the 12 online and 12 EMA
    blocks, so compilation takes about a minute, not one per block) and the loss (fused, so L_align's float32
    LayerNorm and cosine never materialise); auto = on for CUDA, off on the CPU (a short CPU run spends more
    compiling than it saves). A runtime field: it changes rounding, not the maths."""
    compile_backend: str = "inductor"
    """torch.compile backend: inductor generates fused kernels; aot_eager only traces (checks, tests)."""
    fused_optimizer: Literal["auto", "on", "off"] = "auto"
    """AdamW as one fused kernel per step that also skips a step with a non-finite gradient on the device
    (found_inf), so the step needs no host read; auto = on for CUDA. Off: the foreach AdamW, whose non-finite
    check reads the gradient norm on the host once per step (the CPU runs' numbers were measured with it). A
    runtime field: it changes rounding, not the maths."""
    init_from: str | None = None
    """Start a new run from the weights of this checkpoint (a file, or a run directory: its latest), e.g. one
    written by ``wam-train import-released`` to fine-tune the public release's weights. Its recorded model
    config must equal this run's (the differing keys are named); the optimiser, schedules and data order start
    fresh and the EMA target from the loaded weights. A ``--resume`` restores the run's own checkpoint instead."""
    allow_missing_supervision: bool = False
    """Start even when a loss term with non-zero weight has no training sample to be computed on (e.g. L_wm on
    a cache whose future frames have no images); by default the trainer refuses, naming the term."""
    trace_samples: bool = False
    """Write the sample indices each rank consumed to <out>/trace/rank_<r>.txt (debugging the data order)."""

    def __post_init__(self) -> None:
        positive = ("global_batch_size", "micro_batch_size", "epochs", "log_every")
        for name in positive:
            if getattr(self, name) < 1:
                raise ConfigError(f"must be >= 1, got {getattr(self, name)}", key=f"train.{name}")
        if self.global_batch_size % self.micro_batch_size:
            raise ConfigError(
                f"global_batch_size {self.global_batch_size} is not a multiple of micro_batch_size "
                f"{self.micro_batch_size}; pick a micro_batch_size that divides it", key="train.micro_batch_size")
        if self.lr_schedule not in ("paper", "release"):
            raise ConfigError(f"must be paper or release, got {self.lr_schedule!r}", key="train.lr_schedule")
        if not 0.0 <= self.warmup_fraction < 1.0:
            raise ConfigError(f"must be in [0, 1), got {self.warmup_fraction}", key="train.warmup_fraction")
        # Written so that NaN fails each check too (every comparison with NaN is False).
        if not 0.0 < self.lr < math.inf:
            raise ConfigError(f"must be a number > 0 (the peak learning rate), got {self.lr}", key="train.lr")
        if not 0.0 <= self.min_lr <= self.lr:
            raise ConfigError(f"must satisfy 0 <= min_lr <= lr (lr is {self.lr}), got {self.min_lr}",
                              key="train.min_lr")
        if not 0.0 <= self.weight_decay < math.inf:
            raise ConfigError(f"must be a number >= 0, got {self.weight_decay}", key="train.weight_decay")
        if not all(0.0 <= b < 1.0 for b in self.betas):
            raise ConfigError(f"each must be in [0, 1), got {list(self.betas)}", key="train.betas")
        for name, zero in (("checkpoint_every", "only at the end"), ("keep_checkpoints", "keep all"), ("seed", "")):
            if getattr(self, name) < 0:
                raise ConfigError(f"must be >= 0{f' (0: {zero})' if zero else ''}, got {getattr(self, name)}",
                                  key=f"train.{name}")
        for name in ("max_steps", "pause_after_step", "val_every", "val_batches"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ConfigError(f"must be >= 1 or null, got {v}", key=f"train.{name}")
        if self.init_from == "":
            raise ConfigError("must be null or a checkpoint path", key="train.init_from")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ConfigError(f"must be > 0 or null, got {self.grad_clip}", key="train.grad_clip")

    def grad_accum_steps(self, world_size: int) -> int:
        """global = world_size x micro x accum; raises naming the field to change when it does not divide."""
        per_step = world_size * self.micro_batch_size
        if self.global_batch_size % per_step:
            raise ConfigError(
                f"global_batch_size {self.global_batch_size} is not divisible by world_size {world_size} x "
                f"micro_batch_size {self.micro_batch_size} = {per_step}; set train.micro_batch_size so that "
                f"world_size x micro_batch_size divides {self.global_batch_size}, or change "
                f"train.global_batch_size", key="train.micro_batch_size")
        return self.global_batch_size // per_step


@dataclass
class ExperimentConfig:
    name: str = "latentwam"
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


# Keys of the earlier config form: dotted key -> what replaced it. Format_version 1 checkpoints written before
# the trainer took the preprocessing from the cache's own record hold them in their recorded config.
RETIRED_KEYS: dict[str, str] = {
    "data.cameras": "the cache's own camera order (its layout) is used; model.num_cameras must match its count",
    "data.resize_hw": "the cache's own preprocessing record is used; remove the key",
    "data.crop_hw": "the cache's layout records the crop; set model.encoder.crop_hw to it",
    "data.interpolation": "the cache's own preprocessing record is used; remove the key",
    "model.encoder.image_size_hw": "renamed model.encoder.crop_hw",
    "model.encoder.compression": "renamed model.encoder.use_scene_queries",
    "train.stop_at_step": "renamed train.pause_after_step",
}
# Renamed keys: old dotted key -> new dotted key (recorded configs are migrated; a YAML gets the hint above).
RENAMED_KEYS: dict[str, str] = {
    "model.encoder.image_size_hw": "model.encoder.crop_hw",
    "model.encoder.compression": "model.encoder.use_scene_queries",
    "train.stop_at_step": "train.pause_after_step",
}


def migrate_recorded(config: dict[str, Any]) -> dict[str, Any]:
    """A recorded (checkpoint) config in the current form: drops data.cameras / resize_hw / crop_hw /
    interpolation (the trainer now reads them from the cache) and gives renamed keys (``RENAMED_KEYS``) their
    new names. Checkpoints written before those changes hold the old keys; a current config passes unchanged.
    Returns a new dict."""
    out = copy.deepcopy(config)
    data = out.get("data")
    if isinstance(data, dict):
        for key in ("cameras", "resize_hw", "crop_hw", "interpolation"):
            data.pop(key, None)
    for old, new in RENAMED_KEYS.items():
        *parents, old_leaf = old.split(".")
        node: Any = out
        for part in parents:
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, dict) and old_leaf in node:
            node.setdefault(new.split(".")[-1], node.pop(old_leaf))  # a rename within the same section
    return out


def _retired_in(data: dict[str, Any]) -> list[str]:
    found = []
    for dotted in RETIRED_KEYS:
        node: Any = data
        for part in dotted.split("."):
            node = node.get(part, _MISSING) if isinstance(node, dict) else _MISSING
        if node is not _MISSING:
            found.append(dotted)
    return found


_MISSING = object()


# Sizes and counts that must be at least 1: a zero-block encoder or a zero-head decoder builds, trains and
# means nothing (or divides by zero while the config is checked). Null stays allowed where the field is optional.
POSITIVE_COUNTS = (
    "model.latent_dim", "model.num_cameras",
    "model.encoder.depth", "model.encoder.embed_dim", "model.encoder.num_heads", "model.encoder.projection_hidden_dim",
    "model.geometry.projector_hidden_dim",
    "model.world_model.num_layers", "model.world_model.num_heads", "model.world_model.ffn_dim",
    "model.trajectory.num_layers", "model.trajectory.num_heads", "model.trajectory.ffn_dim",
    "model.trajectory.head_hidden_dim", "model.trajectory.num_candidates", "model.trajectory.num_poses",
    "model.ego.status_dim", "model.ego.num_commands", "model.ego.decoder_hidden_dim",
    "train.global_batch_size", "train.micro_batch_size", "train.epochs", "train.max_steps",
)


def check_counts(data: dict[str, Any]) -> None:
    """Raise ConfigError naming the key when one of ``POSITIVE_COUNTS`` is a number below 1 (before the
    sections are built: their cross-field checks divide by some of them). Other types are left to from_dict."""
    for dotted in POSITIVE_COUNTS:
        node: Any = data
        for part in dotted.split("."):
            node = node.get(part, _MISSING) if isinstance(node, dict) else _MISSING
        if isinstance(node, (int, float)) and not isinstance(node, bool) and node < 1:
            raise ConfigError(f"must be >= 1, got {node!r}", key=dotted)


def experiment_from_dict(data: dict[str, Any]) -> ExperimentConfig:
    """``ExperimentConfig`` from plain data (a YAML's, or a checkpoint's recorded config with overrides): the
    counts checked, then strict typed loading (unknown keys and wrong types are ConfigErrors naming the key)."""
    check_counts(data)
    return from_dict(ExperimentConfig, data)


def load_experiment(path: str | Path | None, overrides: list[str] | tuple[str, ...] = ()) -> ExperimentConfig:
    """The experiment of a YAML file (defaults when None) with ``a.b=c`` overrides; strict (unknown keys and
    wrong types are ConfigErrors naming the key), with a hint for keys of an earlier config form."""
    data = apply_overrides(load_yaml(path) if path is not None else {}, overrides)
    try:
        return experiment_from_dict(data)
    except ConfigError as exc:
        hints = [f"{key}: {RETIRED_KEYS[key]}" for key in _retired_in(data) if key in str(exc)]
        if not hints and (exc.path is not None or path is None):
            raise
        message = str(exc) + "".join(f" (hint: {h})" for h in hints)
        raise ConfigError(message, path=path if exc.path is None else None) from exc


__all__ = ["DataConfig", "ExperimentConfig", "POSITIVE_COUNTS", "RETIRED_KEYS", "TrainConfig", "check_counts",
           "experiment_from_dict", "load_experiment", "migrate_recorded", "to_dict"]
