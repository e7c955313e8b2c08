"""The Latent-WAM training loop (paper §4.1 "Training Configuration").

One process per device; several through torchrun (NCCL on GPUs, gloo on CPU), each rank a DDP replica:

    wam-train run --config configs/paper.yaml --cache /data/navtrain.zarr --out runs/paper            # 1 process
    torchrun --nproc_per_node 8 -m latentwam.cli run --config configs/paper.yaml --cache ... --out ...  # 1 node
    torchrun --nnodes 4 --nproc_per_node 8 --rdzv_backend c10d --rdzv_endpoint HOST:29500 \\
        -m latentwam.cli run ...                                                                       # 4 nodes

The loop reads top to bottom, in nanoGPT's order: set the LR; micro-steps with gradient accumulation (DDP
syncs gradients only on the last one); clip; check the loss is finite; optimiser step; EMA update with the
model's momentum schedule; log; validate and checkpoint when due; stop at ``max_steps`` / ``pause_after_step``.

This module is the orchestrator; the parts have their own modules: ``distributed`` (ranks and collectives),
``train_data`` (the cache checked, validation carved out, the loaders), ``resume`` (what a ``--resume``
continues), ``metrics_log`` (device-side step sums, metrics.jsonl), ``validation`` (the held-out metrics, the
function evaluation uses) and ``precision`` (autocast).

Global batch 512 (§4.1: 32 A100 x 16) = world_size x micro_batch_size x grad_accum_steps; the accumulation is
derived, never configured, and a batch that does not divide says which field to change.
"""


from __future__ import annotations

import json
import logging
import math
import random
import shlex
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, TextIO, cast

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel as DDP

from wamcore.device import mfu, peak_bf16_flops
from wamcore.progress import Progress
from wamcore.version import code_version

from latentwam.checkpoint import FORMAT_VERSION, CheckpointManager, capture_rng_state, list_checkpoints
from latentwam.config import ExperimentConfig, TrainConfig, to_dict
from latentwam.distributed import (RankContext, all_gather_objects, barrier, init_distributed, mean_over_ranks,
                                   parameter_digest, shutdown_distributed)
from latentwam.errors import TrainingError
from latentwam.losses import compute_losses, loss_masks, valid_fractions
from latentwam.metrics_log import MetricsLog, StepMeter
from latentwam.model import LatentWAMModel, build_model, ema_momentum
from latentwam.model.flops import training_flops_per_sample
from latentwam.precision import autocast
from latentwam.prefetch import Copier, DevicePrefetcher, copier_for
from latentwam.resume import init_weights, read_resume_checkpoint, restore
from latentwam.train_data import TrainData, load_data
from latentwam.validation import validate

logger = logging.getLogger(__name__)

__all__ = ["RunResult", "TrainState", "TrainingError", "TrainingInterrupted", "init_distributed", "lr_at", "run",
           "setup", "start_batches", "train_step"]


def lr_at(step: int, total_steps: int, cfg: TrainConfig) -> float:
    """LR of optimiser step ``step`` (0-based): linear warm-up to ``lr`` over the first ``warmup_fraction`` of
    the steps, then cosine annealing to ``min_lr`` at the last step (§4.1); ``lr_schedule: release`` is the
    public release's variant (``release_lr_at``)."""
    if cfg.lr_schedule == "release":
        return release_lr_at(step, total_steps, cfg)
    warmup = math.ceil(cfg.warmup_fraction * total_steps)
    if step < warmup:
        return cfg.lr * (step + 1) / warmup
    decay_steps = total_steps - warmup - 1
    if decay_steps <= 0:
        return cfg.lr
    progress = min(1.0, (step - warmup) / decay_steps)
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1.0 + math.cos(math.pi * progress))


def release_lr_at(step: int, total_steps: int, cfg: TrainConfig) -> float:
    """The public Latent-WAM release's schedule, stepped per optimiser step: torch's LinearLR from 0.01 x lr
    to lr over ``warmup = max(1, int(warmup_fraction x total_steps))`` steps, then CosineAnnealingLR with
    T_max = max(1, total_steps - warmup) and eta_min = min_lr (chained by SequentialLR at ``warmup``)."""
    warmup = max(1, int(cfg.warmup_fraction * total_steps))
    if step < warmup:
        return cfg.lr * (0.01 + 0.99 * step / warmup)
    period = max(1, total_steps - warmup)
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1.0 + math.cos(math.pi * (step - warmup) / period))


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


@dataclass
class RunResult:
    out: str
    step: int
    total_steps: int
    finished: bool
    checkpoint: str | None
    val: dict[str, float] | None


@dataclass
class TrainState:
    """What the loop reads and advances: the model and its optimiser, the data, the position in the run."""

    experiment: ExperimentConfig
    ranks: RankContext
    out: Path
    cache: str
    resolved: dict[str, Any]  # the experiment as plain data, recorded in every checkpoint
    data: TrainData
    model: LatentWAMModel
    ddp_model: LatentWAMModel | DDP  # the model, wrapped in DDP when there are several ranks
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
    ranks = init_distributed(experiment.train.device)
    try:
        return _train(experiment, str(cache), Path(out), ranks, resume=resume, progress=progress)
    except TrainingInterrupted:
        raise
    except KeyboardInterrupt:  # before the training loop (loading, building the model, starting workers)
        raise TrainingInterrupted.at(out, cache, None) from None
    finally:
        shutdown_distributed(ranks)


