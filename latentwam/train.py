"""The Latent-WAM training loop (paper §4.1 "Training Configuration").

One process per device; several through torchrun (NCCL on GPUs, gloo on CPU), each rank a DDP replica:

    wam-train run --config configs/paper.yaml --cache /data/navtrain.zarr --out runs/paper            # 1 process
    torchrun --nproc_per_node 8 -m latentwam.cli run --config configs/paper.yaml --cache ... --out ...  # 1 node
    torchrun --nnodes 4 --nproc_per_node 8 --rdzv_backend c10d --rdzv_endpoint HOST:29500 \\
        -m latentwam.cli run ...                                                                       # 4 nodes

The loop reads top to bottom, in nanoGPT's order: set the LR; micro-steps with gradient accumulation (DDP
syncs gradients only on the last one); clip; check the loss is finite; optimiser step; EMA update with the
model's momentum schedule; log; validate and checkpoint when due; stop at ``max_steps`` / ``stop_at_step``.

Global batch 512 (§4.1: 32 A100 x 16) = world_size x micro_batch_size x grad_accum_steps; the accumulation is
derived, never configured, and a batch that does not divide says which field to change.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import random
import shlex
import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, TextIO, cast

import numpy as np
import torch
import torch.distributed as tdist
from torch.nn.parallel import DistributedDataParallel as DDP

from cache.coverage import frame_offset_coverage, read_coverage_arrays, supervision_coverage
from cache.index import read_samples_table
from cache.reader import CacheReader
from cache.sample import POSE_INTERVAL_S
from wamcore.device import mfu, peak_bf16_flops, resolve_device
from wamcore.progress import Progress
from wamcore.version import code_version

from latentwam.checkpoint import (FORMAT_VERSION, CheckpointManager, capture_rng_state, list_checkpoints,
                                  load_checkpoint, restore_rng_state)
from latentwam.compat import check_cache_compatible, check_teacher_features, input_record
from latentwam.config import ExperimentConfig, TrainConfig, to_dict
from latentwam.dataset import CacheDataset, build_loader
from latentwam.evaluate import HORIZONS_S
from latentwam.losses import compute_losses, loss_masks, valid_fractions
from latentwam.model import LatentWAM, build_model, ema_momentum
from latentwam.model.flops import training_flops_per_sample
from latentwam.prefetch import Copier, DevicePrefetcher, copier_for
from latentwam.sampling import EpochSampler, split_by_log, steps_per_epoch


# Fields that may differ between an interrupted run and its --resume (they do not change the maths).
RUNTIME_FIELDS = frozenset({
    "train.stop_at_step", "train.checkpoint_every", "train.keep_checkpoints", "train.log_every",
    "train.val_every", "train.val_batches", "train.trace_samples", "train.device", "train.allow_missing_supervision",
    "train.compile", "train.compile_backend", "train.fused_optimizer",
    "data.num_workers", "data.prefetch_factor", "data.start_method", "data.pin_memory", "data.persistent_workers",
})


def lr_at(step: int, total_steps: int, cfg: TrainConfig) -> float:
    """LR of optimiser step ``step`` (0-based): linear warm-up to ``lr`` over the first ``warmup_fraction`` of
    the steps, then cosine annealing to ``min_lr`` at the last step (§4.1)."""
    warmup = math.ceil(cfg.warmup_fraction * total_steps)
    if step < warmup:
        return cfg.lr * (step + 1) / warmup
    decay_steps = total_steps - warmup - 1
    if decay_steps <= 0:
        return cfg.lr
    progress = min(1.0, (step - warmup) / decay_steps)
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1.0 + math.cos(math.pi * progress))


class TrainingError(RuntimeError):
    """Training cannot start or cannot go on (diverged, too little data, incompatible resume)."""


# ----------------------------------------------------------------------------------------------- distributed


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) stopped training after ``step`` optimiser steps (None: before the loop began).
    ``checkpoint`` is the run's latest complete checkpoint (None before the first) and ``checkpoint_step``
    its step: a resume continues from there. ``str()`` says so and names the command that continues."""

    def __init__(self, out: str, cache: str, step: int | None, checkpoint: str | None,
                 checkpoint_step: int | None):
        super().__init__(out, cache, step, checkpoint, checkpoint_step)
        self.out, self.cache, self.step = out, cache, step
        self.checkpoint, self.checkpoint_step = checkpoint, checkpoint_step

    @classmethod
    def at(cls, out: str | Path, cache: str | Path, step: int | None) -> "TrainingInterrupted":
        """The interruption of the run in ``out`` at ``step``, with the latest checkpoint found on disk
        (checkpoints are written to a temporary name and renamed, so the latest on disk is complete)."""
        found = list_checkpoints(Path(out) / "checkpoints")
        ckpt_step, ckpt = found[-1] if found else (None, None)
        return cls(str(out), str(cache), step, str(ckpt) if ckpt else None, ckpt_step)

    def __str__(self) -> str:
        where = "before the first step" if self.step is None else f"at step {self.step}"
        if self.checkpoint is None:
            return f"{where}, no checkpoint in {self.out} yet; run the same command again to start over"
        cmd = f"wam-train run --resume --cache {shlex.quote(self.cache)} --out {shlex.quote(self.out)}"
        return (f"{where}: latest checkpoint {self.checkpoint} (step {self.checkpoint_step}); continue with "
                f"`{cmd}`")


