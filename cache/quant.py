"""8-bit teacher features (``feature_dtype: int8``): symmetric codes with a scale per token, and optionally
a scale per channel, so that plain zarr + numpy can dequantise them.

For one frame's features ``x`` (M, S, D) (cameras, patch tokens, channels):

* ``token`` scheme: ``s[m, p] = max_d |x[m, p, d]| / 127`` and ``q = round(x / s)`` in [-127, 127];
  ``x ~ q * s[..., None]``. Each token keeps its own range, so tokens of 10x the usual norm cost the others
  nothing.
* ``token_channel`` scheme: first a per-(camera, channel) scale over the frame's tokens,
  ``c[m, d] = sqrt(mean_p x[m, p, d]^2)`` (1 where a channel is all zero), then the ``token`` scheme on
  ``x / c``: ``x ~ q * s[..., None] * c[:, None, :]``. ViT backbones with registers (DINOv2, WorldMirror's)
  have a few channels 50-100x larger than the rest ("massive activations"); under a per-token absmax alone they
  set every token's step, and the ordinary channels keep only a few levels.

Stored: ``features`` int8 codes (F, M, S, D), ``feature_scale`` float32 (F, M, S) and, for ``token_channel``,
``feature_channel_scale`` float32 (F, M, D), chunked per frame like the features. A token whose features are
not finite is stored as codes 0 with scale NaN (it dequantises to NaN, as an fp16 cache holds NaN). The codes
use -127..127 (never -128), so the scheme is exactly symmetric.
"""

from __future__ import annotations

import numpy as np

QUANT_SCHEMES: tuple[str, ...] = ("token", "token_channel")
"""The 8-bit schemes; ``token_channel`` is the default (docs/benchmarks.md "8-bit features" says why)."""
QMAX = 127


def quantize(x: np.ndarray, scheme: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(codes int8 (..., S, D), token scale float32 (..., S), channel scale float32 (..., D) or None) of
    features ``x`` (..., S, D); the leading axes (frame, camera) are independent."""
    if scheme not in QUANT_SCHEMES:
        raise ValueError(f"unknown 8-bit feature scheme {scheme!r}; choose one of {QUANT_SCHEMES}")
    x = np.asarray(x, np.float32)
    finite = np.isfinite(x).all(axis=-1)  # (..., S): tokens to encode
    x = np.where(finite[..., None], x, 0.0)
    channel = None
    if scheme == "token_channel":
        rms = np.sqrt(np.mean(np.square(x, dtype=np.float64), axis=-2)).astype(np.float32)  # (..., D)
        channel = np.where(rms > 0, rms, np.float32(1.0))
        x = x / channel[..., None, :]
    absmax = np.abs(x).max(axis=-1)  # (..., S)
    scale = np.where(absmax > 0, absmax / QMAX, np.float32(1.0)).astype(np.float32)
    codes = np.clip(np.rint(x / scale[..., None]), -QMAX, QMAX).astype(np.int8)
    return codes, np.where(finite, scale, np.float32(np.nan)), channel


def dequantize(codes: np.ndarray, scale: np.ndarray, channel: np.ndarray | None = None) -> np.ndarray:
    """float32 features (..., S, D) of ``codes`` (..., S, D) with ``scale`` (..., S) and, for the
    ``token_channel`` scheme, ``channel`` (..., D)."""
    x = codes.astype(np.float32) * np.asarray(scale, np.float32)[..., None]
    if channel is not None:
        x = x * np.asarray(channel, np.float32)[..., None, :]
    return x
