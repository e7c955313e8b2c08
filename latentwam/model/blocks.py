"""Building blocks of the Latent-WAM heads: MLPs, 3D rotary position embedding, frame-wise block-causal
masks and a transformer decoder (self-attention, cross-attention, FFN) on scaled_dot_product_attention.

Mask convention everywhere: boolean, True = "may attend" (the SDPA convention).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

_ACTIVATIONS = {"gelu": nn.GELU, "relu": nn.ReLU, "silu": nn.SiLU}


def activation(name: str) -> nn.Module:
    return _ACTIVATIONS[name]()


class MLP(nn.Sequential):
    """``depth`` linear layers in_dim -> hidden -> ... -> out_dim with an activation between them."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int, depth: int = 2, act: str = "gelu"):
        dims = [in_dim] + [hidden_dim] * (depth - 1) + [out_dim]
        layers: list[nn.Module] = []
        for i in range(depth):
            layers.append(nn.Linear(dims[i], dims[i + 1]))
            if i < depth - 1:
                layers.append(activation(act))
        super().__init__(*layers)


# ---------------------------------------------------------------------------------------------------------
# 3D rotary position embedding (paper §3.3 "3D-RoPE")
# ---------------------------------------------------------------------------------------------------------


class RoPE3D(nn.Module):
    """Rotary embedding over three integer axes (time t, camera m, token n) that split the head dimension.

    Head-dim layout (``dims = (d_t, d_m, d_n)``, each even, sum = head dim; default 10/10/12 for Dh = 32):
    the head vector is rotated "split-half": channel ``i`` and channel ``i + Dh/2`` form one rotation pair,
    for ``i`` in ``[0, Dh/2)``. The Dh/2 pair angles are the concatenation
    ``[t * w_t (d_t/2 freqs) | m * w_m (d_m/2) | n * w_n (d_n/2)]`` with ``w_a[k] = base_a ** (-2k / d_a)``,
    so each pair turns with exactly one axis; bases (50, 10, 100) for (t, m, n) as in the paper. Because every
    pair is a plane rotation by ``pos_a * w``, ``<R(p) q, R(r) k>`` depends only on ``p - r`` per axis.
    """

    def __init__(self, dims: tuple[int, int, int], bases: tuple[float, float, float]):
        super().__init__()
        if any(d % 2 for d in dims):
            raise ValueError(f"RoPE axis dims {dims} must be even")
        self.dims = tuple(int(d) for d in dims)
        self.bases = tuple(float(b) for b in bases)
        self.head_dim = sum(self.dims)
        for axis, (d, base) in enumerate(zip(self.dims, self.bases)):
            inv = base ** (-torch.arange(0, d, 2, dtype=torch.float64) / d)
            self.register_buffer(f"inv_freq_{axis}", inv.float(), persistent=False)

    def angles(self, positions: torch.Tensor) -> torch.Tensor:
        """(..., 3) integer positions -> (..., Dh/2) rotation angles (float32)."""
        parts = [positions[..., a, None].float() * getattr(self, f"inv_freq_{a}") for a in range(3)]
        return torch.cat(parts, dim=-1)

    def cos_sin(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ang = self.angles(positions)
        return ang.cos(), ang.sin()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate (B, H, L, Dh) by per-position angles given as cos/sin of shape (L, Dh/2) (split-half pairs)."""
    half = x.shape[-1] // 2
    dt = torch.promote_types(x.dtype, torch.float32)  # rotate in >= fp32 also under bf16 autocast
    x1, x2, cos, sin = x[..., :half].to(dt), x[..., half:].to(dt), cos.to(dt), sin.to(dt)
    out = torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1)
    return out.to(x.dtype)


# ---------------------------------------------------------------------------------------------------------
# Masks (paper §3.3 "Teacher Forcing Attention Mask")
# ---------------------------------------------------------------------------------------------------------


def block_causal_mask(query_blocks: torch.Tensor, key_blocks: torch.Tensor) -> torch.Tensor:
    """(Lq,) and (Lk,) block ids -> (Lq, Lk) bool: a query sees keys of its own block and earlier blocks.

    Inside a block attention is bidirectional; across blocks only earlier blocks are visible.
    """
    return key_blocks[None, :] <= query_blocks[:, None]


# ---------------------------------------------------------------------------------------------------------
# Attention and decoder
# ---------------------------------------------------------------------------------------------------------


class MultiHeadAttention(nn.Module):
    """Multi-head attention (separate q / kv inputs) on ``F.scaled_dot_product_attention``.

    Parameter count equals ``nn.MultiheadAttention`` (4 D^2 + 4 D).
    """

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.dropout = dropout

    def forward(
        self,
        x: torch.Tensor,  # (B, Lq, D)
        memory: torch.Tensor,  # (B, Lk, D)
        mask: torch.Tensor | None = None,  # (Lq, Lk) or (B, 1, Lq, Lk) bool
        rope_q: tuple[torch.Tensor, torch.Tensor] | None = None,  # cos, sin (Lq, Dh/2)
        rope_k: tuple[torch.Tensor, torch.Tensor] | None = None,  # cos, sin (Lk, Dh/2)
    ) -> torch.Tensor:
        b, lq, d = x.shape
        lk = memory.shape[1]
        q = self.q(x).view(b, lq, self.num_heads, self.head_dim).transpose(1, 2)  # (B, H, Lq, Dh)
        k, v = self.kv(memory).view(b, lk, 2, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        if rope_q is not None:
            q = apply_rope(q, *rope_q)
        if rope_k is not None:
            k = apply_rope(k, *rope_k)
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )  # (B, H, Lq, Dh)
        return self.proj(out.transpose(1, 2).reshape(b, lq, d))


class DecoderLayer(nn.Module):
    """Transformer decoder layer: self-attention over the queries, cross-attention to the memory, FFN."""

    def __init__(self, dim: int, num_heads: int, ffn_dim: int, dropout: float = 0.0, norm_first: bool = True):
        super().__init__()
        self.norm_first = norm_first
        self.self_attn = MultiHeadAttention(dim, num_heads, dropout)
        self.cross_attn = MultiHeadAttention(dim, num_heads, dropout)
        self.ffn = nn.Sequential(
            nn.Linear(dim, ffn_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(ffn_dim, dim), nn.Dropout(dropout)
        )
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.norm3 = nn.LayerNorm(dim)

    def forward(self, x, memory, *, self_mask=None, cross_mask=None, rope_q=None, rope_k=None):
        if self.norm_first:
            h = self.norm1(x)
            x = x + self.self_attn(h, h, self_mask, rope_q, rope_q)
            x = x + self.cross_attn(self.norm2(x), memory, cross_mask, rope_q, rope_k)
            return x + self.ffn(self.norm3(x))
        x = self.norm1(x + self.self_attn(x, x, self_mask, rope_q, rope_q))
        x = self.norm2(x + self.cross_attn(x, memory, cross_mask, rope_q, rope_k))
        return self.norm3(x + self.ffn(x))


class TransformerDecoder(nn.Module):
    """A stack of DecoderLayers. The memory is layer-normed once at the input (it comes from MLP heads of
    arbitrary scale); pre-norm stacks end with a final LayerNorm."""

    def __init__(self, dim: int, num_layers: int, num_heads: int, ffn_dim: int, dropout: float = 0.0,
                 norm_first: bool = True):
        super().__init__()
        self.memory_norm = nn.LayerNorm(dim)
        self.layers = nn.ModuleList(
            [DecoderLayer(dim, num_heads, ffn_dim, dropout, norm_first) for _ in range(num_layers)]
        )
        self.norm = nn.LayerNorm(dim) if norm_first else nn.Identity()

    def forward(self, x, memory, *, self_mask=None, cross_mask=None, rope_q=None, rope_k=None):
        memory = self.memory_norm(memory)
        for layer in self.layers:
            x = layer(x, memory, self_mask=self_mask, cross_mask=cross_mask, rope_q=rope_q, rope_k=rope_k)
        return self.norm(x)