@dataclass(frozen=True)
class Dist:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    owns_group: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device_pref: str) -> Dist:
    """Single process, or one rank of a torchrun job (RANK / WORLD_SIZE / LOCAL_RANK in the environment):
    NCCL with one GPU per rank when CUDA is used, gloo on CPU."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(device_pref, option="train.device")  # an unusable GPU: one line naming the fix
    use_cuda = device.type == "cuda"
    if use_cuda:  # one GPU per rank: local rank r of a node takes cuda:r
        count = torch.cuda.device_count()
        if local >= count:
            raise TrainingError(f"LOCAL_RANK {local} has no GPU of its own: {count} visible; start torchrun with "
                                f"--nproc_per_node {count} or fewer, or set train.device=cpu")
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    owns = False
    if world > 1 and not tdist.is_initialized():
        tdist.init_process_group(backend="nccl" if use_cuda else "gloo",
                                 device_id=device if use_cuda else None)
        owns = True
    return Dist(rank, world, local, device, owns)


def shutdown_distributed(dist: Dist) -> None:
    if dist.owns_group:
        tdist.destroy_process_group()


def _all_gather_objects(obj: Any, dist: Dist) -> list[Any]:
    if not dist.enabled:
        return [obj]
    out: list[Any] = [None] * dist.world_size
    tdist.all_gather_object(out, obj)
    return out


def _mean_over_ranks(values: dict[str, float], dist: Dist) -> dict[str, float]:
    """Average scalar logs over ranks (one small all-reduce)."""
    if not dist.enabled or not values:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=dist.device)
    tdist.all_reduce(t)  # SUM (gloo has no AVG)
    return {k: float(v) / dist.world_size for k, v in zip(keys, t.tolist())}


def parameter_digest(model: torch.nn.Module) -> str:
    """sha256 over every parameter and buffer, in state-dict order (bitwise replica comparison)."""
    h = hashlib.sha256()
    for name, t in model.state_dict().items():
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------- metrics


class MetricsLog:
    """JSON lines at ``<out>/metrics.jsonl`` (rank 0), mirrored to TensorBoard when it is installed."""

    def __init__(self, out: Path, *, enabled: bool, resume_step: int | None):
        self.path = out / "metrics.jsonl"
        self.enabled = enabled
        self._tb = None
        if not enabled:
            return
        out.mkdir(parents=True, exist_ok=True)
        if resume_step is not None and self.path.exists():
            self._truncate_after(resume_step)
        self._file = open(self.path, "a", buffering=1)
        try:
            from torch.utils.tensorboard import SummaryWriter  # needs the optional `tensorboard` package

            # purge_step drops events at steps >= it: the steps after the checkpoint, which are recomputed.
            self._tb = SummaryWriter(str(out / "tensorboard"),
                                     purge_step=None if resume_step is None else resume_step + 1)
        except ImportError:
            self._tb = None

    def _truncate_after(self, step: int) -> None:
        # Steps after the checkpoint we resume from are recomputed; drop their old lines (atomically).
        keep = []
        for line in self.path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line torn by the crash
            if rec.get("step", 0) <= step:
                keep.append(line)
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text("".join(k + "\n" for k in keep))
        os.replace(tmp, self.path)

    def write(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        self._file.write(json.dumps(record) + "\n")
        if self._tb is not None and "step" in record:
            for k, v in record.items():
                if k != "step" and isinstance(v, (int, float)) and not isinstance(v, bool):
                    self._tb.add_scalar(k, v, record["step"])

    def close(self) -> None:
        if self.enabled:
            self._file.close()
            if self._tb is not None:
                self._tb.close()


# ----------------------------------------------------------------------------------------------- the run


@dataclass
class RunResult:
    out: str
    step: int
    total_steps: int
    finished: bool
    checkpoint: str | None
    val: dict[str, float] | None


def _config_diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two plain-data configs."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _config_diff(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else k)
        return out
    return [] if a == b else [prefix]


def _autocast(cfg: TrainConfig, device: torch.device):
    use = cfg.precision == "bf16" and (device.type == "cuda" or cfg.bf16_on_cpu)
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16) if use else nullcontext()


@torch.no_grad()
def validate(model, loader, loss_cfg, cfg: TrainConfig, dist: Dist) -> dict[str, float]:
    """Mean loss terms and open-loop L2 over the validation samples of all ranks."""
    was_training = model.training
    model.eval()
    sums: dict[str, float] = {}
    n = 0
    for i, batch in enumerate(DevicePrefetcher(iter(loader), copier_for(dist.device))):
        if cfg.val_batches is not None and i >= cfg.val_batches:
            break
        b = int(batch["images"].shape[0])
        with _autocast(cfg, dist.device):
            outputs = model(batch)
            losses = compute_losses(outputs, batch, loss_cfg)
        for k, v in losses.items():
            name = "val/loss" if k == "total" else f"val/loss/{k}"
            sums[name] = sums.get(name, 0.0) + float(v) * b
        disp = (outputs["trajectory"].float()[..., :2] - batch["trajectory"].float()[..., :2]).norm(dim=-1)  # (B, 8)
        for h in HORIZONS_S:
            sums[f"val/l2_{h}s"] = sums.get(f"val/l2_{h}s", 0.0) + float(disp[:, int(h / POSE_INTERVAL_S) - 1].sum())
        sums["val/ade"] = sums.get("val/ade", 0.0) + float(disp.mean(-1).sum())
        n += b
    if was_training:
        model.train()
    if dist.enabled:
        keys = sorted(sums)
        totals = torch.tensor([sums.get(k, 0.0) for k in keys] + [n], dtype=torch.float64, device=dist.device)
        tdist.all_reduce(totals)
        sums = dict(zip(keys, totals[:-1].tolist()))
        n = int(totals[-1].item())
    return {k: v / n for k, v in sums.items()} | {"val/num_samples": n} if n else {}


# ----------------------------------------------------------------------------------------------- the run


@dataclass
class TrainData:
    """The run's loaders and how they divide into steps."""

    loader: Any  # DataLoader or SlotLoader of the training samples
    sampler: EpochSampler
    val_loader: Any | None
    train_samples: int
    val_samples: int
    samples_without_target: int
    grad_accum_steps: int
    steps_per_epoch: int
    total_steps: int
    trained_on: dict[str, Any]  # the cache's camera order and preprocessing (compat.input_record)


