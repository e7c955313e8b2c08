"""Latent-WAM training objective (paper §3.5):

    L = w_traj L_traj + w_align L_align + w_wm L_wm + w_ego L_ego,   weights 1.0 / 0.1 / 0.2 / 0.1

* L_traj  = L1 between the current command's candidate and the expert's 8 poses (x, y, heading), the heading
  difference wrapped to [-pi, pi] (targets are wrapped, so +3.1 vs -3.1 is 0.08 rad apart, not 6.2).
* L_align = 1 - cos(LN(phi(X)), LN(f_g)) per patch token, LayerNorm without affine over channels on both,
  averaged over the patches of the frames that have teacher features.
* L_wm    = MSE between predicted and EMA-target world status of frames 1..T-1 (0-based).
* L_ego   = CE(command) + MSE(velocity) + MSE(acceleration) on the predicted ego tokens of frames 1..T-1,
  targets from ``ego_status`` of those frames.

The public Latent-WAM release's variants of two terms are named options of ``LossConfig``: winner-take-all
L_traj (``traj_mode_selection``, ``traj_wrap_heading``) and its time-axis L_align (``align_cosine_axis``).

Each term is averaged over exactly the units it has a target for; ``loss_masks`` is the one place that says
which (docs/design.md "Loss masks"). All terms are computed in float32 (also under bf16 autocast). Terms whose
head is absent (an ablation) are absent from the returned dict.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from cache.sample import ACCELERATION_SLICE, COMMAND_SLICE, VELOCITY_SLICE
from cache.schema import FEATURE_CHANNEL_SCALE, FEATURE_SCALE, FEATURES
from wamcore.config import ConfigError

from latentwam.teacher_features import teacher_features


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
    traj_mode_selection: Literal["command", "winner_take_all"] = "command"
    """Which candidate L_traj trains: ``command`` = the current command's (§3.4: the plan is that candidate);
    ``winner_take_all`` = the candidate whose final (x, y) is nearest the expert's in L1, as the public
    Latent-WAM release trains (it still plans with the command's candidate)."""
    traj_wrap_heading: bool = True
    """Wrap the heading difference to [-pi, pi] before the L1 (targets are wrapped, so +3.1 vs -3.1 is 0.08 rad
    apart); the public release takes the plain difference (false)."""
    align_cosine_axis: Literal["feature", "time"] = "feature"
    """The axis of L_align's cosine. ``feature`` = the paper's: per patch token, across the D_g channels
    (LayerNorm on both sides, 1 - cos). ``time`` = what the public release computes and its weights were
    trained with: both sides L2-normalised over channels, then ``2 - 2 cos`` taken across the T frames of each
    (view, patch, channel), torch's ``cosine_similarity`` default dim=1 on its (B, T, V, N, D) tensors."""
    traj_missing_camera: Literal["drop", "keep"] = "drop"
    """A sample whose current frame lacks a camera image (missing or corrupt: the build writes black crops)
    or its teacher features: ``drop`` leaves it out of L_traj, because imitating the expert from black views
    teaches the planner to ignore its inputs; ``keep`` trains on it anyway. The batch does not say which
    camera is missing, so ``keep`` keeps every sample whose current frame is invalid."""

    def __post_init__(self) -> None:
        for name in ("traj_weight", "align_weight", "wm_weight", "ego_weight", "ego_command_weight",
                     "ego_velocity_weight", "ego_acceleration_weight"):
            if getattr(self, name) < 0:
                raise ConfigError(f"must be >= 0, got {getattr(self, name)}", key=f"loss.{name}")
        for name, allowed in (("traj_mode_selection", ("command", "winner_take_all")),
                              ("align_cosine_axis", ("feature", "time"))):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"must be one of {', '.join(allowed)}, got {getattr(self, name)!r}",
                                  key=f"loss.{name}")
        if self.traj_missing_camera not in ("drop", "keep"):
            raise ConfigError(f"must be drop or keep, got {self.traj_missing_camera!r}",
                              key="loss.traj_missing_camera")


