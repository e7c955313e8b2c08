"""Continuing a run: which checkpoint a ``--resume`` continues, what may differ from it, and putting its state
back (weights, optimiser, this rank's RNG streams, the position in the data); and a new run that starts from
another checkpoint's weights (``train.init_from``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from latentwam.checkpoint import CheckpointManager, load_checkpoint, restore_rng_state
from latentwam.config import experiment_from_dict, migrate_recorded, to_dict
from latentwam.distributed import RankContext
from latentwam.errors import TrainingError
from latentwam.model import LatentWAMModel, ModelConfig


# Fields that may differ between an interrupted run and its --resume (they do not change the maths).
RUNTIME_FIELDS = frozenset({
    "train.pause_after_step", "train.checkpoint_every", "train.keep_checkpoints", "train.log_every",
    "train.val_every", "train.val_batches", "train.trace_samples", "train.device", "train.allow_missing_supervision",
    "train.compile", "train.compile_backend", "train.fused_optimizer",
    "data.num_workers", "data.prefetch_factor", "data.start_method", "data.pin_memory", "data.persistent_workers",
})


def config_diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two plain-data configs."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += config_diff(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else k)
        return out
    return [] if a == b else [prefix]


def read_resume_checkpoint(manager: CheckpointManager, out: Path, cache: str, resolved: dict[str, Any],
                           ranks: RankContext, *, resume: bool) -> dict[str, Any] | None:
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
    if "optimizer" not in state or "world_size" not in state:
        kind = (state.get("source") or {}).get("kind", "another tool")
        raise TrainingError(f"--resume: {latest} holds weights only (written by {kind}: no optimiser, schedule or "
                            "data-order state), so there is no run to continue; evaluate, predict or export it, "
                            f"or fine-tune it in a new --out with --set train.init_from={latest}")
    diffs = [k for k in config_diff(state["config"], resolved) if k not in RUNTIME_FIELDS]
    if diffs:
        raise TrainingError(
            f"--resume: the config differs from the checkpoint {latest} in {diffs}; resume with the same "
            f"config (only {sorted(RUNTIME_FIELDS)} may change) or start a new --out")
    if state["world_size"] != ranks.world_size:
        raise TrainingError(f"--resume: checkpoint {latest} was written by {state['world_size']} ranks, this "
                            f"run has {ranks.world_size}; resume with the same number of processes")
    return state


def restore(model: LatentWAMModel, optimizer: torch.optim.Optimizer, state: dict[str, Any], rank: int
            ) -> tuple[int, int, int]:
    """Continue from a checkpoint: weights, optimiser and this rank's RNG streams; (step, epoch, position)."""
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    restore_rng_state(state["rng"][rank])
    return state["step"], state["sampler"]["epoch"], state["sampler"]["position"]


def init_weights(model: LatentWAMModel, path: str, model_config: ModelConfig) -> None:
    """Load the weights of the checkpoint ``path`` (``train.init_from``) into a new run's model, strictly, and
    reset the EMA target to them. Its recorded model config must be this run's."""
    state = load_checkpoint(path)
    try:
        recorded = experiment_from_dict(migrate_recorded(state["config"])).model
    except ValueError as exc:
        raise TrainingError(f"train.init_from: {state['path']}: its recorded config does not load: {exc}") from exc
    diffs = config_diff(to_dict(recorded), to_dict(model_config), "model")
    if diffs:
        raise TrainingError(f"train.init_from: {state['path']} holds a model of another config (differs in "
                            f"{diffs}); set the run's model section to the checkpoint's")
    weights = state["model"]
    if set(weights) != set(model.state_dict()):
        raise TrainingError(f"train.init_from: {state['path']}: its weights do not fit the model (missing "
                            f"{sorted(set(model.state_dict()) - set(weights))[:5]}, unexpected "
                            f"{sorted(set(weights) - set(model.state_dict()))[:5]})")
    model.load_state_dict(weights)
    model.reset_target()