@dataclass
class TrainState:
    """What the loop reads and advances: the model and its optimiser, the data, the position in the run."""

    experiment: ExperimentConfig
    dist: Dist
    out: Path
    cache: str
    resolved: dict[str, Any]  # the experiment as plain data, recorded in every checkpoint
    data: TrainData
    model: LatentWAM
    ddp_model: LatentWAM | DDP  # the model, wrapped in DDP when there are several ranks
    optimizer: torch.optim.Optimizer
    manager: CheckpointManager
    log: MetricsLog
    trace: TextIO | None
    loss_fn: Callable[..., dict[str, torch.Tensor]]  # compute_losses, compiled with train.compile
    meter: StepMeter
    copier: Copier  # the host-to-device copies of every epoch's prefetcher (one side stream, one wait clock)
    step: int = 0
    epoch: int = 0
    position: int = 0  # samples of this epoch this rank has consumed
    batches: DevicePrefetcher | None = None  # the running iterator over data.loader, on the device

    @property
    def cfg(self) -> TrainConfig:
        return self.experiment.train

    @property
    def fused(self) -> bool:
        """The optimiser is the fused AdamW, which skips a non-finite step on the device (found_inf)."""
        return bool(self.optimizer.defaults.get("fused"))


def run(experiment: ExperimentConfig, cache: str | Path, out: str | Path, *, resume: bool = False,
        progress: bool = True) -> RunResult:
    """Train ``experiment`` on the cache at ``cache``; write checkpoints and metrics under ``out``. With
    ``resume`` the latest checkpoint in ``out`` is continued exactly (same data order, RNG, optimiser and
    schedule state).

    Raises:
        CacheMismatchError: the cache's camera count, frame offsets, crop or feature size differ from the model.
        TrainingError: too little data for one step, an incompatible resume, or a non-finite gradient.
    """
    dist = init_distributed(experiment.train.device)
    try:
        return _train(experiment, str(cache), Path(out), dist, resume=resume, progress=progress)
    except TrainingInterrupted:
        raise
    except KeyboardInterrupt:  # before the training loop (loading, building the model, starting workers)
        raise TrainingInterrupted.at(out, cache, None) from None
    finally:
        shutdown_distributed(dist)


def _train(experiment: ExperimentConfig, cache: str, out: Path, dist: Dist, *, resume: bool,
           progress: bool) -> RunResult:
    # The state (and with it the loaders' persistent workers) goes away on return, before the process group.
    ts = setup(experiment, cache, out, dist, resume=resume)
    return train_loop(ts, progress=progress)


def read_resume_checkpoint(manager: CheckpointManager, out: Path, cache: str, resolved: dict[str, Any],
                           dist: Dist, *, resume: bool) -> dict[str, Any] | None:
    """The checkpoint to continue (None for a fresh run). The checkpoint's config is the run's config: only
    runtime fields may differ; the number of ranks must be the same."""
    latest = manager.latest()
    if not resume:
        if latest is not None:
            raise TrainingError(f"{out} already holds checkpoints (latest {latest.name}); continue it with "
                                "--resume, or train into another --out")
        return None
    if latest is None:
        raise TrainingError(f"--resume: no checkpoint in {manager.directory}; run without --resume to start")
    state = load_checkpoint(manager.directory)  # the latest, or the previous one when it cannot be read
    latest = Path(state["path"])
    diffs = [k for k in _config_diff(state["config"], resolved) if k not in RUNTIME_FIELDS]
    if diffs:
        raise TrainingError(
            f"--resume: the config differs from the checkpoint {latest} in {diffs}; resume with the same "
            f"config (only {sorted(RUNTIME_FIELDS)} may change) or start a new --out")
    if state["world_size"] != dist.world_size:
        raise TrainingError(f"--resume: checkpoint {latest} was written by {state['world_size']} ranks, this "
                            f"run has {dist.world_size}; resume with the same number of processes")
    return state