@dataclass
class LossMasks:
    """Which units each term averages over (True: computed on it).

    * ``traj`` (B,): samples.
    * ``align`` (B, T'): frames the geometric projector predicted (``outputs["geometry_frames"]``).
    * ``wm`` (B, T-1): predictions of frames 1..T-1.
    * ``ego`` (B, T-1): predicted ego tokens of frames 1..T-1.
    """

    traj: torch.Tensor
    align: torch.Tensor | None
    wm: torch.Tensor | None
    ego: torch.Tensor | None


def loss_masks(outputs: dict, batch: dict, config: LossConfig) -> LossMasks:
    """The masks of the four terms, from the batch's validity keys (the one place they are defined).

    ``frame_mask`` (B, T) is True where the frame exists with all camera images decoded and finite teacher
    features; ``ego_valid`` (B, T) where the frame exists in the log with a finite ego status, images or not.

    * L_traj: a finite target, and (``traj_missing_camera: drop``) a valid current frame.
    * L_align: the frame has images and teacher features.
    * L_wm: the target frame has images (its EMA target is encoded from them) and some context frame the
      prediction attends to (frames before it, block-causal) has images.
    * L_ego: the target frame's ego status is known; its images are not needed.
    """
    valid = batch["frame_mask"].bool()  # (B, T)
    traj = batch["trajectory_valid"].bool()
    if config.traj_missing_camera == "drop":
        cur = batch["current_index"].long()
        traj = traj & valid.gather(1, cur[:, None])[:, 0]
    align = None
    if "geometry_pred" in outputs:
        align = valid[:, outputs["geometry_frames"]] if "geometry_frames" in outputs else valid
    wm = ego = None
    if "world_pred" in outputs:
        seen = valid[:, :-1].to(torch.int8).cummax(dim=1).values.bool()  # some valid context frame <= i
        wm = valid[:, 1:] & seen
    if "ego_command_logits" in outputs:
        ego = batch["ego_valid"].bool()[:, 1:]
    return LossMasks(traj, align, wm, ego)


def valid_fractions(masks: LossMasks) -> dict[str, torch.Tensor]:
    """``valid_frac_<term>``: the fraction of the term's units (see ``LossMasks``) it was computed on, as a
    0-d float32 tensor on the masks' device (the trainer reads it on logging steps only: no host sync)."""
    out = {}
    for name in ("traj", "align", "wm", "ego"):
        m = getattr(masks, name)
        if m is not None:
            out[f"valid_frac_{name}"] = m.float().mean() if m.numel() else m.new_zeros((), dtype=torch.float32)
    return out


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Angles wrapped to [-pi, pi] as atan2(sin a, cos a) (the targets' and the evaluation's convention)."""
    return torch.atan2(torch.sin(angle), torch.cos(angle))


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` over the entries where ``mask`` (broadcast to values' leading dims) is True; 0 if none.

    Masked entries are replaced (not multiplied) so NaN/inf there cannot leak into the loss or the gradient."""
    mask = mask.reshape(mask.shape + (1,) * (values.ndim - mask.ndim)).expand_as(values)
    total = torch.where(mask, values, torch.zeros((), dtype=values.dtype, device=values.device)).sum()
    return total / mask.sum().clamp(min=1)


