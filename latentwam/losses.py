"""Latent-WAM training objective (paper §3.5):

    L = w_traj L_traj + w_align L_align + w_wm L_wm + w_ego L_ego,   weights 1.0 / 0.1 / 0.2 / 0.1

* L_traj  = L1 between the current command's candidate and the expert's 8 poses (x, y, heading).
* L_align = 1 - cos(LN(phi(X)), LN(f_g)) per patch token, LayerNorm without affine over channels on both,
  averaged over the patches of valid frames (``frame_mask``).
* L_wm    = MSE between predicted and EMA-target world status of frames 1..T-1 (0-based), averaged over
  valid predictions (target frame valid and some valid context frame: ``outputs["world_valid"]``).
* L_ego   = CE(command) + MSE(velocity) + MSE(acceleration) on the predicted ego tokens of frames 1..T-1,
  targets from ``ego_status`` of those frames, same mask as L_wm.

All terms are computed in float32 (also under bf16 autocast). Terms whose head is absent (an ablation) are
absent from the returned dict.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from cache.sample import ACCELERATION_SLICE, COMMAND_SLICE, VELOCITY_SLICE
from wamcore.config import ConfigError


@dataclass
class LossConfig:
    traj_weight: float = 1.0
    """Weight of L_traj (§3.5: 1)."""
    align_weight: float = 0.1
    """alpha, weight of L_align (§3.5: 0.1)."""
    wm_weight: float = 0.2
    """beta, weight of L_wm (§3.5: 0.2)."""
    ego_weight: float = 0.1
    """gamma, weight of L_ego (§3.5: 0.1)."""
    ego_command_weight: float = 1.0
    """Weight of L_cmd inside L_ego (§3.5: L_ego = L_cmd + L_v + L_a)."""
    ego_velocity_weight: float = 1.0
    """Weight of L_v inside L_ego (§3.5: 1)."""
    ego_acceleration_weight: float = 1.0
    """Weight of L_a inside L_ego (§3.5: 1)."""
    wm_target_layernorm: bool = False
    """Layer-norm the EMA targets before the MSE (I-JEPA does); paper silent, says plain MSE: off."""

    def __post_init__(self) -> None:
        for name in ("traj_weight", "align_weight", "wm_weight", "ego_weight", "ego_command_weight",
                     "ego_velocity_weight", "ego_acceleration_weight"):
            if getattr(self, name) < 0:
                raise ConfigError(f"must be >= 0, got {getattr(self, name)}", key=f"loss.{name}")


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` over the entries where ``mask`` (broadcast to values' leading dims) is True; 0 if none.

    Masked entries are replaced (not multiplied) so NaN/inf there cannot leak into the loss or the gradient."""
    mask = mask.reshape(mask.shape + (1,) * (values.ndim - mask.ndim)).expand_as(values)
    total = torch.where(mask, values, torch.zeros((), dtype=values.dtype, device=values.device)).sum()
    return total / mask.sum().clamp(min=1)


def trajectory_loss(outputs: dict, batch: dict) -> torch.Tensor:
    """L1 of the selected candidate to the expert poses, mean over poses and (x, y, heading)."""
    return F.l1_loss(outputs["trajectory"].float(), batch["trajectory"].float())


def alignment_loss(outputs: dict, batch: dict) -> torch.Tensor:
    """1 - cos(LN(phi(X)), LN(f_g)) per patch, averaged over the patches of valid frames."""
    pred = outputs["geometry_pred"].float()  # (B, T', M, S, D_g)
    teacher, valid = batch["features"], batch["frame_mask"].bool()  # (B, T, M, S, D_g), (B, T)
    if pred.shape[1] != teacher.shape[1]:  # only some frames were encoded (world model off)
        frames = outputs["geometry_frames"]  # (T',)
        teacher, valid = teacher[:, frames], valid[:, frames]
    teacher = teacher.float()
    teacher = torch.where(valid[..., None, None, None], teacher, torch.zeros((), device=teacher.device))
    d = pred.shape[-1]
    cos = F.cosine_similarity(F.layer_norm(pred, (d,)), F.layer_norm(teacher, (d,)), dim=-1, eps=1e-6)
    return _masked_mean(1.0 - cos, valid)  # cos (B, T', M, S)


def world_model_loss(outputs: dict, config: LossConfig) -> torch.Tensor:
    pred = outputs["world_pred"].float()  # (B, T-1, L, D)
    target = outputs["world_target"].float().detach()
    if config.wm_target_layernorm:
        target = F.layer_norm(target, (target.shape[-1],))
    err = (pred - target).pow(2).mean(dim=(-2, -1))  # (B, T-1)
    return _masked_mean(err, outputs["world_valid"])


def ego_losses(outputs: dict, batch: dict) -> dict[str, torch.Tensor]:
    """CE(command), MSE(v), MSE(a) on frames 1..T-1 against their ego status [cmd(4), vx, vy, ax, ay]."""
    status = batch["ego_status"][:, 1:].float()  # (B, T-1, 8)
    valid = outputs["world_valid"]  # (B, T-1)
    logits = outputs["ego_command_logits"].float()  # (B, T-1, 4)
    command = status[..., COMMAND_SLICE]
    # Frames without a command (all-zero one-hot, e.g. a missing frame) are left out of the CE.
    cmd_valid = valid & (command.sum(-1) > 0)
    ce = F.cross_entropy(logits.flatten(0, 1), command.argmax(-1).flatten(), reduction="none")
    vel = (outputs["ego_velocity"].float() - status[..., VELOCITY_SLICE]).pow(2).mean(-1)
    acc = (outputs["ego_acceleration"].float() - status[..., ACCELERATION_SLICE]).pow(2).mean(-1)
    return {
        "ego_command": _masked_mean(ce.view_as(cmd_valid), cmd_valid),
        "ego_velocity": _masked_mean(vel, valid),
        "ego_acceleration": _masked_mean(acc, valid),
    }


def compute_losses(outputs: dict, batch: dict, config: LossConfig) -> dict[str, torch.Tensor]:
    """All loss terms and their weighted sum.

    Args:
        outputs: ``LatentWAM.forward(batch)``.
        batch: the same batch (needs ``trajectory``, ``frame_mask``, ``ego_status``, ``features`` in distill mode).
        config: weights.

    Returns:
        float32 scalars: ``traj``, ``align`` (distill mode), ``wm`` (world model on), ``ego`` with its parts
        ``ego_command``, ``ego_velocity``, ``ego_acceleration`` (ego supervision on), and ``total``.
    """
    terms: dict[str, torch.Tensor] = {"traj": trajectory_loss(outputs, batch)}
    total = config.traj_weight * terms["traj"]
    if "geometry_pred" in outputs:
        terms["align"] = alignment_loss(outputs, batch)
        total = total + config.align_weight * terms["align"]
    if "world_pred" in outputs:
        terms["wm"] = world_model_loss(outputs, config)
        total = total + config.wm_weight * terms["wm"]
    if "ego_command_logits" in outputs:
        parts = ego_losses(outputs, batch)
        terms.update(parts)
        terms["ego"] = (config.ego_command_weight * parts["ego_command"]
                        + config.ego_velocity_weight * parts["ego_velocity"]
                        + config.ego_acceleration_weight * parts["ego_acceleration"])
        total = total + config.ego_weight * terms["ego"]
    terms["total"] = total
    return terms