def load_data(experiment: ExperimentConfig, cache: str, dist: Dist, *, planned_steps: int | None = None,
              trained_on: dict[str, Any] | None = None) -> TrainData:
    """Refuse a cache that does not fit the model, carve validation out by log, drop samples without a full
    target, and build this rank's loaders. ``planned_steps``: the resumed checkpoint's total, which must hold."""
    cfg, dcfg, mcfg = experiment.train, experiment.data, experiment.model
    reader = CacheReader(cache, images=False, features=False)
    # A resumed run goes on reading views in the order, and at the preprocessing, it was trained on.
    check_cache_compatible(cache, reader.layout, mcfg, trained_on, reader.attrs)
    check_teacher_features(cache, reader.layout, mcfg, experiment.loss.align_weight)  # --teacher none caches
    if not reader.chunk_checksums and dist.is_main:
        print(f"wam-train: note: cache {cache} is unchecked (schema version {reader.schema_version}: no chunk "
              "checksums, so damaged bytes cannot be detected as they are read); rebuild it to get them",
              file=sys.stderr)
    samples = read_samples_table(cache)
    train_idx, val_idx = split_by_log(samples.log, dcfg, tokens=samples.token)
    # A sample whose log ends before +4 s has no full target (the reader zeroes it): never imitate those.
    has_target = reader.get_batch(np.arange(len(samples.log)))["trajectory_valid"]  # (N,) bool, plan arrays only
    train_idx, val_idx = train_idx[has_target[train_idx]], val_idx[has_target[val_idx]]
    check_supervision(experiment, cache, train_idx, dist)
    accum = cfg.grad_accum_steps(dist.world_size)
    per_rank_step = cfg.micro_batch_size * accum
    per_epoch = steps_per_epoch(len(train_idx), dist.world_size, per_rank_step)
    if per_epoch == 0:
        raise TrainingError(
            f"{cache}: {len(train_idx)} training samples are fewer than one global batch of "
            f"{cfg.global_batch_size}; lower train.global_batch_size (and train.micro_batch_size)")
    total_steps = per_epoch * cfg.epochs if cfg.max_steps is None else min(per_epoch * cfg.epochs, cfg.max_steps)
    if planned_steps is not None and planned_steps != total_steps:
        raise TrainingError(f"--resume: the run now has {total_steps} steps, the checkpoint planned "
                            f"{planned_steps} (has the cache changed?)")
    with_features = mcfg.geometry.mode != "off"
    train_set = CacheDataset(cache, train_idx, features=with_features)
    sampler = EpochSampler(len(train_set), rank=dist.rank, world_size=dist.world_size, seed=cfg.seed,
                           epoch_length=per_epoch * per_rank_step)
    loader = build_loader(train_set, sampler, batch_size=cfg.micro_batch_size, cfg=dcfg, device=dist.device,
                          seed=cfg.seed)
    val_loader = None
    if len(val_idx):
        val_set = CacheDataset(cache, val_idx, features=with_features)
        val_share = list(range(dist.rank, len(val_set), dist.world_size))
        val_loader = build_loader(val_set, val_share, batch_size=cfg.micro_batch_size, cfg=dcfg,
                                  device=dist.device, seed=cfg.seed, drop_last=False)
    return TrainData(loader, sampler, val_loader, len(train_idx), len(val_idx), int((~has_target).sum()), accum,
                     per_epoch, total_steps, input_record(reader.layout, reader.attrs))


def active_terms(experiment: ExperimentConfig) -> dict[str, str]:
    """The loss terms this run computes with a non-zero weight: term -> its weight's config key."""
    loss, mcfg = experiment.loss, experiment.model
    terms = {"traj": ("loss.traj_weight", loss.traj_weight, True),
             "align": ("loss.align_weight", loss.align_weight, mcfg.geometry.mode == "distill"),
             "wm": ("loss.wm_weight", loss.wm_weight, mcfg.world_model.enabled),
             "ego": ("loss.ego_weight", loss.ego_weight, mcfg.world_model.enabled and mcfg.ego.supervision)}
    return {t: key for t, (key, weight, on) in terms.items() if on and weight > 0}


