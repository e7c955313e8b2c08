"""DINOv2 vision transformer (blocks and model), shared by the student encoder and the geometry teacher.

Parameter names follow facebookresearch/dinov2 (``cls_token``, ``pos_embed``, ``register_tokens``,
``mask_token``, ``patch_embed.proj``, ``blocks.{i}.{norm1,attn.qkv,attn.proj,ls1.gamma,norm2,mlp.fc1,
mlp.fc2,ls2.gamma}``, ``norm``), so an original ``dinov2_vit*14*_pretrain.pth`` state dict loads as-is;
conversion from other formats lives in ``wamcore.nn.dinov2_weights``.

Token layout after ``prepare_tokens``: ``[cls, reg x R, patches x (h*w)]`` (row-major patches), then
optional extra tokens (Latent-WAM's scene queries, paper §3.1) appended after the patches without any
position embedding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class DinoV2Spec:
    """Architecture of one DINOv2 variant (facebookresearch hub values)."""

    embed_dim: int
    depth: int
    num_heads: int
    mlp_ratio: float = 4.0
    patch_size: int = 14
    pretrain_img_size: int = 518  # pos_embed grid = 518 / 14 = 37
    num_register_tokens: int = 0
    # Interpolation of the pretrained 37x37 pos-embed grid; dinov2 uses offset 0.1 without antialias for
    # the plain models and offset 0.0 with antialias for the reg4 models.
    interpolate_offset: float = 0.1
    interpolate_antialias: bool = False
    layerscale_init: float = 1.0


DINOV2_SPECS: dict[str, DinoV2Spec] = {
    "vits14": DinoV2Spec(384, 12, 6),
    "vitb14": DinoV2Spec(768, 12, 12),
    "vitl14": DinoV2Spec(1024, 24, 16),
    "vits14_reg4": DinoV2Spec(384, 12, 6, num_register_tokens=4, interpolate_offset=0.0, interpolate_antialias=True),
    "vitb14_reg4": DinoV2Spec(768, 12, 12, num_register_tokens=4, interpolate_offset=0.0, interpolate_antialias=True),
    "vitl14_reg4": DinoV2Spec(1024, 24, 16, num_register_tokens=4, interpolate_offset=0.0, interpolate_antialias=True),
}


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, in_chans: int, embed_dim: int):
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (N, 3, H, W) -> (N, h*w, C)
        _, _, h, w = x.shape
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"image size {h}x{w} is not a multiple of the patch size {self.patch_size}")
        return self.proj(x).flatten(2).transpose(1, 2)


class LayerScale(nn.Module):
    """``x * gamma``; with ``in_input_dtype`` gamma is cast to x's dtype, so that a bf16 branch under autocast
    stays bf16 (an fp32 gamma would promote it, and with it the residual stream, to fp32)."""

    def __init__(self, dim: int, init_values: float, *, in_input_dtype: bool = False):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))
        self.in_input_dtype = in_input_dtype

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * (self.gamma.to(x.dtype) if self.in_input_dtype else self.gamma)


class Mlp(nn.Module):
    """fc1 -> GELU -> fc2 (the ViT feed-forward; parameter names ``fc1`` / ``fc2`` as DINOv2's and VGGT's);
    ``out_dim`` defaults to ``dim``."""

    def __init__(self, dim: int, hidden: int, out_dim: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim if out_dim is None else out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Attention(nn.Module):
    """Multi-head self-attention with a fused qkv projection (SDPA); optional qk-norm and RoPE hook."""

    def __init__(self, dim: int, num_heads: int, *, qk_norm: bool = False, bias: bool = True):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=bias)
        self.q_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)

    def qkv_heads(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)  # each (B, H, N, Dh)
        return self.q_norm(q), self.k_norm(k), v

    def forward(self, x: torch.Tensor, rope=None, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv_heads(x)
        if rope is not None:
            q, k = rope(q), rope(k)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))

    def attention_probs(self, x: torch.Tensor, rope=None) -> torch.Tensor:
        """Explicit softmax(QK^T/sqrt(d)) for visualisation only: (B, H, N, N)."""
        q, k, _ = self.qkv_heads(x)
        if rope is not None:
            q, k = rope(q), rope(k)
        return torch.softmax((q @ k.transpose(-2, -1)) * self.head_dim**-0.5, dim=-1)


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale (DINOv2 / VGGT style). ``residual_in_compute_dtype``: under
    autocast the residual stream keeps the dtype it comes in with (bf16 for the student encoder, whose tokens
    are cast at the input), instead of being promoted to fp32 by the fp32 LayerScale; without autocast (fp32)
    nothing changes."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        *,
        init_values: float | None = 1.0,
        qk_norm: bool = False,
        eps: float = 1e-6,
        residual_in_compute_dtype: bool = False,
    ):
        super().__init__()
        keep = residual_in_compute_dtype
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, num_heads, qk_norm=qk_norm)
        self.ls1 = LayerScale(dim, init_values, in_input_dtype=keep) if init_values else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values, in_input_dtype=keep) if init_values else nn.Identity()

    def forward(self, x: torch.Tensor, rope=None, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), rope=rope, attn_mask=attn_mask))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoVisionTransformer(nn.Module):
    """DINOv2 ViT. ``forward_tokens(x, extra)`` returns all final-normed tokens.

    ``residual_in_compute_dtype``: the cls/register/extra tokens and the position embedding are cast to the
    patch embedding's dtype and the blocks keep it (see ``Block``), so under bf16 autocast the residual stream
    is bf16 end to end (only LayerNorm computes its statistics in fp32). The student encoder trains this way
    (paper §4.1: BF16); the geometry teacher keeps the fp32 residual of its reference implementation."""

    def __init__(self, spec: DinoV2Spec, in_chans: int = 3, *, residual_in_compute_dtype: bool = False):
        super().__init__()
        self.spec = spec
        self.residual_in_compute_dtype = residual_in_compute_dtype
        d = spec.embed_dim
        self.embed_dim = d
        self.patch_size = spec.patch_size
        self.num_register_tokens = spec.num_register_tokens
        self.num_prefix_tokens = 1 + spec.num_register_tokens
        self.patch_embed = PatchEmbed(spec.patch_size, in_chans, d)
        grid = spec.pretrain_img_size // spec.patch_size
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, d))
        self.register_tokens = (
            nn.Parameter(torch.zeros(1, spec.num_register_tokens, d)) if spec.num_register_tokens else None
        )
        self.mask_token = nn.Parameter(torch.zeros(1, d))  # kept for checkpoint compatibility; unused
        self.blocks = nn.ModuleList(
            [Block(d, spec.num_heads, spec.mlp_ratio, init_values=spec.layerscale_init,
                   residual_in_compute_dtype=residual_in_compute_dtype) for _ in range(spec.depth)]
        )
        self.norm = nn.LayerNorm(d, eps=1e-6)
        self._init_weights()

    def _init_weights(self) -> None:
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        if self.register_tokens is not None:
            nn.init.normal_(self.register_tokens, std=1e-6)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def interpolate_pos_encoding(self, h: int, w: int) -> torch.Tensor:
        """Position embedding (1, 1 + h*w, D) for an h x w patch grid, resampled bicubically as DINOv2 does."""
        pos = self.pos_embed
        n_src = pos.shape[1] - 1
        if n_src == h * w and math.isqrt(n_src) == h == w:
            return pos
        m = math.isqrt(n_src)
        cls_pos, patch_pos = pos[:, :1], pos[:, 1:]
        patch_pos = patch_pos.reshape(1, m, m, -1).permute(0, 3, 1, 2).float()
        if self.spec.interpolate_offset:
            # facebookresearch/dinov2: scale factor computed with an offset to avoid floating point error.
            sh = (h + self.spec.interpolate_offset) / m
            sw = (w + self.spec.interpolate_offset) / m
            patch_pos = F.interpolate(
                patch_pos, scale_factor=(sh, sw), mode="bicubic", antialias=self.spec.interpolate_antialias
            )
        else:
            patch_pos = F.interpolate(patch_pos, size=(h, w), mode="bicubic", antialias=self.spec.interpolate_antialias)
        assert patch_pos.shape[-2:] == (h, w)
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, h * w, -1).to(pos.dtype)
        return torch.cat([cls_pos, patch_pos], dim=1)

    def prepare_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) normalised image -> (N, 1 + R + h*w, D)."""
        n, _, hh, ww = x.shape
        h, w = hh // self.patch_size, ww // self.patch_size
        tokens = self.patch_embed(x)
        dtype = self._residual_dtype(tokens)
        tokens = torch.cat([self.cls_token.to(dtype).expand(n, -1, -1), tokens], dim=1)
        tokens = tokens + self.interpolate_pos_encoding(h, w).to(dtype)
        if self.register_tokens is not None:
            tokens = torch.cat([tokens[:, :1], self.register_tokens.to(dtype).expand(n, -1, -1), tokens[:, 1:]], dim=1)
        return tokens

    def _residual_dtype(self, tokens: torch.Tensor) -> torch.dtype | None:
        """The dtype tokens joining the residual stream are cast to: ``tokens``' own with
        ``residual_in_compute_dtype``, else None (no cast: torch's type promotion, the reference behaviour)."""
        return tokens.dtype if self.residual_in_compute_dtype else None

    def forward_tokens(
        self,
        x: torch.Tensor,
        extra_tokens: torch.Tensor | None = None,
        *,
        return_attention_layers: int = 0,
    ):
        """Run the ViT on (N, 3, H, W) and return the final-normed tokens (N, P + h*w + E, D).

        ``extra_tokens`` (N, E, D) are appended after the patches and attend/are attended everywhere.
        With ``return_attention_layers = k > 0`` also returns the attention probabilities of the last k
        blocks as a list of (N, heads, T, T) tensors (computed explicitly, for visualisation only).
        """
        tokens = self.prepare_tokens(x)
        if extra_tokens is not None:
            tokens = torch.cat([tokens, extra_tokens.to(self._residual_dtype(tokens))], dim=1)
        attn_maps = []
        first_attn = len(self.blocks) - return_attention_layers
        for i, blk in enumerate(self.blocks):
            if return_attention_layers and i >= first_attn:
                assert isinstance(blk, Block)  # nn.ModuleList yields plain Modules to the type checker
                attn_maps.append(blk.attn.attention_probs(blk.norm1(tokens)))
            tokens = blk(tokens)
        tokens = self.norm(tokens)
        return (tokens, attn_maps) if return_attention_layers else tokens

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_tokens(x)


def build_dinov2(name: str, *, residual_in_compute_dtype: bool = False, **overrides) -> DinoVisionTransformer:
    """``build_dinov2("vitb14")``; ``overrides`` replace DinoV2Spec fields (e.g. depth for a tiny model)."""
    if name not in DINOV2_SPECS:
        raise ValueError(f"unknown DINOv2 variant {name!r}; known: {sorted(DINOV2_SPECS)}")
    spec = DINOV2_SPECS[name]
    if overrides:
        spec = DinoV2Spec(**{**spec.__dict__, **overrides})
    return DinoVisionTransformer(spec, residual_in_compute_dtype=residual_in_compute_dtype)
