"""Pillow's uint8 BICUBIC resize without torch: the fixed-point coefficients, the pass order, and a numpy resize
bit-identical to ``PIL.Image.resize(size, Image.BICUBIC)``. ``wamcore.nn.pil_resize`` runs the same
arithmetic on a torch device (its docstring says what Pillow does); this module is what ``cache.preprocess``
uses, so that cache/ never loads torch.
"""

from __future__ import annotations

import functools
from typing import Literal

import numpy as np

PassOrder = Literal["pillow13", "horizontal_first"]
"""``pillow13``: the pass order of Pillow >= 13; ``horizontal_first``: that of every earlier Pillow."""

PRECISION_BITS = 32 - 8 - 2
"""Fractional bits of Pillow's fixed-point coefficients for 8-bit images."""
_ONE = 1 << PRECISION_BITS
_BICUBIC_A = -0.5
_BICUBIC_SUPPORT = 2.0


def _bicubic(x: float) -> float:
    """Pillow's bicubic convolution kernel (Keys, a = -0.5), evaluated in the same operation order."""
    a = _BICUBIC_A
    if x < 0.0:
        x = -x
    if x < 1.0:
        return ((a + 2.0) * x - (a + 3.0)) * x * x + 1
    if x < 2.0:
        return (((x - 5) * x + 8) * x - 4) * a
    return 0.0


@functools.lru_cache(maxsize=64)
def bicubic_coefficients(in_size: int, out_size: int) -> tuple[tuple[int, tuple[int, ...]], ...]:
    """Per output pixel: (first input index, fixed-point coefficients), as Pillow computes them."""
    if in_size < 1 or out_size < 1:
        raise ValueError(f"sizes must be >= 1, got {in_size} -> {out_size}")
    scale = float(in_size) / out_size
    filterscale = max(scale, 1.0)
    support = _BICUBIC_SUPPORT * filterscale
    ss = 1.0 / filterscale
    rows = []
    for i in range(out_size):
        center = (i + 0.5) * scale
        lo = max(int(center - support + 0.5), 0)  # int() truncates toward zero, like the C cast
        hi = min(int(center + support + 0.5), in_size)
        weights = [_bicubic((j - center + 0.5) * ss) for j in range(lo, hi)]
        total = sum(weights)  # left-to-right, like the C loop
        if total != 0.0:
            weights = [w / total for w in weights]
        fixed = tuple(int(-0.5 + w * _ONE) if w < 0 else int(0.5 + w * _ONE) for w in weights)
        rows.append((lo, fixed))
    return tuple(rows)


@functools.lru_cache(maxsize=64)
def coefficient_matrix(in_size: int, out_size: int, start: int = 0, stop: int | None = None) -> np.ndarray:
    """float64 (stop - start, in) matrix of Pillow's fixed-point coefficients (integers) of the output pixels
    start..stop-1, zero outside each pixel's window (read-only: it is cached)."""
    stop = out_size if stop is None else stop
    if not 0 <= start < stop <= out_size:
        raise ValueError(f"rows {start}..{stop} are not a non-empty range of the {out_size} output pixels")
    mat = np.zeros((stop - start, in_size), dtype=np.float64)
    for r, (lo, fixed) in enumerate(bicubic_coefficients(in_size, out_size)[start:stop]):
        mat[r, lo : lo + len(fixed)] = fixed
    mat.flags.writeable = False
    return mat


def shift_clip(acc: np.ndarray) -> np.ndarray:
    """Pillow's rounding, shift and clip of the integer sums: floor((acc + 2^21) / 2^22) in 0..255 (exact in
    float64: the sums are integers below 2^53 and 2^22 is a power of two)."""
    return np.clip(np.floor((acc + float(1 << (PRECISION_BITS - 1))) / _ONE), 0.0, 255.0)


def vertical_first(in_hw: tuple[int, int], out_hw: tuple[int, int], order: PassOrder = "pillow13") -> bool:
    """Whether Pillow resamples the vertical axis first (module docstring, "Pass order")."""
    if order == "horizontal_first":
        return False
    if order != "pillow13":
        raise ValueError(f"order must be 'pillow13' or 'horizontal_first', got {order!r}")
    (in_h, in_w), (out_h, out_w) = in_hw, out_hw
    return out_h < in_h and in_h - out_h > 2 * (in_w - out_w)


def resize_uint8(image: np.ndarray, size: tuple[int, int], *, order: PassOrder = "pillow13") -> np.ndarray:
    """uint8 (H, W, C) -> uint8 (h, w, C): the pixels of ``Image.fromarray(image).resize((w, h), BICUBIC)``."""
    if image.dtype != np.uint8 or image.ndim != 3:
        raise ValueError(f"expected a uint8 (H, W, C) image, got {image.dtype} {image.shape}")
    (in_h, in_w), (out_h, out_w) = image.shape[:2], (int(size[0]), int(size[1]))
    planes = np.moveaxis(image, -1, 0).astype(np.float64)  # (C, H, W)

    def horizontal(y: np.ndarray) -> np.ndarray:
        return y if out_w == in_w else shift_clip(y @ coefficient_matrix(in_w, out_w).T)

    def vertical(y: np.ndarray) -> np.ndarray:
        return y if out_h == in_h else shift_clip(coefficient_matrix(in_h, out_h) @ y)

    out = horizontal(vertical(planes)) if vertical_first((in_h, in_w), (out_h, out_w), order) else \
        vertical(horizontal(planes))
    return np.ascontiguousarray(np.moveaxis(out, 0, -1).astype(np.uint8))


__all__ = ["PRECISION_BITS", "PassOrder", "bicubic_coefficients", "coefficient_matrix", "resize_uint8", "shift_clip",
           "vertical_first"]
