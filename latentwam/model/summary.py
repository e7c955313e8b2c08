"""Parameter counts per module of a Latent-WAM model (``wam-train model-summary``).

Built on the meta device, so the paper-size model is summarised instantly without memory or weights.
Keys (integers): ``encoder`` (SCWE: backbone + scene queries + D_e -> D_l MLP), ``encoder_backbone``,
``geometric_projector``, ``geometry_kv``, ``ego_encoder``, ``world_model`` (DLWM incl. future queries and
head), ``ego_decoders``, ``trajectory_decoder``, ``ema_target`` (EMA SCWE + ego encoder), ``plan_path``
(what ``plan()`` runs), ``online_total`` (all modules but the EMA copy: the paper's "104M"), ``trainable``
and ``training_total`` (with the EMA copy: the paper's "191M"). The released variant's keys are its own
modules' (``released_parameter_summary``).
"""

from __future__ import annotations

from torch import nn

from .config import ModelConfig
from .latentwam import LatentWAMModel, build_model
from .released import ReleasedLatentWAM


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


def parameter_summary(model: LatentWAMModel) -> dict[str, int]:
    """The counts of either variant (``released_parameter_summary`` for the release's modules)."""
    if isinstance(model, ReleasedLatentWAM):
        return released_parameter_summary(model)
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


def released_parameter_summary(model: ReleasedLatentWAM) -> dict[str, int]:
    """The release's top-level modules (its state-dict prefixes), each counted once: the world model's shared
    layer is one set of weights (its file holds four copies: ``release_file_total`` counts them as stored),
    ``ema_target`` the EMA backbone, ``plan_path`` what ``plan()`` runs, then the totals as for the paper."""
    names = ("vision_encoder", "scene_embeds", "dino_projector", "geometry_projector", "status_encoder",
             "waypoint_mode_ref", "mode_encoder", "keyval_embedding", "trajectory_queries", "trajectory_decoder",
             "trajectory_head", "world_queries", "temporal_world_model", "ego_status_decoder")
    by_name: dict[str, int] = {}
    for name in names:
        part = getattr(model, name)
        by_name[name] = part.numel() if isinstance(part, nn.Parameter) else _count(part)
    ema = _count(model.target_vision_encoder)
    total = _count(model)
    layers = model.temporal_world_model.future_decoder.layers
    plan_path = (_count(model.vision_encoder, model.dino_projector, model.status_encoder, model.waypoint_mode_ref,
                        model.mode_encoder, model.keyval_embedding, model.trajectory_queries,
                        model.trajectory_decoder, model.trajectory_head)
                 + model.scene_embeds.numel())
    return {
        **by_name,
        "ema_target": ema,
        "plan_path": plan_path,
        "online_total": total - ema,
        "release_file_total": total - ema + (len(layers) - 1) * _count(layers[0]),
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