def check_supervision(experiment: ExperimentConfig, cache: str, train_idx: np.ndarray, dist: Dist) -> None:
    """Print (main rank) which share of the training samples gets each loss term, and refuse a run in which
    a weighted term would get none (the term would silently be 0), unless train.allow_missing_supervision."""
    arrays = read_coverage_arrays(cache)
    world_model = experiment.model.world_model.enabled
    got = supervision_coverage(arrays, train_idx, world_model=world_model,
                               traj_missing_camera=experiment.loss.traj_missing_camera)
    active = active_terms(experiment)
    if dist.is_main:
        images = frame_offset_coverage(arrays, train_idx)
        print(f"wam-train: {len(train_idx)} training samples get " + ", ".join(
            f"L_{t} {got[t]:.1%}" for t in active) + "; frames with images per offset: " + ", ".join(
            f"{int(o):+d} {c['images']:.0%}" for o, c in images.items()), file=sys.stderr)
    empty = [t for t in active if got[t] == 0.0]
    if not empty or experiment.train.allow_missing_supervision:
        return
    names = ", ".join(f"L_{t} ({active[t]} = {_weight(experiment, active[t])})" for t in empty)
    raise TrainingError(
        f"{cache}: no training sample gets {names}: their frames lack images or teacher features (see "
        f"`wam-cache inspect {cache}`); set {' and '.join(active[t] for t in empty)} to 0, fetch the missing "
        "sensor data (future frames come from the full trainval sensor blobs) and rebuild the cache, or "
        "train anyway with --set train.allow_missing_supervision=true")


def _weight(experiment: ExperimentConfig, key: str) -> float:
    return getattr(experiment.loss, key.removeprefix("loss."))


def build_model_and_optimizer(experiment: ExperimentConfig, dist: Dist) -> tuple[LatentWAM, torch.optim.Optimizer]:
    """The model (identical init on every rank: seeded) on this rank's device and its AdamW optimiser (fused
    per ``train.fused_optimizer``)."""
    cfg = experiment.train
    torch.manual_seed(cfg.seed)
    model = build_model(experiment.model).to(dist.device)
    model.reset_target()
    groups = (model.optimizer_param_groups(cfg.weight_decay) if not cfg.decay_norms_and_biases else
              [{"params": [p for p in model.parameters() if p.requires_grad], "weight_decay": cfg.weight_decay}])
    fused = _on(cfg.fused_optimizer, dist.device)
    optimizer = torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas, fused=fused or None)
    return model, optimizer


def _on(setting: str, device: torch.device) -> bool:
    """An ``auto|on|off`` train setting: auto is on for CUDA."""
    return setting == "on" or (setting == "auto" and device.type == "cuda")


def compiled_regions(model: LatentWAM, cfg: TrainConfig, device: torch.device) -> Callable[..., dict[str, torch.Tensor]]:
    """With ``train.compile`` on: compile every ViT block of the model in place (one compiled graph serves all
    of them) and return the loss function compiled; otherwise ``compute_losses`` as it is."""
    if not _on(cfg.compile, device):
        return compute_losses
    model.compile_blocks(backend=cfg.compile_backend)
    return cast(Callable[..., dict[str, torch.Tensor]],
                torch.compile(compute_losses, backend=cfg.compile_backend, fullgraph=True))


def setup(experiment: ExperimentConfig, cache: str, out: Path, dist: Dist, *, resume: bool) -> TrainState:
    """Everything the loop needs, in a fixed order (the RNG streams depend on it): the checkpoint to resume,
    the data, the model and optimiser, per-rank RNG streams, the resumed state, the logs."""
    cfg = experiment.train
    resolved = to_dict(experiment)
    manager = CheckpointManager(out / "checkpoints", every=cfg.checkpoint_every, keep=cfg.keep_checkpoints)
    state = read_resume_checkpoint(manager, out, cache, resolved, dist, resume=resume)
    data = load_data(experiment, cache, dist, planned_steps=state["schedule"]["total_steps"] if state else None,
                     trained_on=state.get("trained_on") if state else None)
    if state is not None and str(state.get("cache")) != cache and dist.is_main:  # a cache it was checked to fit
        print(f"wam-train: note: resuming on cache {cache} (checkpoint trained on {state.get('cache')})",
              file=sys.stderr)
    model, optimizer = build_model_and_optimizer(experiment, dist)
    loss_fn = compiled_regions(model, cfg, dist.device)
    random.seed(cfg.seed + dist.rank)
    np.random.seed((cfg.seed + dist.rank) % 2**32)
    torch.manual_seed(cfg.seed + dist.rank)
    step, epoch, position = restore(model, optimizer, state, dist.rank) if state is not None else (0, 0, 0)
    del state
    data.sampler.set_state(epoch, position)
    ddp_model: LatentWAM | DDP = model
    if dist.enabled:
        ddp_model = DDP(model, device_ids=[dist.device.index] if dist.device.type == "cuda" else None,
                        find_unused_parameters=cfg.find_unused_parameters,
                        # The gradients are views into DDP's all-reduce buckets: no second copy of every
                        # gradient (86M parameters at the paper size: 344 MB) and no copy per step.
                        gradient_as_bucket_view=True,
                        # The only buffers are the constant ImageNet mean/std (no BatchNorm): nothing to send.
                        broadcast_buffers=False,
                        # Left off: it only pays where unused parameters are searched for or reentrant
                        # checkpointing is used, and neither is (L_align's checkpoint is non-reentrant).
                        static_graph=False)
    model.train()
    log = MetricsLog(out, enabled=dist.is_main, resume_step=step if resume else None)
    trace = None
    if cfg.trace_samples:
        (out / "trace").mkdir(parents=True, exist_ok=True)
        trace = open(out / "trace" / f"rank_{dist.rank}.txt", "a", buffering=1)
    meter = StepMeter(dist.device, flops_per_sample=training_flops(experiment, dist.device))
    if dist.is_main:
        (out / "config.json").write_text(json.dumps(resolved, indent=1) + "\n")
        log.write({"event": "start", "step": step, "total_steps": data.total_steps,
                   "steps_per_epoch": data.steps_per_epoch, "world_size": dist.world_size,
                   "grad_accum_steps": data.grad_accum_steps, "train_samples": data.train_samples,
                   "val_samples": data.val_samples, "samples_without_target": data.samples_without_target,
                   "device": str(dist.device), "resumed": resume, "compile": loss_fn is not compute_losses,
                   "fused_optimizer": bool(optimizer.defaults.get("fused")),
                   "train_flops_per_sample": meter.flops_per_sample})
    return TrainState(experiment, dist, out, cache, resolved, data, model, ddp_model, optimizer, manager, log, trace,
                      loss_fn, meter, copier_for(dist.device), step, epoch, position)