def trajectory_loss(outputs: dict, batch: dict, mask: torch.Tensor, config: LossConfig) -> torch.Tensor:
    """L1 of the trained candidate (``config.traj_mode_selection``) to the expert poses, mean over poses and
    (x, y, heading) of the samples in ``mask`` (B,); the heading difference wrapped first unless
    ``traj_wrap_heading`` is off."""
    target = batch["trajectory"].float()  # (B, 8, 3)
    if config.traj_mode_selection == "winner_take_all":
        candidates = outputs["trajectory_candidates"].float()  # (B, K, 8, 3)
        final = (candidates[:, :, -1, :2] - target[:, None, -1, :2]).abs().sum(-1)  # (B, K)
        # A sample without a finite target picks candidate 0 (it is masked out below anyway).
        best = torch.where(mask[:, None], final, torch.zeros((), device=final.device)).argmin(dim=1)  # (B,)
        trained = candidates.gather(1, best[:, None, None, None].expand(-1, 1, *candidates.shape[2:]))[:, 0]
    else:
        trained = outputs["trajectory"].float()
    diff = trained - target  # (B, 8, 3)
    if config.traj_wrap_heading:
        diff = torch.cat([diff[..., :2], wrap_angle(diff[..., 2:])], dim=-1)
    return _masked_mean(diff.abs(), mask)


def alignment_loss(outputs: dict, batch: dict, valid: torch.Tensor) -> torch.Tensor:
    """1 - cos(LN(phi(X)), LN(f_g)) per patch, averaged over the patches of the frames in ``valid`` (B, T').

    Computed one frame at a time under activation checkpointing: the float32 copies and LayerNorm outputs of
    one frame (B, M, S, D_g) exist at a time, in the forward and again in the backward, and nothing of that
    size is kept for the backward but the projector's output itself (at the paper's shapes a whole-batch
    float32 copy is 805 MB, and the unchunked graph kept three of them). Each token's cosine is the same
    arithmetic as on the whole tensor, so the loss and its gradient are the same bits."""
    pred = outputs["geometry_pred"]  # (B, T', M, S, D_g), the compute dtype
    # Only some frames were encoded with the world model off; an int8 cache's codes are dequantised here.
    some = pred.shape[1] != batch["features"].shape[1]
    frames = outputs["geometry_frames"] if some else None  # (T',) long: the frames pred covers
    cos = torch.stack([
        checkpoint(_frame_cosine, frame_pred, batch, frames[i:i + 1] if frames is not None else slice(i, i + 1),
                   valid[:, i], use_reentrant=False)
        for i, frame_pred in enumerate(pred.unbind(1))], dim=1)  # (B, T', M, S)
    return _masked_mean(1.0 - cos, valid)


def alignment_loss_time_axis(outputs: dict, batch: dict, valid: torch.Tensor) -> torch.Tensor:
    """The public release's L_align: ``2 - 2 cos`` with the cosine across the T frames of each (view, patch,
    channel) of L2-normalised features (``align_cosine_axis: time``), averaged over the samples whose frames in
    ``valid`` (B, T') all have teacher features (the release has no missing frames). One view at a time under
    activation checkpointing, for the memory reason of ``alignment_loss``."""
    pred = outputs["geometry_pred"]  # (B, T', M, S, D_g)
    some = pred.shape[1] != batch["features"].shape[1]
    frames = outputs["geometry_frames"] if some else slice(None)
    whole = valid.all(dim=1)  # (B,)
    cos = torch.stack([
        checkpoint(_view_time_cosine, pred[:, :, v], batch, frames, v, whole, use_reentrant=False)
        for v in range(pred.shape[2])], dim=1)  # (B, M, S, D_g)
    return 2.0 - 2.0 * _masked_mean(cos, whole)


def _view_time_cosine(pred: torch.Tensor, batch: dict, frames: torch.Tensor | slice, view: int,
                      whole: torch.Tensor) -> torch.Tensor:
    """cos over the time axis of one view: pred (B, T', S, D_g) and the teacher's frames ``frames`` of camera
    ``view``, both L2-normalised over channels -> (B, S, D_g) float32. Samples not ``whole`` (B,) are zeroed
    first so that NaN there cannot reach the gradient."""
    # Only this camera's codes and scales are dequantised (the (B, T, M, S, D_g) float32 copy is 805 MB at
    # the paper's shapes).
    one_view = {k: batch[k][:, :, view:view + 1] for k in (FEATURES, FEATURE_SCALE, FEATURE_CHANNEL_SCALE)
                if k in batch}
    teacher = teacher_features(one_view, frames)[:, :, 0]  # (B, T', S, D_g) float32
    teacher = torch.where(whole[:, None, None, None], teacher, torch.zeros((), device=teacher.device))
    a = F.normalize(pred.float(), p=2, dim=-1)
    g = F.normalize(teacher, p=2, dim=-1)
    return F.cosine_similarity(a, g, dim=1)


