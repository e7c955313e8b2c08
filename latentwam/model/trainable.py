"""What the trainer asks of either model variant (``LatentWAM``, ``ReleasedLatentWAM``), written once: the EMA
momentum schedule and update, the AdamW parameter groups, and the regional compilation of the ViT blocks."""

from __future__ import annotations

import math
from typing import Iterable, Sequence

import torch
from torch import nn

from wamcore.nn.dinov2 import Block

from .config import EmaConfig


def ema_momentum(step: int, total_steps: int, config: EmaConfig) -> float:
    """EMA momentum at optimiser step ``step`` of ``total_steps``: from momentum_start (step 0) to
    momentum_end (last step), cosine (BYOL), linear (I-JEPA) or constant."""
    m0, m1 = config.momentum_start, config.momentum_end
    if config.schedule == "constant" or total_steps <= 0:
        return m0
    frac = min(max(step / total_steps, 0.0), 1.0)
    if config.schedule == "linear":
        return m0 + (m1 - m0) * frac
    return m1 - (m1 - m0) * (math.cos(math.pi * frac) + 1.0) / 2.0


@torch.no_grad()
def ema_update_(target: list[torch.Tensor], online: list[torch.Tensor], momentum: float) -> None:
    """target <- momentum * target + (1 - momentum) * online, in place, one foreach kernel."""
    if not 0.0 <= momentum <= 1.0:
        raise ValueError(f"EMA momentum must be in [0, 1], got {momentum}")
    torch._foreach_lerp_(target, online, 1.0 - momentum)


def decay_param_groups(named: Iterable[tuple[str, nn.Parameter]], weight_decay: float,
                       no_decay_names: Sequence[str]) -> list[dict]:
    """Trainable parameters in two AdamW groups, in their module order: matrices decayed; biases, norms and
    the parameters whose name contains one of ``no_decay_names`` (position embeddings, learnable tokens,
    queries) not decayed (the usual ViT / DINOv2 practice)."""
    decay: list[nn.Parameter] = []
    no_decay: list[nn.Parameter] = []
    for name, p in named:
        if not p.requires_grad:
            continue
        (no_decay if p.ndim < 2 or any(s in name for s in no_decay_names) else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def compile_vit_blocks(model: nn.Module, *, backend: str) -> None:
    """torch.compile every ViT block of ``model`` in place (regional compilation: the blocks share one code
    object, so one compiled graph, per grad mode and shape, serves the online and the EMA encoders' blocks),
    fullgraph so that a graph break is an error, not a silent slow path."""
    for module in model.modules():
        if isinstance(module, Block):
            module.compile(backend=backend, fullgraph=True)