def restore(model: LatentWAM, optimizer: torch.optim.Optimizer, state: dict[str, Any], rank: int
            ) -> tuple[int, int, int]:
    """Continue from a checkpoint: weights, optimiser and this rank's RNG streams; (step, epoch, position)."""
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    restore_rng_state(state["rng"][rank])
    return state["step"], state["sampler"]["epoch"], state["sampler"]["position"]


def next_batch(ts: TrainState) -> dict[str, torch.Tensor]:
    """The next micro-batch of this rank, on the device (its copy was started one micro-batch earlier); at the
    end of an epoch the sampler moves on to the next one."""
    assert ts.batches is not None  # train_loop starts the iterator
    try:
        batch = next(ts.batches)
    except StopIteration:
        ts.epoch, ts.position = ts.epoch + 1, 0
        ts.data.sampler.set_state(ts.epoch, 0)
        ts.batches = start_batches(ts)
        batch = next(ts.batches)
    ts.position += int(batch["sample_index"].shape[0])
    if ts.trace is not None:  # sample_index stays on the host (latentwam.prefetch): no device read
        ts.trace.write(f"{ts.step + 1} " + " ".join(map(str, batch["sample_index"].tolist())) + "\n")
    return batch


def start_batches(ts: TrainState) -> DevicePrefetcher:
    """An epoch of the training loader, prefetched to the device by the run's copier (its data-wait clock runs
    on across epochs, so the epoch boundary reads nothing on the host)."""
    return DevicePrefetcher(iter(ts.data.loader), ts.copier)


class StepMeter:
    """What the log reports, accumulated on the device between logging steps: per micro-step the loss terms
    and valid fractions are stacked into one tensor and added, so that nothing is read on the host until
    ``read()`` (one transfer, on logging steps). Also counts optimiser steps whose gradient norm was not finite
    (skipped on the device by a fused optimiser) and remembers the first of them."""

    def __init__(self, device: torch.device, *, flops_per_sample: float | None):
        self.device = device
        self.flops_per_sample = flops_per_sample
        self.names: list[str] = []
        self.sums: torch.Tensor | None = None  # (len(names),) float32: sums over the optimiser steps
        self.grad_norm = torch.zeros((), dtype=torch.float32, device=device)  # its sum over the steps
        self.first_bad = torch.full((), -1, dtype=torch.int64, device=device)
        self.steps = 0  # optimiser steps since the last read
        self.since = time.perf_counter()  # the start of the interval the next log line reports
        self.excluded = 0.0  # seconds of that interval spent validating and checkpointing, not stepping

    def add_micro(self, values: dict[str, torch.Tensor], accum: int) -> None:
        names = list(values)
        if self.sums is None:
            self.names = names
            self.sums = torch.zeros(len(names), dtype=torch.float32, device=self.device)
        assert names == self.names, (names, self.names)  # the same terms every micro-step (our invariant)
        self.sums += torch.stack([v.detach().float() for v in values.values()]) / accum

    def add_step(self, grad_norm: torch.Tensor, step: int) -> None:
        """One optimiser step done (``step``: its 1-based number) with this gradient norm (a device tensor)."""
        self.grad_norm += grad_norm.detach().float()
        bad = ~torch.isfinite(grad_norm)
        self.first_bad = torch.where(bad & (self.first_bad < 0), step, self.first_bad)
        self.steps += 1

    def read(self) -> tuple[dict[str, float], int]:
        """(means over the steps since the last read, the first non-finite step or -1), in one host transfer;
        resets the sums."""
        assert self.sums is not None and self.steps > 0
        values = torch.cat([self.sums / self.steps, (self.grad_norm / self.steps)[None],
                            self.first_bad.to(torch.float32)[None]]).tolist()
        out = dict(zip([*self.names, "grad_norm"], values[:-1]))
        self.sums.zero_()
        self.grad_norm.zero_()
        self.steps = 0
        return out, int(values[-1])

    def first_nonfinite_step(self) -> int:
        """The first step with a non-finite gradient norm since the start, or -1 (one host read)."""
        return int(self.first_bad)