def _train(experiment: ExperimentConfig, cache: str, out: Path, ranks: RankContext, *, resume: bool,
           progress: bool) -> RunResult:
    # The state (and with it the loaders' persistent workers) goes away on return, before the process group.
    ts = setup(experiment, cache, out, ranks, resume=resume)
    return train_loop(ts, progress=progress)


def build_model_and_optimizer(experiment: ExperimentConfig,
                              ranks: RankContext) -> tuple[LatentWAMModel, torch.optim.Optimizer]:
    """The model (identical init on every rank: seeded) on this rank's device and its AdamW optimiser (fused
    per ``train.fused_optimizer``)."""
    cfg = experiment.train
    torch.manual_seed(cfg.seed)
    model = build_model(experiment.model).to(ranks.device)
    model.reset_target()
    groups = (model.optimizer_param_groups(cfg.weight_decay) if not cfg.decay_norms_and_biases else
              [{"params": [p for p in model.parameters() if p.requires_grad], "weight_decay": cfg.weight_decay}])
    fused = _on(cfg.fused_optimizer, ranks.device)
    optimizer = torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas, fused=fused or None)
    return model, optimizer


def _on(setting: str, device: torch.device) -> bool:
    """An ``auto|on|off`` train setting: auto is on for CUDA."""
    return setting == "on" or (setting == "auto" and device.type == "cuda")


def compiled_regions(model: LatentWAMModel, cfg: TrainConfig,
                     device: torch.device) -> Callable[..., dict[str, torch.Tensor]]:
    """With ``train.compile`` on: compile every ViT block of the model in place (one compiled graph serves all
    of them) and return the loss function compiled; otherwise ``compute_losses`` as it is."""
    if not _on(cfg.compile, device):
        return compute_losses
    model.compile_blocks(backend=cfg.compile_backend)
    return cast(Callable[..., dict[str, torch.Tensor]],
                torch.compile(compute_losses, backend=cfg.compile_backend, fullgraph=True))