def _frame_cosine(pred: torch.Tensor, batch: dict, frame: torch.Tensor | slice, valid: torch.Tensor) -> torch.Tensor:
    """cos(LN(pred), LN(teacher)) per token of one frame: pred (B, M, S, D_g), the teacher's frame ``frame``
    (a 1-element index along T), ``valid`` (B,) -> (B, M, S) float32. Frames without features are zeroed first
    so that NaN there cannot reach the gradient."""
    teacher = teacher_features(batch, frame)[:, 0]  # (B, M, S, D_g) float32
    teacher = torch.where(valid[:, None, None, None], teacher, torch.zeros((), device=teacher.device))
    d = pred.shape[-1]
    return F.cosine_similarity(F.layer_norm(pred.float(), (d,)), F.layer_norm(teacher, (d,)), dim=-1, eps=1e-6)


def world_model_loss(outputs: dict, config: LossConfig, valid: torch.Tensor) -> torch.Tensor:
    pred = outputs["world_pred"].float()  # (B, T-1, L, D)
    target = outputs["world_target"].float().detach()
    if config.wm_target_layernorm:
        target = F.layer_norm(target, (target.shape[-1],))
    err = (pred - target).pow(2).mean(dim=(-2, -1))  # (B, T-1)
    return _masked_mean(err, valid)


def ego_losses(outputs: dict, batch: dict, valid: torch.Tensor) -> dict[str, torch.Tensor]:
    """CE(command), MSE(v), MSE(a) on frames 1..T-1 against their ego status [cmd(4), vx, vy, ax, ay], over
    the frames in ``valid`` (B, T-1)."""
    status = batch["ego_status"][:, 1:].float()  # (B, T-1, 8)
    logits = outputs["ego_command_logits"].float()  # (B, T-1, 4)
    command = status[..., COMMAND_SLICE]
    # A frame without a command (all-zero one-hot) has no class to predict: left out of the CE.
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
        batch: the same batch (needs ``trajectory``, ``trajectory_valid``, ``current_index``, ``frame_mask``,
            ``ego_status``, ``ego_valid``, ``features`` in distill mode).
        config: weights and the L_traj policy for a current frame with a missing camera.

    Returns:
        float32 scalars: ``traj``, ``align`` (distill mode), ``wm`` (world model on), ``ego`` with its parts
        ``ego_command``, ``ego_velocity``, ``ego_acceleration`` (ego supervision on), and ``total``.
    """
    masks = loss_masks(outputs, batch, config)
    terms: dict[str, torch.Tensor] = {"traj": trajectory_loss(outputs, batch, masks.traj, config)}
    total = config.traj_weight * terms["traj"]
    if masks.align is not None:
        align = alignment_loss_time_axis if config.align_cosine_axis == "time" else alignment_loss
        terms["align"] = align(outputs, batch, masks.align)
        total = total + config.align_weight * terms["align"]
    if masks.wm is not None:
        terms["wm"] = world_model_loss(outputs, config, masks.wm)
        total = total + config.wm_weight * terms["wm"]
    if masks.ego is not None:
        parts = ego_losses(outputs, batch, masks.ego)
        terms.update(parts)
        terms["ego"] = (config.ego_command_weight * parts["ego_command"]
                        + config.ego_velocity_weight * parts["ego_velocity"]
                        + config.ego_acceleration_weight * parts["ego_acceleration"])
        total = total + config.ego_weight * terms["ego"]
    terms["total"] = total
    return terms
