"""Spatial-Aware Compressive World Encoder (SCWE, paper §3.2).

DINOv2 ViT (wamcore.nn.dinov2) on ImageNet-normalised 224x448 crops; the pretrained 37x37 position embedding
is interpolated to the 16x32 patch grid inside the backbone. N learnable scene queries per camera (one set per
camera, the same for every frame) are appended after the patch tokens without position embedding and go
through every block. An MLP projects the query outputs and the patch outputs to D_l. The geometric projector
phi (D_l -> D_g) lives in the full model (it is a training-only head).

Token layout inside the backbone: ``[cls, (reg x R), patches x S, queries x N]``.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from wamcore.nn.dinov2 import IMAGENET_MEAN, IMAGENET_STD, build_dinov2
from wamcore.nn.dinov2_weights import load_dinov2_weights

from .blocks import MLP
from .config import EncoderConfig
from .errors import ModelInputError


class LoRALinear(nn.Module):
    """``base(x) + (alpha / r) * x A^T B^T`` with the base frozen; B starts at zero so the output is unchanged
    at initialisation (Hu et al. 2021)."""

    def __init__(self, base: nn.Linear, rank: int, alpha: float):
        super().__init__()
        self.base = base
        base.requires_grad_(False)
        self.lora_a = nn.Parameter(torch.empty(rank, base.in_features))
        self.lora_b = nn.Parameter(torch.zeros(base.out_features, rank))
        nn.init.kaiming_uniform_(self.lora_a, a=math.sqrt(5))
        self.scale = alpha / rank

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.base(x) + (x @ self.lora_a.t().to(x.dtype)) @ self.lora_b.t().to(x.dtype) * self.scale


class SceneEncoder(nn.Module):
    """SCWE: uint8 crops (F, M, H, W, 3) -> scene tokens (F, M, N, D_l) and patch tokens (F, M, S, D_l)."""

    pixel_mean: torch.Tensor  # buffers (register_buffer in __init__): ImageNet mean / std in 0..255
    pixel_std: torch.Tensor
    scene_queries: nn.Parameter | None

    def __init__(
        self,
        config: EncoderConfig,
        *,
        latent_dim: int,
        num_cameras: int,
        patch_outputs: bool = True,
        load_weights: bool = True,
    ):
        super().__init__()
        self.config = config
        self.num_cameras = num_cameras
        self.latent_dim = latent_dim
        self.grid_hw = config.grid_hw
        # bf16 residual stream under autocast (§4.1 trains in BF16); fp32 runs are unchanged.
        self.backbone = build_dinov2(config.backbone, residual_in_compute_dtype=True, **config.backbone_overrides())
        # mask_token is kept only so original checkpoints load; it is never used, and an unused parameter that
        # requires grad breaks DistributedDataParallel.
        self.backbone.mask_token.requires_grad_(False)
        if load_weights and config.pretrained_weights:
            # Handles the original .pth and the HF safetensors.
            load_dinov2_weights(self.backbone, config.pretrained_weights)
        d_e = self.backbone.embed_dim
        if config.use_scene_queries:
            # (M, N, D_e): one set per camera, shared over time (§3.2); no position embedding.
            self.scene_queries = nn.Parameter(torch.empty(num_cameras, config.num_scene_queries, d_e))
            nn.init.trunc_normal_(self.scene_queries, std=0.02)
        else:
            self.scene_queries = None
        self.projection = MLP(d_e, config.projection_hidden_dim, latent_dim, depth=2)
        # A separate patch MLP only where patch outputs are used (L_align, or no scene queries): a module that
        # never gets a gradient would break DistributedDataParallel.
        separate = not config.shared_projection and (patch_outputs or not config.use_scene_queries)
        self.patch_projection = MLP(d_e, config.projection_hidden_dim, latent_dim, depth=2) if separate else None
        if config.lora_rank:
            self._apply_lora(config.lora_rank, config.lora_alpha, config.lora_targets)
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1) * 255.0, persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1) * 255.0, persistent=False)

    def _apply_lora(self, rank: int, alpha: float, targets: tuple[str, ...]) -> None:
        # Table 5 "LoRA": the whole backbone is frozen, low-rank adapters are trained; the scene queries and the
        # projection MLP stay fully trainable (they are not part of the pretrained backbone).
        self.backbone.requires_grad_(False)
        for blk in self.backbone.blocks:
            for name in targets:
                parent = blk.attn if name in ("qkv", "proj") else blk.mlp
                setattr(parent, name, LoRALinear(getattr(parent, name), rank, alpha))

    @property
    def num_scene_queries(self) -> int:
        return 0 if self.scene_queries is None else self.scene_queries.shape[1]

    def normalize(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (K, H, W, 3) RGB -> float (K, 3, H, W) with ImageNet mean/std."""
        x = images.permute(0, 3, 1, 2).float()  # one copy; the rest in place (this is ~10% of a CPU step)
        return x.sub_(self.pixel_mean).div_(self.pixel_std)

    def forward(
        self, images: torch.Tensor, *, attention_layers: int = 0, return_patches: bool = True
    ) -> dict[str, torch.Tensor]:
        """Encode the M views of F frames.

        Args:
            images: uint8 (F, M, H, W, 3), cameras in the cache's order.
            attention_layers: k > 0 also returns scene-query -> patch attention of the last k blocks
                (computed explicitly, for visualisation only; the tokens are the same as without it).
            return_patches: project the patch outputs too (needed for L_align or without scene queries).

        Returns:
            ``patch_tokens`` (F, M, S, D_l) when asked or scene queries are off; ``scene_tokens`` (F, M, N, D_l)
            with scene queries;
            ``attention`` (F, M, k, heads, N, h, w) when requested.
        """
        if images.dtype != torch.uint8 or images.ndim != 5:
            raise ModelInputError("images", "uint8 (B, T, M, H, W, 3) crops", f"{images.dtype} {tuple(images.shape)}")
        f, m, h, w, c = images.shape
        if (h, w) != tuple(self.config.crop_hw) or c != 3 or m != self.num_cameras:
            raise ModelInputError(
                "images", f"{self.num_cameras} views of {tuple(self.config.crop_hw)} RGB",
                f"{m} views of {(h, w)} with {c} channels",
                "set model.num_cameras / model.encoder.crop_hw to the cache's",
            )
        x = self.normalize(images.reshape(f * m, h, w, c))  # (F*M, 3, H, W)
        extra = None
        if self.scene_queries is not None:
            extra = (self.scene_queries.unsqueeze(0).expand(f, -1, -1, -1)
                     .reshape(f * m, -1, self.scene_queries.shape[-1]))
        if attention_layers:
            if self.scene_queries is None:
                raise ValueError("attention maps need scene queries; model.encoder.use_scene_queries is false")
            tokens, attn = self.backbone.forward_tokens(x, extra, return_attention_layers=attention_layers)
        else:
            tokens = self.backbone.forward_tokens(x, extra)
        p = self.backbone.num_prefix_tokens
        gh, gw = self.grid_hw
        s = gh * gw
        out: dict[str, torch.Tensor] = {}
        if return_patches or self.scene_queries is None:
            patches = tokens[:, p : p + s]  # (F*M, S, D_e)
            patch_proj = self.patch_projection or self.projection
            out["patch_tokens"] = patch_proj(patches).view(f, m, s, self.latent_dim)
        if self.scene_queries is not None:
            queries = tokens[:, p + s :]  # (F*M, N, D_e)
            out["scene_tokens"] = self.projection(queries).view(f, m, -1, self.latent_dim)
        if attention_layers:
            n = self.num_scene_queries
            # rows: scene queries, columns: patches -> (F*M, k, heads, N, S)
            maps = torch.stack([a[:, :, p + s :, p : p + s] for a in attn], dim=1)
            out["attention"] = maps.reshape(f, m, attention_layers, -1, n, gh, gw)
        return out