def setup(experiment: ExperimentConfig, cache: str, out: Path, ranks: RankContext, *, resume: bool) -> TrainState:
    """Everything the loop needs, in a fixed order (the RNG streams depend on it): the checkpoint to resume,
    the data, the model and optimiser, per-rank RNG streams, the resumed state, the logs."""
    cfg = experiment.train
    resolved = to_dict(experiment)
    manager = CheckpointManager(out / "checkpoints", every=cfg.checkpoint_every, keep=cfg.keep_checkpoints)
    state = read_resume_checkpoint(manager, out, cache, resolved, ranks, resume=resume)
    data = load_data(experiment, cache, ranks, planned_steps=state["schedule"]["total_steps"] if state else None,
                     trained_on=state.get("trained_on") if state else None)
    if state is not None and str(state.get("cache")) != cache and ranks.is_main:  # a cache it was checked to fit
        logger.info("note: resuming on cache %s (checkpoint trained on %s)", cache, state.get("cache"))
    model, optimizer = build_model_and_optimizer(experiment, ranks)
    if state is None and cfg.init_from is not None:  # a new run from another checkpoint's weights
        init_weights(model, cfg.init_from, experiment.model)
    loss_fn = compiled_regions(model, cfg, ranks.device)
    random.seed(cfg.seed + ranks.rank)
    np.random.seed((cfg.seed + ranks.rank) % 2**32)
    torch.manual_seed(cfg.seed + ranks.rank)
    step, epoch, position = restore(model, optimizer, state, ranks.rank) if state is not None else (0, 0, 0)
    del state
    data.sampler.set_state(epoch, position)
    ddp_model: LatentWAMModel | DDP = model
    if ranks.enabled:
        ddp_model = DDP(model, device_ids=[ranks.device.index] if ranks.device.type == "cuda" else None,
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
    log = MetricsLog(out, enabled=ranks.is_main, resume_step=step if resume else None)
    trace = None
    if cfg.trace_samples:
        (out / "trace").mkdir(parents=True, exist_ok=True)
        trace = open(out / "trace" / f"rank_{ranks.rank}.txt", "a", buffering=1)
    meter = StepMeter(ranks.device, flops_per_sample=training_flops(experiment, ranks.device))
    if ranks.is_main:
        (out / "config.json").write_text(json.dumps(resolved, indent=1) + "\n")
        log.write({"event": "start", "step": step, "total_steps": data.total_steps,
                   "steps_per_epoch": data.steps_per_epoch, "world_size": ranks.world_size,
                   "grad_accum_steps": data.grad_accum_steps, "train_samples": data.train_samples,
                   "val_samples": data.val_samples, "samples_without_target": data.samples_without_target,
                   "device": str(ranks.device), "resumed": resume, "compile": loss_fn is not compute_losses,
                   "fused_optimizer": bool(optimizer.defaults.get("fused")),
                   "train_flops_per_sample": meter.flops_per_sample})
    return TrainState(experiment, ranks, out, cache, resolved, data, model, ddp_model, optimizer, manager, log, trace,
                      loss_fn, meter, copier_for(ranks.device), step, epoch, position)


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


def train_step(ts: TrainState) -> float:
    """One optimiser step (§4.1): set the LR (warm-up 10%, cosine to 1e-6); micro-steps with gradient
    accumulation (DDP all-reduces gradients only on the last one); clip; AdamW step, skipped for a non-finite
    gradient norm (the same on all ranks); EMA target update with the momentum schedule. Nothing is read on the
    host here, except the non-finite check of a non-fused optimiser (one read per step); the log reads the
    device sums on logging steps (``StepMeter``). Returns the step's LR."""
    cfg, ranks, accum, total = ts.cfg, ts.ranks, ts.data.grad_accum_steps, ts.data.total_steps
    lr = lr_at(ts.step, total, cfg)
    for g in ts.optimizer.param_groups:
        g["lr"] = lr
    for micro in range(accum):
        batch = next_batch(ts)
        sync = ts.ddp_model.no_sync() if isinstance(ts.ddp_model, DDP) and micro < accum - 1 else nullcontext()
        with sync:
            with autocast(cfg, ranks.device):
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
    return TrainingError(f"step {step}: non-finite gradient norm (rank {ts.ranks.rank}); {what}; the last "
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
    rec.update(device_metrics(ts, samples_per_s / ts.ranks.world_size))
    ts.log.write(rec)
    bar.update(1, postfix=f"loss {rec['loss']:.4f} lr {lr:.2e} wait {100 * rec['data_wait_frac']:.0f}%")


def read_meter(ts: TrainState) -> dict[str, float]:
    """The meter's means over ranks; raises when some step's gradient norm was not finite."""
    means, first_bad = ts.meter.read()
    if first_bad >= 0:
        raise nonfinite_error(ts, first_bad, skipped=True)
    return mean_over_ranks(means, ts.ranks)


def device_metrics(ts: TrainState, samples_per_s_per_device: float) -> dict[str, float]:
    """On CUDA: ``mfu`` (model FLOPs utilisation: the counted training FLOPs per sample x samples/s of this
    device over the device's dense bf16 peak, where the peak is known) and ``peak_mem_gib`` (the allocator's
    peak since the start)."""
    dev = ts.ranks.device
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
    val = validate(ts.model, ts.data.val_loader, ts.experiment.loss, ts.cfg, ts.ranks)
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
            "world_size": ts.ranks.world_size, "config": ts.resolved, "code_version": code_version(),
            "cache": ts.cache, "trained_on": ts.data.trained_on}


def save(ts: TrainState) -> str | None:
    """Write a checkpoint (rank 0) with every rank's RNG streams, for exact resume; its path on rank 0. Never
    after a step whose update a fused optimiser skipped for a non-finite gradient: that stops the run."""
    first_bad = ts.meter.first_nonfinite_step()
    if first_bad >= 0:
        raise nonfinite_error(ts, first_bad, skipped=True)
    rng = all_gather_objects(capture_rng_state(), ts.ranks)
    path = str(ts.manager.save(ts.step, checkpoint_state(ts, rng))) if ts.ranks.is_main else None
    barrier(ts.ranks)
    return path


def train_loop(ts: TrainState, *, progress: bool) -> RunResult:
    """Steps until ``total_steps`` (or ``pause_after_step``): train, log, validate and checkpoint when due."""
    cfg, total = ts.cfg, ts.data.total_steps
    bar = Progress(total, "train", unit="steps", initial=ts.step, enabled=progress and ts.ranks.is_main)
    ts.batches = start_batches(ts)
    ts.meter.since = time.perf_counter()
    last_ckpt = None
    val: dict[str, float] | None = None
    try:
        while ts.step < total:
            lr = train_step(ts)
            log_step(ts, lr, bar)
            last = ts.step == total
            stop = cfg.pause_after_step is not None and ts.step >= cfg.pause_after_step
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
    ranks, finished = ts.ranks, ts.step >= ts.data.total_steps
    if ranks.enabled:
        digests = all_gather_objects(parameter_digest(ts.model), ranks)
        ts.log.write({"event": "replicas", "step": ts.step, "param_sha256": digests})
        if len(set(digests)) != 1:
            raise TrainingError(f"replicas diverged: parameter digests per rank {digests}")
    ts.log.write({"event": "end", "step": ts.step, "finished": finished, "checkpoint": last_ckpt})
    ts.log.close()
    if ts.trace is not None:
        ts.trace.close()
    ts.batches = None  # shuts the (persistent) workers down before the process group goes away
    latest = ts.manager.latest() if ranks.is_main else None
    return RunResult(str(ts.out), ts.step, ts.data.total_steps, finished,
                     last_ckpt or (str(latest) if latest else None), val)
