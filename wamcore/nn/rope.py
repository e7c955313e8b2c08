"""2-D rotary position embedding (RoPE) on (row, column) patch positions, as used by VGGT / WorldMirror.

Convention (read from facebookresearch/vggt ``vggt/layers/rope.py``, reimplemented here):

* the head dimension ``Dh`` is split in two halves: the first half is rotated by the row (y) position,
  the second half by the column (x) position;
* within each half of size ``d = Dh / 2`` the frequencies are ``base ** (-(0, 2, ..., d-2) / d)`` and the
  rotation is the "rotate-half" form ``x * cos + rotate_half(x) * sin`` with the angle table duplicated
  (``cat(angles, angles)``);
* patches get positions ``(y + 1, x + 1)`` and special tokens ``(0, 0)`` (done by the caller).

The tables are computed in float32 and cast to the query/key dtype when applied.
"""

from __future__ import annotations

import torch


class RopeTables:
    """Precomputed cos/sin for one token layout; ``tables(q)`` rotates q or k of shape (N, heads, T, Dh)."""

    def __init__(self, cos: torch.Tensor, sin: torch.Tensor):
        self.cos = cos  # (T, Dh) float32
        self.sin = sin  # (T, Dh) float32

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-2:] != self.cos.shape:
            raise ValueError(f"RoPE tables are for (T, Dh) = {tuple(self.cos.shape)}, got {tuple(x.shape[-2:])}")
        cos, sin = self.cos.to(x.dtype), self.sin.to(x.dtype)
        return x * cos + _rotate_half_per_axis(x) * sin

    def repeat(self, times: int) -> "RopeTables":
        """Tables for ``times`` copies of the layout concatenated along the token axis (global attention)."""
        return RopeTables(self.cos.repeat(times, 1), self.sin.repeat(times, 1))


def _rotate_half_per_axis(x: torch.Tensor) -> torch.Tensor:
    # (.., Dh) = [y1, y2, x1, x2] quarters -> [-y2, y1, -x2, x1]
    y1, y2, x1, x2 = x.chunk(4, dim=-1)
    return torch.cat((-y2, y1, -x2, x1), dim=-1)


class Rope2D:
    """2-D RoPE with base frequency ``frequency`` (VGGT / WorldMirror use 100)."""

    def __init__(self, frequency: float = 100.0):
        if frequency <= 0:
            raise ValueError(f"RoPE frequency must be positive, got {frequency}")
        self.frequency = float(frequency)

    def tables(self, positions: torch.Tensor, head_dim: int) -> RopeTables:
        """``positions`` (T, 2) integer (row, col) -> tables for a (N, heads, T, head_dim) query/key."""
        if head_dim % 4:
            raise ValueError(f"2-D RoPE needs a head dimension divisible by 4, got {head_dim}")
        if positions.ndim != 2 or positions.shape[-1] != 2:
            raise ValueError(f"positions must be (T, 2), got {tuple(positions.shape)}")
        d = head_dim // 2
        inv_freq = 1.0 / (
            self.frequency ** (torch.arange(0, d, 2, device=positions.device, dtype=torch.float32) / d)
        )  # (d/2,)
        parts_cos, parts_sin = [], []
        for axis in (0, 1):  # row half first, then column half
            ang = positions[:, axis].to(torch.float32)[:, None] * inv_freq[None, :]  # (T, d/2)
            ang = torch.cat((ang, ang), dim=-1)  # (T, d)
            parts_cos.append(ang.cos())
            parts_sin.append(ang.sin())
        return RopeTables(torch.cat(parts_cos, dim=-1), torch.cat(parts_sin, dim=-1))


def grid_positions(h: int, w: int, num_special: int, device=None) -> torch.Tensor:
    """(num_special + h*w, 2) positions: special tokens at (0, 0), patches row-major at (y + 1, x + 1)."""
    ys = torch.arange(h, device=device).repeat_interleave(w)
    xs = torch.arange(w, device=device).repeat(h)
    patches = torch.stack([ys, xs], dim=-1) + (1 if num_special > 0 else 0)
    special = torch.zeros(num_special, 2, dtype=patches.dtype, device=device)
    return torch.cat([special, patches], dim=0)
