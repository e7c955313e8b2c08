"""Pillow's uint8 BICUBIC resize in torch, bit-identical to ``PIL.Image.resize(size, Image.BICUBIC)``.

Hugging Face image processors resize with Pillow, so a model trained behind one sees Pillow's exact pixels.
This module computes the same pixels on any torch device, as two matrix products, without a host round trip.

What Pillow does for 8-bit images (``reducing_gap=None``, the whole image as the box):

* For each axis it precomputes separable filter coefficients in double precision: the bicubic kernel with
  a = -0.5 and support 2, widened by the scale factor when downsampling (``filterscale = max(in/out, 1)``);
  output pixel ``i`` is centred at ``(i + 0.5) * in/out``, reads the input window
  ``[int(center - support + 0.5), int(center + support + 0.5))`` clipped to the image, weights
  ``filter((j - center + 0.5) / filterscale)`` normalised to sum 1.
* The coefficients become fixed point with 22 fractional bits (32 - 8 - 2), rounded half away from zero.
* Each pass works on integers: the sum of pixel x coefficient starts at ``1 << 21`` (rounding), is shifted
  right by 22 and clipped to 0..255, so the image between the two passes is uint8 again. An axis whose size
  does not change is not resampled.
* Pass order: Pillow before 13 always resamples horizontally first. Pillow 13 resamples vertically first when
  the height shrinks and loses more than twice as many pixels as the width does (``in_h - out_h > 2 * (in_w -
  out_w)``); otherwise horizontally first. That rule was measured against Pillow 13.0 on random sizes (the
  tests check it); upsampling the height, as the Latent-WAM release's 224x448 -> 256x512 does, is horizontal
  first in every version.

Here the fixed-point coefficients of an axis form an integer-valued float64 matrix (out, in), zero outside
each output pixel's window; a pass is one matmul. Every product and partial sum is an integer below 2^53, so
float64 arithmetic is exact in any summation order (also in cuBLAS), and ``floor(sum / 2^22)`` clipped to
0..255 is Pillow's shift and clip.
"""

from __future__ import annotations

import torch

from wamcore.pil_bicubic import PRECISION_BITS, PassOrder, bicubic_coefficients, coefficient_matrix, vertical_first
# bicubic_coefficients and vertical_first are re-exported (__all__): they are wamcore.pil_bicubic's, torch-free.

_MATRICES: dict[tuple[int, int, int, int, str], torch.Tensor] = {}


def bicubic_matrix(in_size: int, out_size: int, *, rows: slice = slice(None),
                   device: torch.device | str | None = None) -> torch.Tensor:
    """float64 (out', in) matrix of Pillow's fixed-point coefficients (integers) for the output pixels
    ``rows``, zero outside each pixel's window; cached per size, rows and device."""
    start, stop, step = rows.indices(out_size)
    if step != 1 or stop <= start:
        raise ValueError(f"rows must be a non-empty contiguous slice, got {rows}")
    dev = torch.device("cpu") if device is None else torch.device(device)
    key = (in_size, out_size, start, stop, str(dev))
    mat = _MATRICES.get(key)
    if mat is None:
        mat = torch.from_numpy(coefficient_matrix(in_size, out_size, start, stop).copy()).to(dev)
        _MATRICES[key] = mat
    return mat


def _shift_clip(acc: torch.Tensor) -> torch.Tensor:
    """Pillow's rounding, shift and clip of the integer sums: floor((acc + 2^21) / 2^22) in 0..255."""
    return acc.add_(float(1 << (PRECISION_BITS - 1))).div_(float(1 << PRECISION_BITS)).floor_().clamp_(0.0, 255.0)


def resize_planar(
    x: torch.Tensor,
    size: tuple[int, int],
    *,
    crop: tuple[int, int, int, int] | None = None,
    order: PassOrder = "pillow13",
) -> torch.Tensor:
    """Pillow bicubic resize of planes (..., H, W) holding 0..255 values (uint8 or any real dtype) to
    ``size`` = (h, w); returns float64 (..., h, w) with integer values 0..255.

    ``crop`` = (top, left, height, width) computes only that window of the resized image (the same pixels as
    resizing and then slicing: every output pixel depends only on its own row and column of coefficients).
    ``order``: which Pillow generation's pass order to reproduce (``PassOrder``)."""
    in_h, in_w = int(x.shape[-2]), int(x.shape[-1])
    out_h, out_w = int(size[0]), int(size[1])
    top, left, ch, cw = (0, 0, out_h, out_w) if crop is None else crop
    if top < 0 or left < 0 or top + ch > out_h or left + cw > out_w or ch < 1 or cw < 1:
        raise ValueError(f"crop {crop} is not inside the resized size {(out_h, out_w)}")

    def horizontal(y: torch.Tensor) -> torch.Tensor:  # (..., rows, in_w) -> (..., rows, cw)
        if out_w == in_w:  # Pillow skips an axis that keeps its size
            return y[..., left : left + cw]
        return _shift_clip(y @ bicubic_matrix(in_w, out_w, rows=slice(left, left + cw), device=x.device).T)

    def vertical(y: torch.Tensor) -> torch.Tensor:  # (..., in_h, cols) -> (..., ch, cols)
        if out_h == in_h:
            return y[..., top : top + ch, :]
        return _shift_clip(bicubic_matrix(in_h, out_h, rows=slice(top, top + ch), device=x.device) @ y)

    y = x.to(torch.float64)
    if vertical_first((in_h, in_w), (out_h, out_w), order):
        return horizontal(vertical(y))
    return vertical(horizontal(y))


def pil_resize(images: torch.Tensor, size: tuple[int, int], *, order: PassOrder = "pillow13") -> torch.Tensor:
    """uint8 (..., H, W, C) channel-last images -> uint8 (..., h, w, C), the pixels of
    ``np.asarray(Image.fromarray(img).resize((w, h), Image.BICUBIC))`` for each image."""
    if images.dtype != torch.uint8 or images.ndim < 3:
        raise ValueError(f"expected uint8 (..., H, W, C) images, got {images.dtype} {tuple(images.shape)}")
    planes = images.movedim(-1, -3)  # (..., C, H, W)
    out = resize_planar(planes, size, order=order)
    return out.to(torch.uint8).movedim(-3, -1).contiguous()


def shortest_edge_size(height: int, width: int, shortest_edge: int) -> tuple[int, int]:
    """(h, w) after resizing the shorter side to ``shortest_edge`` keeping the aspect ratio, the long side
    truncated to an integer (Hugging Face's ``get_resize_output_image_size`` with ``default_to_square=False``)."""
    short, long = (width, height) if width <= height else (height, width)
    new_long = int(shortest_edge * long / short)
    return (new_long, shortest_edge) if width <= height else (shortest_edge, new_long)


def center_crop_box(height: int, width: int, crop_hw: tuple[int, int]) -> tuple[int, int, int, int]:
    """(top, left, height, width) of a centred crop, offsets rounded down as Hugging Face's ``center_crop``."""
    ch, cw = crop_hw
    if ch > height or cw > width:
        raise ValueError(f"crop {crop_hw} is larger than the image {(height, width)}")
    return (height - ch) // 2, (width - cw) // 2, ch, cw


__all__ = [
    "PRECISION_BITS",
    "PassOrder",
    "bicubic_coefficients",
    "bicubic_matrix",
    "center_crop_box",
    "pil_resize",
    "resize_planar",
    "shortest_edge_size",
    "vertical_first",
]