def train_step(ts: TrainState) -> float:
    """One optimiser step (§4.1): set the LR (warm-up 10%, cosine to 1e-6); micro-steps with gradient
    accumulation (DDP all-reduces gradients only on the last one); clip; AdamW step, skipped for a non-finite
    gradient norm (the same on all ranks); EMA target update with the momentum schedule. Nothing is read on the
    host here, except the non-finite check of a non-fused optimiser (one read per step); the log reads the
    device sums on logging steps (``StepMeter``). Returns the step's LR."""
    cfg, dist, accum, total = ts.cfg, ts.dist, ts.data.grad_accum_steps, ts.data.total_steps
    lr = lr_at(ts.step, total, cfg)
    for g in ts.optimizer.param_groups:
        g["lr"] = lr
    for micro in range(accum):
        batch = next_batch(ts)
        sync = ts.ddp_model.no_sync() if isinstance(ts.ddp_model, DDP) and micro < accum - 1 else nullcontext()
        with sync:
            with _autocast(cfg, dist.device):
                outputs = ts.ddp_model(batch)
                losses = ts.loss_fn(outputs, batch, ts.experiment.loss)
            (losses["total"] / accum).backward()
        fracs = valid_fractions(loss_masks(outputs, batch, ts.experiment.loss))
        ts.meter.add_micro({**losses, **fracs}, accum)
    params = [p for g in ts.optimizer.param_groups for p in g["params"]]
    max_norm = cfg.grad_clip if cfg.grad_clip is not None else float("inf")
    grad_norm = torch.nn.utils.clip_grad_norm_(params, max_norm, foreach=True)  # a device tensor
    if ts.fused:  # the fused kernel leaves parameters and state as they were when found_inf is 1
        ts.optimizer.found_inf = (~torch.isfinite(grad_norm)).float()  # type: ignore[attr-defined]
    elif not bool(torch.isfinite(grad_norm)):  # the step's one host read (foreach AdamW cannot skip itself)
        raise nonfinite_error(ts, ts.step + 1, skipped=False)
    ts.optimizer.step()
    ts.optimizer.zero_grad(set_to_none=True)
    ts.model.update_ema(ema_momentum(ts.step, total, ts.experiment.model.ema))
    ts.step += 1
    ts.meter.add_step(grad_norm, ts.step)
    return lr


def nonfinite_error(ts: TrainState, step: int, *, skipped: bool) -> TrainingError:
    what = "the update was skipped on the device and training stopped" if skipped else \
        "stopped before the optimiser update"
    return TrainingError(f"step {step}: non-finite gradient norm (rank {ts.dist.rank}); {what}; the last "
                         "checkpoint is intact (lower train.lr or check the cache with `wam-cache verify`)")


def log_step(ts: TrainState, lr: float, bar: Progress) -> None:
    """A metrics line every ``log_every`` steps and at the last: the loss terms, valid fractions and gradient
    norm averaged over the steps since the previous line and over ranks (one host transfer, one all-reduce),
    the throughput over those steps, and on CUDA the MFU and peak memory."""
    cfg = ts.cfg
    if not (ts.step % cfg.log_every == 0 or ts.step == ts.data.total_steps):
        bar.update(1)
        return
    steps = ts.meter.steps
    means = read_meter(ts)
    now = time.perf_counter()
    dt = (now - ts.meter.since - ts.meter.excluded) / steps  # per optimiser step, over the interval
    wait = ts.copier.data_wait_s()
    ts.meter.since, ts.meter.excluded = now, 0.0
    rec: dict[str, Any] = {"step": ts.step, "epoch": ts.epoch, "lr": lr, "loss": means.pop("total")}
    grad_norm = means.pop("grad_norm")
    rec.update({f"loss/{k}": v for k, v in means.items() if not k.startswith("valid_frac_")})
    rec.update({k: v for k, v in means.items() if k.startswith("valid_frac_")})
    samples_per_s = cfg.global_batch_size / dt
    rec.update({"grad_norm": grad_norm, "ema_momentum": ema_momentum(ts.step - 1, ts.data.total_steps,
                                                                     ts.experiment.model.ema),
                "samples_per_s": samples_per_s, "data_wait_frac": wait / (dt * steps), "step_time_s": dt,
                "time": time.time()})
    rec.update(device_metrics(ts, samples_per_s / ts.dist.world_size))
    ts.log.write(rec)
    bar.update(1, postfix=f"loss {rec['loss']:.4f} lr {lr:.2e} wait {100 * rec['data_wait_frac']:.0f}%")


def read_meter(ts: TrainState) -> dict[str, float]:
    """The meter's means over ranks; raises when some step's gradient norm was not finite."""
    means, first_bad = ts.meter.read()
    if first_bad >= 0:
        raise nonfinite_error(ts, first_bad, skipped=True)
    return _mean_over_ranks(means, ts.dist)


