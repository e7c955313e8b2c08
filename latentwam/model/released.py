"""The public Latent-WAM release's architecture (``model.variant: released``): ``ReleasedLatentWAM``.

Its ``state_dict()`` names every module but the backbone exactly as the release's ``model.safetensors`` does
(``scene_embeds``, ``dino_projector``, ``geometry_projector``, ``status_encoder``, ``waypoint_mode_ref``,
``mode_encoder``, ``keyval_embedding``, ``trajectory_queries``, ``trajectory_decoder``, ``trajectory_head``,
``world_queries``, ``temporal_world_model``, ``ego_status_decoder``); the backbone keeps our facebookresearch
DINOv2 names (``vision_encoder.blocks.0.attn.qkv.weight`` ...) and the EMA target is ``target_vision_encoder``.

What the release computes (B batch, T = 4 frames, V views, N scene tokens per view, D = latent_dim):

* Each crop is normalised as the release's Hugging Face DINOv2 processor normalises (``ReleasedConfig.
  image_transform``: ``none`` for a crop already cut as the processor cuts a raw frame, ``hf_processor`` for
  the processor's own resize and crop of the crop), then DINOv2 with N learnable scene queries per (time
  slot, view), and a projector on every output token.
* World status of a frame: [ego-status token, V x N scene tokens view-major] (status FIRST) plus a learned
  per-token embedding: (B, T, 1 + V*N, D).
* Trajectory: 4 x 8 learned queries (query = mode * 8 + pose) through torch's post-norm decoder on the
  current frame's status; heading = tanh * pi; the plan is the candidate of the driving command.
* World model: ONE post-norm RoPE decoder layer applied num_layers times (the release shares it), block
  masked: block i (predicting frame i + 1) sees key frame i only (block_diagonal) or frames <= i.
* Ego decoders on the predicted status token of each block; the EMA target is the backbone only, its tokens
  go through the online projector, status encoder and keyval embedding.

Batch contract and output names are those of ``LatentWAM`` (latentwam/model/latentwam.py), plus
``mode_logits`` (B, K). ``forward_release`` / ``predict_release`` take plain tensors and return the
release's own output names, for a parity check against the release.
"""

from __future__ import annotations

import copy
import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from wamcore.nn.dinov2 import IMAGENET_MEAN, IMAGENET_STD, DinoVisionTransformer, build_dinov2
from wamcore.nn.dinov2_weights import load_dinov2_weights
from wamcore.nn.pil_resize import center_crop_box, resize_planar, shortest_edge_size

from .batch_contract import check_batch_shapes, check_current_index
from .config import ModelConfig
from .trainable import compile_vit_blocks, decay_param_groups, ema_update_
from .errors import ModelInputError

HF_SHORTEST_EDGE = 256
"""The release's DINOv2 image processor resizes the shorter side to 256 before its centre crop."""


# ------------------------------------------------------------------------------------------------- input


def release_pixels(images: torch.Tensor, crop_hw: tuple[int, int],
                   transform: Literal["hf_processor", "none"]) -> torch.Tensor:
    """uint8 (K, H, W, 3) RGB -> float32 (K, 3, h, w) pixel values as the release's processor makes them.

    hf_processor: Pillow bicubic resize of the shorter side to 256 (448x224 -> 512x256), centre crop to
    ``crop_hw`` (rows 16:240, cols 32:480 there), then x/255 and ImageNet mean/std, each step with the
    processor's arithmetic (the rescale in float64 cast to float32, the normalisation in float32). The
    release's pinned environment predates Pillow 13, hence the horizontal-first pass order (the same pixels
    for this upsampling in every Pillow). none: x/255 and mean/std of the image as it is."""
    planes = images.permute(0, 3, 1, 2)  # (K, 3, H, W) uint8
    if transform == "hf_processor":
        h, w = int(images.shape[1]), int(images.shape[2])
        size = shortest_edge_size(h, w, HF_SHORTEST_EDGE)
        if size[0] < crop_hw[0] or size[1] < crop_hw[1]:
            raise ModelInputError("images", f"a size whose resize to shorter side {HF_SHORTEST_EDGE} covers the crop "
                                  f"{tuple(crop_hw)}", f"{(h, w)} -> {size}")
        box = center_crop_box(*size, crop_hw)
        values = resize_planar(planes, size, crop=box, order="horizontal_first")  # float64 integers
    elif transform == "none":
        values = planes.to(torch.float64)
    else:
        raise ValueError(f"unknown image transform {transform!r}")
    x = values.mul_(1.0 / 255.0).to(torch.float32)
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32, device=x.device).view(1, 3, 1, 1)
    return x.sub_(mean).div_(std)


