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

import json
import math
import os
import shlex
import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from wamcore.config import ConfigError
from wamcore.device import resolve_device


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
    stop_at_step: int | None = None
    """End this invocation after this step with a checkpoint, schedules unchanged (e.g. to fit a Slurm time
    slot); ``--resume`` continues exactly. A runtime field: it may change on resume."""
    lr: float = 2e-4
    """Peak learning rate (§4.1: AdamW, 2e-4)."""
    min_lr: float = 1e-6
    """Cosine annealing end value (§4.1: 1e-6)."""
    warmup_fraction: float = 0.1
    """Linear warm-up over the first 10% of the steps (§4.1)."""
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
        if not 0.0 <= self.warmup_fraction < 1.0:
            raise ConfigError(f"must be in [0, 1), got {self.warmup_fraction}", key="train.warmup_fraction")
        if self.min_lr > self.lr:
            raise ConfigError(f"min_lr {self.min_lr} exceeds lr {self.lr}", key="train.min_lr")
        for name in ("max_steps", "stop_at_step", "val_every", "val_batches"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ConfigError(f"must be >= 1 or null, got {v}", key=f"train.{name}")
        if self.grad_clip is not None and self.grad_clip <= 0:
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


# Fields that may differ between an interrupted run and its --resume (they do not change the maths).
RUNTIME_FIELDS = frozenset({
    "train.stop_at_step", "train.checkpoint_every", "train.keep_checkpoints", "train.log_every",
    "train.val_every", "train.val_batches", "train.trace_samples", "train.device",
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
        """The interruption of the run in ``out`` at ``step``, with the latest checkpoint found on disk."""
        from latentwam.checkpoint import list_checkpoints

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


# ----------------------------------------------------------------------------------------------- distributed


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
    import torch.distributed as tdist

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
        import torch.distributed as tdist

        tdist.destroy_process_group()


def _all_gather_objects(obj: Any, dist: Dist) -> list[Any]:
    if not dist.enabled:
        return [obj]
    import torch.distributed as tdist

    out: list[Any] = [None] * dist.world_size
    tdist.all_gather_object(out, obj)
    return out


def _mean_over_ranks(values: dict[str, float], dist: Dist) -> dict[str, float]:
    """Average scalar logs over ranks (one small all-reduce)."""
    if not dist.enabled or not values:
        return values
    import torch.distributed as tdist

    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=dist.device)
    tdist.all_reduce(t)  # SUM (gloo has no AVG)
    return {k: float(v) / dist.world_size for k, v in zip(keys, t.tolist())}


def parameter_digest(model: torch.nn.Module) -> str:
    """sha256 over every parameter and buffer, in state-dict order (bitwise replica comparison)."""
    import hashlib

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


def _to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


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
    from latentwam.evaluate import HORIZONS_S, POSE_INTERVAL_S
    from latentwam.losses import compute_losses

    was_training = model.training
    model.eval()
    sums: dict[str, float] = {}
    n = 0
    for i, batch in enumerate(loader):
        if cfg.val_batches is not None and i >= cfg.val_batches:
            break
        batch = _to_device(batch, dist.device)
        b = int(batch["images"].shape[0])
        with _autocast(cfg, dist.device):
            outputs = model(batch)
            losses = compute_losses(outputs, batch, loss_cfg)
        for k, v in losses.items():
            name = "val/loss" if k == "total" else f"val/loss/{k}"
            sums[name] = sums.get(name, 0.0) + float(v) * b
        disp = (outputs["trajectory"].float()[..., :2] - batch["trajectory"].float()[..., :2]).norm(dim=-1)  # (B, 8)
        for t in HORIZONS_S:
            sums[f"val/l2_{t}s"] = sums.get(f"val/l2_{t}s", 0.0) + float(disp[:, int(t / POSE_INTERVAL_S) - 1].sum())
        sums["val/ade"] = sums.get("val/ade", 0.0) + float(disp.mean(-1).sum())
        n += b
    if was_training:
        model.train()
    if dist.enabled:
        import torch.distributed as tdist

        keys = sorted(sums)
        t = torch.tensor([sums.get(k, 0.0) for k in keys] + [n], dtype=torch.float64, device=dist.device)
        tdist.all_reduce(t)
        sums = dict(zip(keys, t[:-1].tolist()))
        n = int(t[-1].item())
    return {k: v / n for k, v in sums.items()} | {"val/num_samples": n} if n else {}


def run(experiment, cache: str | Path, out: str | Path, *, resume: bool = False,
        progress: bool = True) -> RunResult:
    """Train ``experiment`` (a ``latentwam.config.ExperimentConfig``) on the cache at ``cache``; write
    checkpoints and metrics under ``out``. With ``resume`` the latest checkpoint in ``out`` is continued
    exactly (same data order, RNG, optimiser and schedule state).

    Raises:
        CacheMismatchError: the cache was built with other preprocessing, cameras, offsets or feature size.
        TrainingError: too little data for one step, an incompatible resume, or a non-finite gradient.
    """
    from latentwam.data import check_config_consistent

    check_config_consistent(experiment.data, experiment.model)
    dist = init_distributed(experiment.train.device)
    try:
        return _run(experiment, cache, out, dist, resume=resume, progress=progress)
    except TrainingInterrupted:
        raise
    except KeyboardInterrupt:  # before the training loop (loading, building the model, starting workers)
        raise TrainingInterrupted.at(out, cache, None) from None
    finally:
        shutdown_distributed(dist)


def _run(experiment, cache: str | Path, out: str | Path, dist: Dist, *, resume: bool, progress: bool) -> RunResult:
    import random

    import numpy as np

    from cache.index import read_samples_table
    from cache.reader import CacheReader
    from latentwam.checkpoint import (FORMAT_VERSION, CheckpointManager, capture_rng_state, load_checkpoint,
                                      restore_rng_state)
    from wamcore.version import code_version
    from latentwam.config import to_dict
    from latentwam.data import CacheDataset, EpochSampler, build_loader, check_cache_compatible, split_by_log
    from latentwam.losses import compute_losses
    from latentwam.model import build_model, ema_momentum
    from wamcore.progress import Progress

    cfg, dcfg, mcfg = experiment.train, experiment.data, experiment.model
    out = Path(out)
    cache = str(cache)
    resolved = to_dict(experiment)

    # ---- resume: the checkpoint's config is the run's config (only runtime fields may differ)
    ckpt_dir = out / "checkpoints"
    manager = CheckpointManager(ckpt_dir, every=cfg.checkpoint_every, keep=cfg.keep_checkpoints)
    state = None
    if not resume and manager.latest() is not None:
        raise TrainingError(f"{out} already holds checkpoints (latest {manager.latest().name}); continue it with "
                            "--resume, or train into another --out")
    if resume:
        latest = manager.latest()
        if latest is None:
            raise TrainingError(f"--resume: no checkpoint in {ckpt_dir}; run without --resume to start")
        state = load_checkpoint(latest)
        diffs = [k for k in _config_diff(state["config"], resolved) if k not in RUNTIME_FIELDS]
        if diffs:
            raise TrainingError(
                f"--resume: the config differs from the checkpoint {latest} in {diffs}; resume with the same "
                f"config (only {sorted(RUNTIME_FIELDS)} may change) or start a new --out")
        if state["world_size"] != dist.world_size:
            raise TrainingError(f"--resume: checkpoint {latest} was written by {state['world_size']} ranks, this "
                                f"run has {dist.world_size}; resume with the same number of processes")
        if str(state.get("cache")) != cache and dist.is_main:
            print(f"wam-train: note: resuming on cache {cache} (checkpoint trained on {state.get('cache')})",
                  file=sys.stderr)

    # ---- data: refuse a mismatching cache, carve validation out by log
    reader = CacheReader(cache, images=False, features=False)
    check_cache_compatible(cache, reader.layout, reader.attrs, dcfg, mcfg)
    samples = read_samples_table(cache)
    logs = samples.log
    train_idx, val_idx = split_by_log(logs, dcfg, tokens=samples.token)
    # A sample whose log ends before +4 s has no full target (the reader zeroes it): never imitate those.
    has_target = reader.get_batch(np.arange(len(logs)))["trajectory_valid"]  # (N,) bool, plan arrays only
    no_target = int((~has_target).sum())
    train_idx, val_idx = train_idx[has_target[train_idx]], val_idx[has_target[val_idx]]
    accum = cfg.grad_accum_steps(dist.world_size)
    per_rank_step = cfg.micro_batch_size * accum
    steps_per_epoch = (len(train_idx) // dist.world_size) // per_rank_step
    if steps_per_epoch == 0:
        raise TrainingError(
            f"{cache}: {len(train_idx)} training samples are fewer than one global batch of "
            f"{cfg.global_batch_size}; lower train.global_batch_size (and train.micro_batch_size)")
    total_steps = steps_per_epoch * cfg.epochs
    if cfg.max_steps is not None:
        total_steps = min(total_steps, cfg.max_steps)
    if state is not None and state["schedule"]["total_steps"] != total_steps:
        raise TrainingError(f"--resume: the run now has {total_steps} steps, the checkpoint planned "
                            f"{state['schedule']['total_steps']} (has the cache changed?)")
    with_features = mcfg.geometry.mode != "off"
    train_set = CacheDataset(cache, train_idx, features=with_features)
    sampler = EpochSampler(len(train_set), rank=dist.rank, world_size=dist.world_size, seed=cfg.seed,
                           epoch_length=steps_per_epoch * per_rank_step)
    loader = build_loader(train_set, sampler, batch_size=cfg.micro_batch_size, cfg=dcfg, device=dist.device,
                          seed=cfg.seed)
    val_loader = None
    if len(val_idx):
        val_set = CacheDataset(cache, val_idx, features=with_features)
        val_share = list(range(dist.rank, len(val_set), dist.world_size))
        val_loader = build_loader(val_set, val_share, batch_size=cfg.micro_batch_size, cfg=dcfg,
                                  device=dist.device, seed=cfg.seed, drop_last=False)

    # ---- model and optimiser: identical init on every rank (seed), then per-rank RNG streams
    torch.manual_seed(cfg.seed)
    model = build_model(mcfg).to(dist.device)
    model.reset_target()
    groups = (model.optimizer_param_groups(cfg.weight_decay) if not cfg.decay_norms_and_biases else
              [{"params": [p for p in model.parameters() if p.requires_grad], "weight_decay": cfg.weight_decay}])
    optimizer = torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas,
                                  fused=dist.device.type == "cuda" or None)
    random.seed(cfg.seed + dist.rank)
    np.random.seed((cfg.seed + dist.rank) % 2**32)
    torch.manual_seed(cfg.seed + dist.rank)
    step, epoch, position = 0, 0, 0
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        step = state["step"]
        epoch, position = state["sampler"]["epoch"], state["sampler"]["position"]
        restore_rng_state(state["rng"][dist.rank])
        del state
    sampler.set_state(epoch, position)
    ddp_model = model
    if dist.enabled:
        from torch.nn.parallel import DistributedDataParallel as DDP

        ddp_model = DDP(model, device_ids=[dist.device.index] if dist.device.type == "cuda" else None,
                        find_unused_parameters=cfg.find_unused_parameters)
    model.train()

    log = MetricsLog(out, enabled=dist.is_main, resume_step=step if resume else None)
    trace = None
    if cfg.trace_samples:
        (out / "trace").mkdir(parents=True, exist_ok=True)
        trace = open(out / "trace" / f"rank_{dist.rank}.txt", "a", buffering=1)
    if dist.is_main:
        (out / "config.json").write_text(json.dumps(resolved, indent=1) + "\n")
        log.write({"event": "start", "step": step, "total_steps": total_steps, "steps_per_epoch": steps_per_epoch,
                   "world_size": dist.world_size, "grad_accum_steps": accum, "train_samples": len(train_idx),
                   "val_samples": len(val_idx), "samples_without_target": no_target, "device": str(dist.device),
                   "resumed": resume})

    def checkpoint_state(rng: list[Any]) -> dict[str, Any]:
        ep, pos = (epoch + 1, 0) if position >= sampler.epoch_length else (epoch, position)
        return {"format_version": FORMAT_VERSION, "step": step, "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "schedule": {"total_steps": total_steps, "warmup_fraction": cfg.warmup_fraction, "lr": cfg.lr,
                             "min_lr": cfg.min_lr},
                "sampler": {"epoch": ep, "position": pos, "seed": cfg.seed}, "rng": rng,
                "world_size": dist.world_size, "config": resolved, "code_version": code_version(),
                "cache": cache}

    def save() -> str | None:
        rng = _all_gather_objects(capture_rng_state(), dist)  # every rank's streams, for exact resume
        path = str(manager.save(step, checkpoint_state(rng))) if dist.is_main else None
        if dist.enabled:
            import torch.distributed as tdist

            tdist.barrier()
        return path

    bar = Progress(total_steps, "train", unit="steps", initial=step, enabled=progress and dist.is_main)
    it = iter(loader)
    last_ckpt = None
    finished = step >= total_steps
    val: dict[str, float] | None = None
    try:
        while step < total_steps:
            # 1. learning rate of this step (§4.1: warm-up 10%, cosine to 1e-6)
            lr = lr_at(step, total_steps, cfg)
            for g in optimizer.param_groups:
                g["lr"] = lr
            t_step = time.perf_counter()
            wait = 0.0
            terms: dict[str, float] = {}
            # 2. micro-steps; DDP all-reduces gradients only on the last one
            for micro in range(accum):
                t0 = time.perf_counter()
                try:
                    batch = next(it)
                except StopIteration:
                    epoch, position = epoch + 1, 0
                    sampler.set_state(epoch, 0)
                    it = iter(loader)
                    batch = next(it)
                wait += time.perf_counter() - t0
                position += int(batch["sample_index"].shape[0])
                if trace is not None:
                    trace.write(f"{step + 1} " + " ".join(map(str, batch["sample_index"].tolist())) + "\n")
                batch = _to_device(batch, dist.device)
                sync = ddp_model.no_sync() if dist.enabled and micro < accum - 1 else nullcontext()
                with sync:
                    with _autocast(cfg, dist.device):
                        outputs = ddp_model(batch)
                        losses = compute_losses(outputs, batch, experiment.loss)
                    (losses["total"] / accum).backward()
                for k, v in losses.items():
                    terms[k] = terms.get(k, 0.0) + float(v.detach()) / accum  # CPU-GPU sync point (logging)
            # 3. clip, and stop before the update if anything is not finite (the norm is the same on all ranks)
            params = [p for g in optimizer.param_groups for p in g["params"]]
            max_norm = cfg.grad_clip if cfg.grad_clip is not None else float("inf")
            grad_norm = float(torch.nn.utils.clip_grad_norm_(params, max_norm))
            if not math.isfinite(grad_norm):
                raise TrainingError(f"step {step + 1}: non-finite gradient norm {grad_norm} (rank {dist.rank} losses "
                                    f"{terms}); stopped before the optimiser update; the last checkpoint is intact")
            # 4. optimiser step, then the EMA target with the model's momentum schedule
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            momentum = ema_momentum(step, total_steps, mcfg.ema)
            model.update_ema(momentum)
            step += 1
            # 5. log
            dt = time.perf_counter() - t_step
            if step % cfg.log_every == 0 or step == total_steps:
                terms = _mean_over_ranks(terms, dist)
                rec = {"step": step, "epoch": epoch, "lr": lr, "loss": terms.pop("total")}
                rec.update({f"loss/{k}": v for k, v in terms.items()})
                rec.update({"grad_norm": grad_norm, "ema_momentum": momentum,
                            "samples_per_s": cfg.global_batch_size / dt, "data_wait_frac": wait / dt,
                            "step_time_s": dt, "time": time.time()})
                log.write(rec)
                bar.update(1, postfix=f"loss {rec['loss']:.4f} lr {lr:.2e} wait {100 * wait / dt:.0f}%")
            else:
                bar.update(1)
            # 6. validate and checkpoint when due; stop at stop_at_step
            last = step == total_steps
            stop = cfg.stop_at_step is not None and step >= cfg.stop_at_step
            if val_loader is not None and ((cfg.val_every and step % cfg.val_every == 0) or last):
                val = validate(ddp_model.module if dist.enabled else model, val_loader, experiment.loss, cfg, dist)
                log.write({"step": step, "event": "val", **val})
            if manager.due(step, last=last or stop):
                last_ckpt = save()
            if stop and not last:
                break
    except KeyboardInterrupt:
        bar.close()
        log.close()
        # Checkpoints are written to a temporary name and renamed: the latest on disk is complete.
        raise TrainingInterrupted.at(out, cache, step) from None
    finished = step >= total_steps
    bar.close()
    if dist.enabled:
        digests = _all_gather_objects(parameter_digest(model), dist)
        log.write({"event": "replicas", "step": step, "param_sha256": digests})
        if len(set(digests)) != 1:
            raise TrainingError(f"replicas diverged: parameter digests per rank {digests}")
    log.write({"event": "end", "step": step, "finished": finished, "checkpoint": last_ckpt})
    log.close()
    if trace is not None:
        trace.close()
    del it  # shuts the (persistent) workers down before the process group goes away
    return RunResult(str(out), step, total_steps, finished, last_ckpt or (str(manager.latest()) if dist.is_main
                                                                          and manager.latest() else None), val)
