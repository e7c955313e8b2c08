"""Parameter counts per module of a Latent-WAM model (``wam-train model-summary``).

Built on the meta device, so the paper-size model is summarised instantly without memory or weights.
Keys (integers): ``encoder`` (SCWE: backbone + scene queries + D_e -> D_l MLP), ``encoder_backbone``,
``geometric_projector``, ``geometry_kv``, ``ego_encoder``, ``world_model`` (DLWM incl. future queries and
head), ``ego_decoders``, ``trajectory_decoder``, ``ema_target`` (EMA SCWE + ego encoder), ``plan_path``
(what ``plan()`` runs), ``online_total`` (all modules but the EMA copy: the paper's "104M"), ``trainable``
and ``training_total`` (with the EMA copy: the paper's "191M").
"""

from __future__ import annotations

from torch import nn

from .config import ModelConfig
from .latentwam import LatentWAM, build_model


def _count(*modules: nn.Module | None) -> int:
    seen: set[int] = set()
    total = 0
    for module in modules:
        if module is None:
            continue
        for p in module.parameters():
            if id(p) not in seen:
                seen.add(id(p))
                total += p.numel()
    return total


def parameter_summary(model: LatentWAM) -> dict[str, int]:
    ema = _count(model.target_encoder, model.target_ego_encoder)
    total = _count(model)
    return {
        "encoder": _count(model.encoder),
        "encoder_backbone": _count(model.encoder.backbone),
        "geometric_projector": _count(model.geometric_projector),
        "geometry_kv": _count(model.geometry_kv),
        "ego_encoder": _count(model.ego_encoder),
        "world_model": _count(model.world_model),
        "ego_decoders": _count(model.ego_decoders),
        "trajectory_decoder": _count(model.trajectory_decoder),
        "ema_target": ema,
        "plan_path": _count(model.encoder, model.ego_encoder, model.geometry_kv, model.trajectory_decoder),
        "online_total": total - ema,
        "trainable": sum(p.numel() for p in model.parameters() if p.requires_grad),
        "training_total": total,
    }


def summarize(config: ModelConfig) -> dict[str, int]:
    """Parameter summary of the model described by ``config`` (built on the meta device)."""
    return parameter_summary(build_model(config, device="meta"))


def format_summary(summary: dict[str, int]) -> str:
    width = max(len(k) for k in summary)
    lines = [f"{'module':<{width}}  {'parameters':>14}"]
    for key, value in summary.items():
        lines.append(f"{key:<{width}}  {value:>14,}  {value / 1e6:>7.2f}M")
    return "\n".join(lines)
