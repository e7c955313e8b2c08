"""The teacher features of a batch as float on its device: a float16/float32 cache's as they are, an int8
cache's dequantised here, just before use (L_align, the 'concat' ablation), so that DataLoader workers and the
host-to-device copy move the 8-bit codes. The formula is the cache format's (cache.quant):
``x = codes * feature_scale[..., None] (* feature_channel_scale[..., None, :])``."""

from __future__ import annotations

import torch

from cache.schema import FEATURE_CHANNEL_SCALE, FEATURE_SCALE, FEATURES


def teacher_features(batch: dict, frames: torch.Tensor | int | slice | None = None) -> torch.Tensor:
    """float32 features (B, T', M, S, D) of the frames ``frames`` (indices or a slice along T; all when None;
    an int drops the axis: (B, M, S, D)) of ``batch``'s ``features`` (B, T, M, S, D)."""

    def pick(t: torch.Tensor) -> torch.Tensor:
        return t if frames is None else t[:, frames]

    x = pick(batch[FEATURES]).float()
    if FEATURE_SCALE not in batch:
        return x
    x = x * pick(batch[FEATURE_SCALE]).float()[..., None]  # (..., S, 1): each token's code step
    if FEATURE_CHANNEL_SCALE in batch:
        x = x * pick(batch[FEATURE_CHANNEL_SCALE]).float()[..., None, :]  # (..., 1, D)
    return x
