"""World status and the Dynamic Latent World Model (DLWM, paper §3.3).

World status of one frame (``L = M*N + 1`` tokens): the M x N scene tokens of its cameras, camera-major, then
one ego token from the ego status encoder. With T frames (0-based 0..T-1):

* key/value = world status of frames 0..T-2 (the paper's 1-based "1..T-1"), the online encoder's, teacher
  forced;
* T-1 blocks of learnable future queries; block i predicts frame i+1 (the paper's "2..T");
* self-attention over the queries and cross-attention to the key/value are frame-wise block-causal: inside a
  block attention is bidirectional, query block i sees query blocks <= i and key/value frames <= i;
* 3D-RoPE on queries and keys with positions (t, m, n): t the frame index (absolute, 0-based; for queries
  the frame they predict by default, see ``WorldModelConfig.query_time_index``), m the camera (the ego token
  uses m = M), n the token within its camera (the ego token uses n = 0). The head dimension (32 at the paper's
  256 / 8) is split t | m | n = 10 | 10 | 12 by default (``blocks.RoPE3D`` documents the pairing).

The targets (frames 1..T-1) come from the EMA copy of the encoder and ego encoder, owned by ``LatentWAM``.
"""

from __future__ import annotations

import torch
from torch import nn

from .blocks import MLP, RoPE3D, TransformerDecoder, activation, block_causal_mask
from .config import EgoConfig, WorldModelConfig


class EgoEncoder(nn.Module):
    """One linear layer + activation: ego status (..., 8) -> ego token (..., D_l) (§3.3)."""

    def __init__(self, config: EgoConfig, *, latent_dim: int):
        super().__init__()
        self.proj = nn.Linear(config.status_dim, latent_dim)
        self.act = activation(config.activation)

    def forward(self, ego_status: torch.Tensor) -> torch.Tensor:
        return self.act(self.proj(ego_status))


class EgoDecoders(nn.Module):
    """Command (logits over 4), velocity (2) and acceleration (2) from predicted ego tokens (§3.3)."""

    def __init__(self, config: EgoConfig, *, latent_dim: int):
        super().__init__()
        hid = config.decoder_hidden_dim
        self.command = MLP(latent_dim, hid, config.num_commands)
        self.velocity = MLP(latent_dim, hid, 2)
        self.acceleration = MLP(latent_dim, hid, 2)

    def forward(self, ego_tokens: torch.Tensor) -> dict[str, torch.Tensor]:  # (..., D_l)
        return {
            "ego_command_logits": self.command(ego_tokens),  # (..., 4); softmax lives in the CE loss
            "ego_velocity": self.velocity(ego_tokens),  # (..., 2)
            "ego_acceleration": self.acceleration(ego_tokens),  # (..., 2)
        }


def world_token_positions(num_cameras: int, tokens_per_camera: int) -> torch.Tensor:
    """(L, 2) (m, n) of the world status tokens: scene tokens camera-major, then the ego token at (M, 0)."""
    m = torch.arange(num_cameras).repeat_interleave(tokens_per_camera)
    n = torch.arange(tokens_per_camera).repeat(num_cameras)
    scene = torch.stack([m, n], dim=-1)
    ego = torch.tensor([[num_cameras, 0]])
    return torch.cat([scene, ego], dim=0)