# -------------------------------------------------------------------------------------------------- RoPE


def release_rope_tables(positions: torch.Tensor, dims: tuple[int, ...],
                        bases: tuple[float, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    """(L, 3) integer (time, view, token) positions -> float32 cos, sin (L, sum(dims)).

    The head dim is split in order [time | view | token] (8 | 8 | 16 at the release's size); a part of width
    n with base b turns at ``inv_freq = 1 / b ** (arange(0, n, 2) / n)`` with its own coordinate, its table
    duplicated (``cat(angles, angles)``) for the rotate-half pairing (element j with j + n/2)."""
    cos_parts, sin_parts = [], []
    for axis, (n, base) in enumerate(zip(dims, bases)):
        inv_freq = 1.0 / (base ** (torch.arange(0, n, 2, device=positions.device).float() / n))  # (n/2,)
        angles = positions[:, axis].float()[:, None] * inv_freq[None, :]  # (L, n/2)
        angles = torch.cat([angles, angles], dim=-1)  # (L, n)
        cos_parts.append(angles.cos())
        sin_parts.append(angles.sin())
    return torch.cat(cos_parts, dim=-1), torch.cat(sin_parts, dim=-1)


def rotate_half_parts(x: torch.Tensor, dims: tuple[int, ...]) -> torch.Tensor:
    """Rotate-half (NeoX style) within each part of the last axis: part [a, b] -> [-b, a]."""
    out = []
    for part in x.split(list(dims), dim=-1):
        half = part.shape[-1] // 2
        out.append(torch.cat([-part[..., half:], part[..., :half]], dim=-1))
    return torch.cat(out, dim=-1)


def apply_release_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor,
                       dims: tuple[int, ...]) -> torch.Tensor:
    """Rotate (B, H, L, Dh) by tables (L, Dh): ``x cos + rotate_half_parts(x) sin``, in >= float32 (the
    release casts the angles to the token dtype first, which under bf16 autocast costs precision)."""
    dt = torch.promote_types(x.dtype, torch.float32)
    xf = x.to(dt)
    return (xf * cos.to(dt) + rotate_half_parts(xf, dims) * sin.to(dt)).to(x.dtype)


def release_positions(time_indices: tuple[int, ...], num_views: int, tokens_per_view: int,
                      device: torch.device) -> torch.Tensor:
    """(len(time_indices) * (1 + V*N), 3) long: per frame block the status token at (t, 0, 0), then scene
    token s of view v at (t, v + 1, s + 1), view-major (the keyval token order)."""
    views = torch.arange(1, num_views + 1, device=device).repeat_interleave(tokens_per_view)
    tokens = torch.arange(1, tokens_per_view + 1, device=device).repeat(num_views)
    view_token = torch.cat([torch.zeros(1, 2, dtype=torch.long, device=device),
                            torch.stack([views, tokens], dim=-1)], dim=0)  # (L, 2)
    blocks = [torch.cat([torch.full((view_token.shape[0], 1), t, dtype=torch.long, device=device), view_token],
                        dim=-1) for t in time_indices]
    return torch.cat(blocks, dim=0)


def release_mask(num_blocks: int, block_len: int, kind: Literal["block_diagonal", "block_causal"],
                 device: torch.device) -> torch.Tensor:
    """Additive float32 (L, L) mask, 0 where allowed and -inf elsewhere: query block i sees key block i
    (block_diagonal, the released weights) or key blocks <= i (block_causal)."""
    blocks = torch.arange(num_blocks, device=device).repeat_interleave(block_len)
    if kind == "block_diagonal":
        allowed = blocks[None, :] == blocks[:, None]
    elif kind == "block_causal":
        allowed = blocks[None, :] <= blocks[:, None]
    else:
        raise ValueError(f"unknown attention mask {kind!r}")
    zeros = torch.zeros(allowed.shape, dtype=torch.float32, device=device)
    return zeros.masked_fill(~allowed, float("-inf"))


# ------------------------------------------------------------------------------------------- world model


class ReleasedRoPEAttention(nn.Module):
    """Multi-head attention with separate q/k/v/out projections; RoPE on q and k only."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.q_proj = nn.Linear(dim, dim)
        self.k_proj = nn.Linear(dim, dim)
        self.v_proj = nn.Linear(dim, dim)
        self.out_proj = nn.Linear(dim, dim)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:  # (B, L, D) -> (B, H, L, Dh)
        b, length, d = x.shape
        return x.view(b, length, self.num_heads, d // self.num_heads).transpose(1, 2)

    def forward(self, x: torch.Tensor, memory: torch.Tensor, mask: torch.Tensor,
                rope_q: tuple[torch.Tensor, torch.Tensor], rope_k: tuple[torch.Tensor, torch.Tensor],
                dims: tuple[int, ...]) -> torch.Tensor:
        q = apply_release_rope(self._heads(self.q_proj(x)), *rope_q, dims)
        k = apply_release_rope(self._heads(self.k_proj(memory)), *rope_k, dims)
        v = self._heads(self.v_proj(memory))
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask.to(q.dtype))  # (B, H, Lq, Dh)
        return self.out_proj(out.transpose(1, 2).flatten(2))


class ReleasedDecoderLayer(nn.Module):
    """Post-norm decoder layer with RoPE attention and a ReLU FFN (LayerNorm eps 1e-5)."""

    def __init__(self, dim: int, num_heads: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.self_attn = ReleasedRoPEAttention(dim, num_heads)
        self.cross_attn = ReleasedRoPEAttention(dim, num_heads)
        self.linear1 = nn.Linear(dim, ffn_dim)
        self.linear2 = nn.Linear(ffn_dim, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.norm3 = nn.LayerNorm(dim)
        self.dropout = nn.Dropout(dropout)  # no parameters; 0.0 in the release

    def forward(self, x: torch.Tensor, memory: torch.Tensor, mask: torch.Tensor,
                rope_q: tuple[torch.Tensor, torch.Tensor], rope_k: tuple[torch.Tensor, torch.Tensor],
                dims: tuple[int, ...]) -> torch.Tensor:
        x = self.norm1(x + self.dropout(self.self_attn(x, x, mask, rope_q, rope_q, dims)))
        x = self.norm2(x + self.dropout(self.cross_attn(x, memory, mask, rope_q, rope_k, dims)))
        return self.norm3(x + self.dropout(self.linear2(self.dropout(F.relu(self.linear1(x))))))


class ReleasedFutureDecoder(nn.Module):
    """The release registers ONE layer object ``num_layers`` times: ``state_dict()`` lists layers.0..n-1
    (the same tensors), ``parameters()`` yields them once, and loading writes each copy into the one layer."""

    def __init__(self, layer: ReleasedDecoderLayer, num_layers: int):
        super().__init__()
        self.layers = nn.ModuleList([layer for _ in range(num_layers)])

    def forward(self, x: torch.Tensor, memory: torch.Tensor, mask: torch.Tensor,
                rope_q: tuple[torch.Tensor, torch.Tensor], rope_k: tuple[torch.Tensor, torch.Tensor],
                dims: tuple[int, ...]) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x, memory, mask, rope_q, rope_k, dims)
        return x


class ReleasedTemporalWorldModel(nn.Module):
    """Future queries (B, (T-1)*L, D) x key/values of frames 0..T-2 (B, (T-1)*L, D) -> (B, (T-1)*L, D)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        wm, rel = config.world_model, config.released
        d = config.latent_dim
        self.future_decoder = ReleasedFutureDecoder(
            ReleasedDecoderLayer(d, wm.num_heads, wm.ffn_dim, wm.dropout), wm.num_layers)
        self.rope_dims = tuple(rel.rope_dims)
        self.rope_bases = tuple(rel.rope_bases)
        self.key_time_indices = tuple(rel.key_time_indices)
        self.query_time_indices = tuple(rel.query_time_indices)
        self.attention_mask: Literal["block_diagonal", "block_causal"] = rel.attention_mask
        self.num_views = config.num_cameras
        self.tokens_per_view = config.encoder.num_scene_queries

    def forward(self, queries: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        # Tables and mask are a few hundred numbers: built per call (cos/sin in float32), never stored.
        dev = memory.device
        q_pos = release_positions(self.query_time_indices, self.num_views, self.tokens_per_view, dev)  # (Lq, 3)
        k_pos = release_positions(self.key_time_indices, self.num_views, self.tokens_per_view, dev)  # (Lk, 3)
        rope_q = release_rope_tables(q_pos, self.rope_dims, self.rope_bases)
        rope_k = release_rope_tables(k_pos, self.rope_dims, self.rope_bases)
        block_len = 1 + self.num_views * self.tokens_per_view
        mask = release_mask(len(self.query_time_indices), block_len, self.attention_mask, dev)  # (Lq, Lk)
        return self.future_decoder(queries, memory, mask, rope_q, rope_k, self.rope_dims)


# ------------------------------------------------------------------------------------------------- heads


def _mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """Linear -> ReLU -> Linear (keys ``.0.*`` and ``.2.*``), the release's head MLP."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, out_dim))


class ReleasedTrajectoryHead(nn.Module):
    """Poses (x, y, tanh(h) * pi) per query and one mode logit per mode from its queries' mean."""

    def __init__(self, dim: int, hidden: int, num_modes: int, num_poses: int):
        super().__init__()
        self.num_modes, self.num_poses = num_modes, num_poses
        self._mlp = _mlp(dim, hidden, 3)
        self._cls_mlp = _mlp(dim, hidden, 1)

    def forward(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, K*P, D) decoded queries -> candidates (B, K, P, 3), mode logits (B, K)."""
        b, _, d = q.shape
        poses = self._mlp(q).view(b, self.num_modes, self.num_poses, 3)
        candidates = torch.cat([poses[..., :2], torch.tanh(poses[..., 2:]) * math.pi], dim=-1)
        logits = self._cls_mlp(q.view(b, self.num_modes, self.num_poses, d).mean(dim=2)).squeeze(-1)
        return candidates, logits


class ReleasedEgoStatusHead(nn.Module):
    """Command logits, velocity and acceleration from a predicted status token."""

    def __init__(self, dim: int, hidden: int, num_commands: int):
        super().__init__()
        self.cmd_decoder = _mlp(dim, hidden, num_commands)
        self.velocity_decoder = _mlp(dim, hidden, 2)
        self.acceleration_decoder = _mlp(dim, hidden, 2)

    def forward(self, status: torch.Tensor) -> dict[str, torch.Tensor]:  # (..., D)
        return {
            "ego_command_logits": self.cmd_decoder(status),  # (..., 4)
            "ego_velocity": self.velocity_decoder(status),  # (..., 2)
            "ego_acceleration": self.acceleration_decoder(status),  # (..., 2)
        }


# ------------------------------------------------------------------------------------------------- model


def build_release_backbone(config: ModelConfig, *, load_weights: bool) -> DinoVisionTransformer:
    """Our DINOv2 built as the paper's encoder builds it, with transformers' position-embedding
    interpolation (size-based bicubic, no antialias, no offset): the release runs HF ``Dinov2Model``."""
    enc = config.encoder
    backbone = build_dinov2(enc.backbone, residual_in_compute_dtype=True, interpolate_offset=0.0,
                            interpolate_antialias=False, **enc.backbone_overrides())
    # Never used (as in the release); an unused parameter that requires grad breaks DDP.
    backbone.mask_token.requires_grad_(False)
    if load_weights and enc.pretrained_weights:
        load_dinov2_weights(backbone, enc.pretrained_weights, interpolation="keep")
    return backbone


RELEASE_PATCH_START = 7
"""The release's teacher tokens (WorldMirror, 519 per view) start with 7 non-patch tokens."""


class ReleasedLatentWAM(nn.Module):
    """The public release's Latent-WAM; ``forward(batch)`` for training, ``plan(batch)`` for inference, with
    the contracts of ``LatentWAM`` (batch keys and shapes in latentwam/model/latentwam.py)."""

    def __init__(self, config: ModelConfig, *, load_weights: bool = True):
        super().__init__()
        if config.variant != "released":
            raise ValueError(f"ReleasedLatentWAM needs model.variant 'released', got {config.variant!r}")
        self.config = config
        rel, tr, d = config.released, config.trajectory, config.latent_dim
        t, v, n = config.num_frames, config.num_cameras, config.encoder.num_scene_queries
        queries = tr.num_candidates * tr.num_poses  # query index = mode * num_poses + pose
        length = config.tokens_per_frame  # 1 status + V*N scene tokens
        self.vision_encoder = build_release_backbone(config, load_weights=load_weights)
        d_e = self.vision_encoder.embed_dim
        self.scene_embeds = nn.Parameter(torch.randn(1, t, v, n, d_e) * 1e-6)  # (1, T, V, N, D_e): one set per slot
        hid = rel.projector_hidden_dim
        # The release's one transformer dropout (0.0) also sits in its projector.
        self.dino_projector = nn.Sequential(nn.Linear(d_e, hid), nn.LayerNorm(hid), nn.GELU(),
                                            nn.Dropout(config.world_model.dropout), nn.Linear(hid, d), nn.LayerNorm(d))
        geo = rel.geometry_hidden_dim
        self.geometry_projector = nn.Sequential(nn.Linear(d, geo), nn.LayerNorm(geo), nn.GELU(),
                                                nn.Linear(geo, config.geometry.teacher_feature_dim))
        self.status_encoder = nn.Linear(config.ego.status_dim, d)  # raw ego status, no normalisation
        self.waypoint_mode_ref = nn.Embedding(queries, d)
        self.mode_encoder = _mlp(d, rel.head_hidden_dim, d)
        self.keyval_embedding = nn.Embedding(length, d)
        self.trajectory_queries = nn.Embedding(queries, d)
        # torch's own decoder: post-norm, ReLU, 4 independent layers, no final norm (the release's).
        self.trajectory_decoder = nn.TransformerDecoder(
            nn.TransformerDecoderLayer(d_model=d, nhead=tr.num_heads, dim_feedforward=tr.ffn_dim, dropout=tr.dropout,
                                       batch_first=True), num_layers=tr.num_layers)
        self.trajectory_head = ReleasedTrajectoryHead(d, rel.head_hidden_dim, tr.num_candidates, tr.num_poses)
        self.world_queries = nn.Embedding((t - 1) * length, d)
        self.temporal_world_model = ReleasedTemporalWorldModel(config)
        self.ego_status_decoder = ReleasedEgoStatusHead(d, rel.ego_head_hidden_dim, config.ego.num_commands)
        # EMA target (the release's): the backbone only; its tokens use the online projector and embeddings.
        self.target_vision_encoder = copy.deepcopy(self.vision_encoder).requires_grad_(False)

    # ------------------------------------------------------------------------------------------------ input

    @property
    def backbone(self) -> DinoVisionTransformer:
        """The online DINOv2 backbone (``LatentWAM.backbone``'s counterpart)."""
        return self.vision_encoder

    @property
    def predicts_ego_status(self) -> bool:
        """The release always decodes the ego status of each predicted frame."""
        return True

    def check_batch(self, batch: dict, *, training: bool = True) -> None:
        """The whole input contract of ``forward`` (``training``) or ``plan``, including the values of
        ``current_index`` (a host read: call it on the CPU batch, as ``LatentWAM.check_batch``)."""
        self._check_batch(batch, need_features=training)
        check_current_index(batch, self.config)

    def _check_batch(self, batch: dict, *, need_features: bool) -> None:
        """Keys and shapes (``batch_contract.check_batch_shapes``) and the views (tensor metadata only)."""
        check_batch_shapes(batch, self.config, need_features=need_features)
        self._check_views(batch["images"].flatten(0, 1), any_size=False)

    def _check_views(self, images: torch.Tensor, *, any_size: bool) -> None:
        """uint8 (F, M, H, W, 3) in the model's camera count; H, W = crop_hw unless ``any_size`` (the
        processor then resizes and crops whatever it gets, as the release's does)."""
        cfg = self.config
        if images.dtype != torch.uint8 or images.ndim != 5:
            raise ModelInputError("images", "uint8 (..., M, H, W, 3) crops", f"{images.dtype} {tuple(images.shape)}")
        f, m, h, w, c = images.shape
        if c != 3 or m != cfg.num_cameras or (not any_size and (h, w) != tuple(cfg.encoder.crop_hw)):
            raise ModelInputError("images", f"{cfg.num_cameras} views of {tuple(cfg.encoder.crop_hw)} RGB",
                                  f"{m} views of {(h, w)} with {c} channels",
                                  "set model.num_cameras / model.encoder.crop_hw to the cache's")

    def pixels(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (K, H, W, 3) -> float32 (K, 3, h, w), the release's processor (``release_pixels``)."""
        h, w = self.config.encoder.crop_hw  # checked to be two in EncoderConfig
        return release_pixels(images, (h, w), self.config.released.image_transform)

    # ---------------------------------------------------------------------------------------------- pieces

    def _slot_queries(self, b: int, slots: slice) -> torch.Tensor:
        """Scene queries of time slots ``slots`` for a batch of b: (B * T' * V, N, D_e), order (b, t, v)."""
        q = self.scene_embeds[:, slots]  # (1, T', V, N, D_e)
        return q.expand(b, -1, -1, -1, -1).reshape(-1, *q.shape[-2:])

    def _encode(self, encoder: DinoVisionTransformer, pixels: torch.Tensor, queries: torch.Tensor, *,
                patches: bool, attention_layers: int = 0) -> tuple[torch.Tensor, torch.Tensor | None, list]:
        """pixels (K, 3, H, W), scene queries (K, N, D_e) -> projected scene tokens (K, N, D_l), projected
        patch tokens (K, S, D_l) when ``patches``, and the last ``attention_layers`` blocks' attention."""
        # The release puts the scene queries before CLS; forward_tokens appends them after the patches. The
        # ViT blocks are permutation-equivariant over tokens (the position embedding is added before, and the
        # queries get none), so both give the same values up to float summation order.
        if attention_layers:
            tokens, attn = encoder.forward_tokens(pixels, queries, return_attention_layers=attention_layers)
        else:
            tokens, attn = encoder.forward_tokens(pixels, queries), []
        p, n = encoder.num_prefix_tokens, queries.shape[1]
        s = tokens.shape[1] - p - n
        if patches:  # the release projects every token; CLS output is never used
            projected = self.dino_projector(tokens[:, p:])  # (K, S + N, D_l)
            return projected[:, s:], projected[:, :s], attn
        return self.dino_projector(tokens[:, p + s :]), None, attn

    def _keyval(self, scene: torch.Tensor, ego_status: torch.Tensor) -> torch.Tensor:
        """Scene tokens (B, T', V*N, D) view-major + ego status (B, T', 8) -> world status (B, T', L, D):
        [status token, scene tokens] + the learned per-token embedding."""
        status = self.status_encoder(ego_status.to(self.status_encoder.weight.dtype))  # (B, T', D)
        return torch.cat([status.unsqueeze(2), scene], dim=2) + self.keyval_embedding.weight

    def _trajectory(self, memory: torch.Tensor,
                    command: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Current world status (B, L, D) + command (B,) -> candidates (B, K, P, 3), plan (B, P, 3), mode
        logits (B, K)."""
        b, d = memory.shape[0], memory.shape[-1]
        tr = self.config.trajectory
        modes = self.mode_encoder(self.waypoint_mode_ref.weight.view(tr.num_candidates, tr.num_poses, d))
        queries = (self.trajectory_queries.weight + modes.reshape(-1, d)).unsqueeze(0).expand(b, -1, -1)
        candidates, logits = self.trajectory_head(self.trajectory_decoder(queries, memory))
        plan = candidates[torch.arange(b, device=candidates.device), command]
        return candidates, plan, logits

    def _world_valid(self, frame_mask: torch.Tensor) -> torch.Tensor:
        """(B, T) bool -> (B, T-1): the target frame is valid and so is a context frame its block sees."""
        ctx = frame_mask[:, :-1]
        if self.config.released.attention_mask == "block_causal":
            ctx = ctx.to(torch.int8).cummax(dim=1).values.bool()  # any valid frame <= i
        return frame_mask[:, 1:] & ctx

    # --------------------------------------------------------------------------------------------- forward

    def _train_outputs(self, images: torch.Tensor, ego_status: torch.Tensor,
                       command: torch.Tensor) -> dict[str, torch.Tensor]:
        """All T frames (B, T, V, H, W, 3) + ego status (B, T, 8) + command (B,) -> the training outputs."""
        b, t, v = images.shape[:3]
        cur = self.config.current_index
        pixels = self.pixels(images.flatten(0, 2))  # (B*T*V, 3, h, w)
        queries = self._slot_queries(b, slice(None))  # slot t for frame t
        scene, patches, _ = self._encode(self.vision_encoder, pixels, queries, patches=True)
        assert patches is not None
        d = scene.shape[-1]
        keyval = self._keyval(scene.reshape(b, t, -1, d), ego_status)  # (B, T, L, D)
        # The release also decodes the other frames' trajectories and throws them away; per frame the
        # decoder is independent, so the current frame alone gives the same plan.
        candidates, plan, logits = self._trajectory(keyval[:, cur], command)
        out = {"trajectory": plan, "trajectory_candidates": candidates, "mode_logits": logits}
        out["geometry_pred"] = self.geometry_projector(patches).view(b, t, v, patches.shape[1], -1)
        out["geometry_frames"] = torch.arange(t, device=images.device)
        world_q = self.world_queries.weight.unsqueeze(0).expand(b, -1, -1)  # (B, (T-1)*L, D)
        pred = self.temporal_world_model(world_q, keyval[:, :-1].flatten(1, 2))  # key/values of frames 0..T-2
        out["world_pred"] = pred.view(b, t - 1, keyval.shape[2], -1)
        with torch.no_grad():  # EMA backbone, online projector / status encoder / embedding, frames 1..T-1
            future = pixels.unflatten(0, (b, t, v))[:, 1:].flatten(0, 2)
            future_q = queries.unflatten(0, (b, t, v))[:, 1:].flatten(0, 2).detach()
            target, _, _ = self._encode(self.target_vision_encoder, future, future_q, patches=False)
            out["world_target"] = self._keyval(target.reshape(b, t - 1, -1, d), ego_status[:, 1:]).detach()
        out.update(self.ego_status_decoder(out["world_pred"][:, :, 0]))  # predicted status tokens
        return out

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        """Training forward: the outputs of ``LatentWAM.forward`` (``trajectory`` (B, P, 3),
        ``trajectory_candidates`` (B, K, P, 3), ``geometry_pred`` (B, T, V, S, D_g), ``geometry_frames`` (T,),
        ``world_pred`` / ``world_target`` (B, T-1, L, D) with the status token FIRST, ``world_valid``
        (B, T-1), ``ego_command_logits`` (B, T-1, 4), ``ego_velocity`` / ``ego_acceleration`` (B, T-1, 2)) and
        ``mode_logits`` (B, K)."""
        self._check_batch(batch, need_features=True)
        out = self._train_outputs(batch["images"], batch["ego_status"], batch["command"])
        out["world_valid"] = self._world_valid(batch["frame_mask"].bool())
        return out

    def plan(self, batch: dict, *, attention_layers: int = 0) -> dict[str, torch.Tensor]:
        """Inference from the current frame (scene-query slot ``current_index``): ``trajectory`` (B, P, 3),
        ``trajectory_candidates`` (B, K, P, 3), ``mode_logits`` (B, K) and, with ``attention_layers = k > 0``,
        ``attention`` (B, M, k, heads, N, h, w) as ``LatentWAM.plan``."""
        self._check_batch(batch, need_features=False)
        cur = self.config.current_index
        return self._plan_frame(batch["images"][:, cur], batch["ego_status"][:, cur], batch["command"],
                                attention_layers=attention_layers)

    def plan_current(self, images: torch.Tensor, ego_status: torch.Tensor,
                     command: torch.Tensor) -> dict[str, torch.Tensor]:
        """``plan`` from the current frame alone: ``images`` uint8 (B, M, H, W, 3), ``ego_status`` (B, 8),
        ``command`` long (B,)."""
        cfg = self.config
        self._check_views(images, any_size=False)
        b = images.shape[0]
        if tuple(ego_status.shape) != (b, cfg.ego.status_dim):
            raise ModelInputError("ego_status", str((b, cfg.ego.status_dim)), str(tuple(ego_status.shape)))
        if tuple(command.shape) != (b,):
            raise ModelInputError("command", str((b,)), str(tuple(command.shape)))
        return self._plan_frame(images, ego_status, command)

    def _plan_frame(self, images: torch.Tensor, ego_status: torch.Tensor, command: torch.Tensor, *,
                    attention_layers: int = 0) -> dict[str, torch.Tensor]:
        """One frame's views (B, V, H, W, 3) + its status (B, 8) + command (B,) -> the plan."""
        b, v = images.shape[:2]
        cur = self.config.current_index
        queries = self._slot_queries(b, slice(cur, cur + 1))
        scene, _, attn = self._encode(self.vision_encoder, self.pixels(images.flatten(0, 1)), queries,
                                      patches=False, attention_layers=attention_layers)
        keyval = self._keyval(scene.reshape(b, 1, -1, scene.shape[-1]), ego_status[:, None])  # (B, 1, L, D)
        candidates, plan, logits = self._trajectory(keyval[:, 0], command)
        out = {"trajectory": plan, "trajectory_candidates": candidates, "mode_logits": logits}
        if attention_layers:
            out["attention"] = self._attention(attn, queries.shape[1]).unflatten(0, (b, v))
        return out

    def _attention(self, attn: list[torch.Tensor], n: int) -> torch.Tensor:
        """Backbone attention probabilities (K, heads, tokens, tokens) per block -> scene-query -> patch maps
        (K, k, heads, N, h, w) in our token layout [cls, patches, queries]."""
        p = self.vision_encoder.num_prefix_tokens
        gh, gw = self.config.encoder.grid_hw
        s = gh * gw
        maps = torch.stack([a[:, :, p + s :, p : p + s] for a in attn], dim=1)  # (K, k, heads, N, S)
        return maps.reshape(*maps.shape[:4], gh, gw)

    @torch.no_grad()
    def attention_maps(self, batch: dict, *, num_layers: int = 1, all_frames: bool = False) -> torch.Tensor:
        """Scene-query -> patch attention (B, T', M, k, heads, N, h, w) of the last k backbone blocks, for the
        current frame (T' = 1) or all frames (each with its own scene-query slot)."""
        self._check_batch(batch, need_features=False)
        images = batch["images"]
        cur = self.config.current_index
        slots = slice(None) if all_frames else slice(cur, cur + 1)
        frames = images[:, slots]  # (B, T', V, H, W, 3)
        queries = self._slot_queries(images.shape[0], slots)
        _, _, attn = self._encode(self.vision_encoder, self.pixels(frames.flatten(0, 2)), queries, patches=False,
                                  attention_layers=num_layers)
        return self._attention(attn, queries.shape[1]).unflatten(0, frames.shape[:3])

    # ------------------------------------------------------------------------------- the release's names

    def forward_release(self, images: torch.Tensor, ego_status: torch.Tensor,
                        teacher_tokens: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """The release's training forward on plain tensors, with its output names: ``images`` uint8
        (B, T, V, H, W, 3), ``ego_status`` (B, T, 8), ``teacher_tokens`` float32 (B, T, V, 7 + S, D_g) or None.
        The command is the argmax of the current frame's command one-hot, as the release takes it."""
        cfg = self.config
        if images.ndim != 6 or images.shape[1] != cfg.num_frames:
            raise ModelInputError("images", f"uint8 (B, {cfg.num_frames}, V, H, W, 3)", str(tuple(images.shape)))
        self._check_views(images.flatten(0, 1), any_size=cfg.released.image_transform == "hf_processor")
        b, t = images.shape[:2]
        if tuple(ego_status.shape) != (b, t, cfg.ego.status_dim):
            raise ModelInputError("ego_status", str((b, t, cfg.ego.status_dim)), str(tuple(ego_status.shape)))
        command = ego_status[:, cfg.current_index, : cfg.ego.num_commands].argmax(-1)
        out = self._train_outputs(images, ego_status, command)
        result = {
            "trajectory": out["trajectory"], "all_trajectories": out["trajectory_candidates"],
            "mode_logits": out["mode_logits"], "geometry_feature_align": out["geometry_pred"],
            "wm_next_latent": out["world_pred"], "gt_next_latent": out["world_target"],
            "cmd_pred": out["ego_command_logits"], "velocity_pred": out["ego_velocity"],
            "acceleration_pred": out["ego_acceleration"],
        }
        if teacher_tokens is not None:
            want = (*out["geometry_pred"].shape[:3], RELEASE_PATCH_START + out["geometry_pred"].shape[3],
                    cfg.geometry.teacher_feature_dim)
            if tuple(teacher_tokens.shape) != want:
                raise ModelInputError("teacher_tokens", f"{want} (B, T, V, 7 + S, D_g)",
                                      str(tuple(teacher_tokens.shape)))
            result["geometry_feature_gt"] = teacher_tokens[..., RELEASE_PATCH_START:, :]
        return result

    def predict_release(self, images: torch.Tensor, ego_status: torch.Tensor) -> dict[str, torch.Tensor]:
        """The release's inference on plain tensors: ``images`` uint8 (B, V, H, W, 3), ``ego_status`` (B, 8)
        -> ``trajectory`` (B, P, 3), ``all_trajectories`` (B, K, P, 3), ``mode_logits`` (B, K)."""
        cfg = self.config
        self._check_views(images, any_size=cfg.released.image_transform == "hf_processor")
        want = (images.shape[0], cfg.ego.status_dim)
        if tuple(ego_status.shape) != want:
            raise ModelInputError("ego_status", str(want), str(tuple(ego_status.shape)))
        out = self._plan_frame(images, ego_status, ego_status[:, : cfg.ego.num_commands].argmax(-1))
        return {"trajectory": out["trajectory"], "all_trajectories": out["trajectory_candidates"],
                "mode_logits": out["mode_logits"]}

    # ------------------------------------------------------------------------------------------------- EMA

    def _ema_pairs(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        return list(self.target_vision_encoder.parameters()), list(self.vision_encoder.parameters())

    def update_ema(self, momentum: float) -> None:
        """target <- momentum * target + (1 - momentum) * online, for the backbone only (the release's EMA)."""
        ema_update_(*self._ema_pairs(), momentum)

    @torch.no_grad()
    def reset_target(self) -> None:
        """Copy the online backbone into the target (e.g. after loading weights that lack the target, as
        the release's public file does)."""
        target, online = self._ema_pairs()
        torch._foreach_copy_(target, online)

    def compile_blocks(self, *, backend: str = "inductor") -> None:
        """torch.compile every ViT block in place, fullgraph (``trainable.compile_vit_blocks``)."""
        compile_vit_blocks(self, backend=backend)

    # ----------------------------------------------------------------------------------------- optimisation

    def optimizer_param_groups(self, weight_decay: float) -> list[dict]:
        """Trainable parameters in two AdamW groups, ``LatentWAM``'s rule (``trainable.decay_param_groups``):
        position embedding and learnable tokens / queries / embeddings not decayed."""
        return decay_param_groups(self.named_parameters(), weight_decay, (
            "pos_embed", "cls_token", "scene_embeds", "queries", "waypoint_mode_ref", "keyval_embedding"))
