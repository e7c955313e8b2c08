"""The run's mixed precision (§4.1: BF16): autocast where the config asks for it and the device runs it."""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext

import torch

from latentwam.config import TrainConfig


def autocast(cfg: TrainConfig, device: torch.device) -> AbstractContextManager[object]:
    """bf16 autocast with ``train.precision: bf16`` on CUDA (on the CPU only with ``train.bf16_on_cpu``);
    weights and optimiser state stay fp32 either way."""
    use = cfg.precision == "bf16" and (device.type == "cuda" or cfg.bf16_on_cpu)
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16) if use else nullcontext()