class DynamicLatentWorldModel(nn.Module):
    """Block-causal transformer decoder predicting the world status of frames 1..T-1 from frames 0..T-2."""

    # buffers (register_buffer in __init__): RoPE tables of the query and key tokens, the block-causal mask
    q_cos: torch.Tensor
    q_sin: torch.Tensor
    k_cos: torch.Tensor
    k_sin: torch.Tensor
    causal_mask: torch.Tensor

    def __init__(
        self,
        config: WorldModelConfig,
        *,
        latent_dim: int,
        num_cameras: int,
        tokens_per_camera: int,
        rope_dims: tuple[int, int, int],
    ):
        super().__init__()
        self.config = config
        t = len(config.frame_offsets)
        self.num_frames = t
        self.tokens_per_frame = num_cameras * tokens_per_camera + 1
        length = self.tokens_per_frame
        self.future_queries = nn.Parameter(torch.empty(t - 1, length, latent_dim))  # Q_future ((T-1), L, D_l)
        nn.init.trunc_normal_(self.future_queries, std=0.02)
        self.decoder = TransformerDecoder(
            latent_dim, config.num_layers, config.num_heads, config.ffn_dim, config.dropout, config.norm_first
        )
        # Prediction head: the decoder output is layer-normed; the targets are MLP outputs of free scale
        # (I-JEPA's predictor likewise ends in norm + linear projection).
        self.head = nn.Linear(latent_dim, latent_dim)
        base_t, base_m, base_n = config.rope_bases  # the config checks there are three
        self.rope = RoPE3D(rope_dims, (base_t, base_m, base_n))

        mn = world_token_positions(num_cameras, tokens_per_camera)  # (L, 2)
        blocks = torch.arange(t - 1).repeat_interleave(length)  # block id of every query / key token
        q_time = blocks + (1 if config.query_time_index == "target" else 0)
        q_pos = torch.cat([q_time[:, None], mn.repeat(t - 1, 1)], dim=-1)  # (Lq, 3)
        k_pos = torch.cat([blocks[:, None], mn.repeat(t - 1, 1)], dim=-1)  # (Lk, 3); key frame j has t = j
        q_cos, q_sin = self.rope.cos_sin(q_pos)
        k_cos, k_sin = self.rope.cos_sin(k_pos)
        for name, value in (("q_cos", q_cos), ("q_sin", q_sin), ("k_cos", k_cos), ("k_sin", k_sin)):
            self.register_buffer(name, value, persistent=False)
        # Query block i and key frame j share block ids, so one rule gives both masks.
        self.register_buffer("causal_mask", block_causal_mask(blocks, blocks), persistent=False)  # (Lq, Lk)

    def forward(
        self, world_status: torch.Tensor, frame_valid: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Predict future world status.

        Args:
            world_status: (B, T, L, D_l) online world status of all T frames (frame T-1 is not read).
            frame_valid: (B, T) bool; invalid context frames are masked out of the cross-attention.

        Returns:
            predictions (B, T-1, L, D_l) for frames 1..T-1, and (B, T-1) bool: the target frame is valid and
            the prediction saw at least one valid context frame (use it to mask the losses).
        """
        b, t, length, d = world_status.shape
        assert t == self.num_frames and length == self.tokens_per_frame, (t, length)
        memory = world_status[:, : t - 1].reshape(b, (t - 1) * length, d)  # (B, Lk, D)
        queries = self.future_queries.to(memory.dtype).reshape(1, -1, d).expand(b, -1, -1)  # (B, Lq, D)
        causal = self.causal_mask
        if frame_valid is None:
            frame_valid = torch.ones(b, t, dtype=torch.bool, device=world_status.device)
        ctx_valid = frame_valid[:, : t - 1]  # (B, T-1)
        key_ok = ctx_valid.repeat_interleave(length, dim=1)  # (B, Lk)
        cross = causal.unsqueeze(0) & key_ok.unsqueeze(1)  # (B, Lq, Lk)
        # A query row with no valid key would make SDPA return NaN (and NaN gradients even where the loss is
        # masked): such rows fall back to their causal keys, whose tokens are zeroed first so that nothing of
        # an invalid frame reaches any prediction (also not through the self-attention of later blocks).
        # Their predictions are flagged invalid below.
        memory = torch.where(key_ok.unsqueeze(-1), memory, torch.zeros((), dtype=memory.dtype, device=memory.device))
        cross = torch.where(cross.any(-1, keepdim=True), cross, causal.unsqueeze(0)).unsqueeze(1)  # (B,1,Lq,Lk)
        out = self.decoder(
            queries, memory,
            self_mask=causal, cross_mask=cross,
            rope_q=(self.q_cos, self.q_sin), rope_k=(self.k_cos, self.k_sin),
        )
        pred = self.head(out).view(b, t - 1, length, d)
        seen_valid = ctx_valid.to(torch.int8).cummax(dim=1).values.bool()  # any valid context frame <= i
        return pred, frame_valid[:, 1:] & seen_valid