def device_metrics(ts: TrainState, samples_per_s_per_device: float) -> dict[str, float]:
    """On CUDA: ``mfu`` (model FLOPs utilisation: the counted training FLOPs per sample x samples/s of this
    device over the device's dense bf16 peak, where the peak is known) and ``peak_mem_gib`` (the allocator's
    peak since the start)."""
    dev = ts.dist.device
    if dev.type != "cuda":
        return {}
    out = {"peak_mem_gib": torch.cuda.max_memory_allocated(dev) / 2**30}
    peak = peak_bf16_flops(torch.cuda.get_device_name(dev))
    if peak and ts.meter.flops_per_sample:
        out["mfu"] = mfu(ts.meter.flops_per_sample, samples_per_s_per_device, peak)
    return out


def training_flops(experiment: ExperimentConfig, device: torch.device) -> float | None:
    """FLOPs of one training sample counted from the code (meta device, seconds), for the MFU; CUDA only."""
    if device.type != "cuda":
        return None
    return training_flops_per_sample(experiment.model)


def evaluate_val(ts: TrainState) -> dict[str, float]:
    """Validation on the held-out logs (all ranks), logged."""
    val = validate(ts.model, ts.data.val_loader, ts.experiment.loss, ts.cfg, ts.dist)
    ts.log.write({"step": ts.step, "event": "val", **val})
    return val


def checkpoint_state(ts: TrainState, rng: list[Any]) -> dict[str, Any]:
    """The checkpoint dict (see latentwam.checkpoint); a finished epoch is saved as the start of the next."""
    cfg = ts.cfg
    done = ts.position >= ts.data.sampler.epoch_length
    epoch, position = (ts.epoch + 1, 0) if done else (ts.epoch, ts.position)
    return {"format_version": FORMAT_VERSION, "step": ts.step, "model": ts.model.state_dict(),
            "optimizer": ts.optimizer.state_dict(),
            "schedule": {"total_steps": ts.data.total_steps, "warmup_fraction": cfg.warmup_fraction, "lr": cfg.lr,
                         "min_lr": cfg.min_lr},
            "sampler": {"epoch": epoch, "position": position, "seed": cfg.seed}, "rng": rng,
            "world_size": ts.dist.world_size, "config": ts.resolved, "code_version": code_version(),
            "cache": ts.cache, "trained_on": ts.data.trained_on}


def save(ts: TrainState) -> str | None:
    """Write a checkpoint (rank 0) with every rank's RNG streams, for exact resume; its path on rank 0. Never
    after a step whose update a fused optimiser skipped for a non-finite gradient: that stops the run."""
    first_bad = ts.meter.first_nonfinite_step()
    if first_bad >= 0:
        raise nonfinite_error(ts, first_bad, skipped=True)
    rng = _all_gather_objects(capture_rng_state(), ts.dist)
    path = str(ts.manager.save(ts.step, checkpoint_state(ts, rng))) if ts.dist.is_main else None
    if ts.dist.enabled:
        tdist.barrier()
    return path


def train_loop(ts: TrainState, *, progress: bool) -> RunResult:
    """Steps until ``total_steps`` (or ``stop_at_step``): train, log, validate and checkpoint when due."""
    cfg, total = ts.cfg, ts.data.total_steps
    bar = Progress(total, "train", unit="steps", initial=ts.step, enabled=progress and ts.dist.is_main)
    ts.batches = start_batches(ts)
    ts.meter.since = time.perf_counter()
    last_ckpt = None
    val: dict[str, float] | None = None
    try:
        while ts.step < total:
            lr = train_step(ts)
            log_step(ts, lr, bar)
            last = ts.step == total
            stop = cfg.stop_at_step is not None and ts.step >= cfg.stop_at_step
            t0 = time.perf_counter()
            if ts.data.val_loader is not None and ((cfg.val_every and ts.step % cfg.val_every == 0) or last):
                val = evaluate_val(ts)
            if ts.manager.due(ts.step, last=last or stop):
                last_ckpt = save(ts)
            ts.meter.excluded += time.perf_counter() - t0  # the throughput is the steps' own
            if stop and not last:
                break
    except KeyboardInterrupt:
        bar.close()
        ts.log.close()
        raise TrainingInterrupted.at(ts.out, ts.cache, ts.step) from None
    bar.close()
    return finish(ts, last_ckpt, val)


def finish(ts: TrainState, last_ckpt: str | None, val: dict[str, float] | None) -> RunResult:
    """Check the replicas agree (several ranks), close the logs and stop the loader's workers."""
    dist, finished = ts.dist, ts.step >= ts.data.total_steps
    if dist.enabled:
        digests = _all_gather_objects(parameter_digest(ts.model), dist)
        ts.log.write({"event": "replicas", "step": ts.step, "param_sha256": digests})
        if len(set(digests)) != 1:
            raise TrainingError(f"replicas diverged: parameter digests per rank {digests}")
    ts.log.write({"event": "end", "step": ts.step, "finished": finished, "checkpoint": last_ckpt})
    ts.log.close()
    if ts.trace is not None:
        ts.trace.close()
    ts.batches = None  # shuts the (persistent) workers down before the process group goes away
    latest = ts.manager.latest() if dist.is_main else None
    return RunResult(str(ts.out), ts.step, ts.data.total_steps, finished, last_ckpt or (str(latest) if latest else None),
                     val)
