"""Trajectory decoder (paper §3.4): K x n_p learnable pose queries, a transformer decoder cross-attending to
the current frame's world status, and an MLP to (x, y, heading) per pose. Candidate k belongs to driving
command k (left, forward, right, unknown); the current command's candidate is the plan. Poses are in the ego
frame of the current timestep (x forward, y left, heading in radians), as NAVSIM's targets.
"""

from __future__ import annotations

import torch
from torch import nn

from .blocks import MLP, TransformerDecoder
from .config import TrajectoryConfig


class TrajectoryDecoder(nn.Module):
    def __init__(self, config: TrajectoryConfig, *, latent_dim: int):
        super().__init__()
        self.config = config
        k, p = config.num_candidates, config.num_poses
        self.pose_queries = nn.Parameter(torch.empty(k * p, latent_dim))  # Q_tau (K * n_p, D_l)
        nn.init.trunc_normal_(self.pose_queries, std=0.02)
        self.decoder = TransformerDecoder(
            latent_dim, config.num_layers, config.num_heads, config.ffn_dim, config.dropout, config.norm_first
        )
        self.head = MLP(latent_dim, config.head_hidden_dim, 3)
        # Not persistent: it is the config's value, and checkpoints from before it existed load unchanged.
        self.register_buffer("pose_scale", torch.tensor(config.pose_scale), persistent=False)  # (3,)

    def forward(self, memory: torch.Tensor, command: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Args: memory (B, L, D_l) current world status (plus any extra key/value tokens); command (B,) long.

        Returns: candidates (B, K, n_p, 3) and the plan (B, n_p, 3) = candidates[b, command[b]].
        """
        b = memory.shape[0]
        k, p = self.config.num_candidates, self.config.num_poses
        queries = self.pose_queries.to(memory.dtype).unsqueeze(0).expand(b, -1, -1)  # (B, K*n_p, D)
        out = self.decoder(queries, memory)  # no masks: every pose query sees the whole current world status
        candidates = self.head(out).view(b, k, p, 3) * self.pose_scale.to(out.dtype)
        plan = candidates[torch.arange(b, device=candidates.device), command]
        return candidates, plan
