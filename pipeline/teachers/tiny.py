"""The built-in ``tiny`` teacher: the project's geometry transformer at a small size, random fixed weights.

It is the same code path as ``worldmirror`` (DINOv2 patch embedding, view-0 camera/register tokens, pose
and intrinsics prior tokens, 2-D RoPE, alternating frame/global blocks, concat(frame, global) of the last
block), so the demo and the tests exercise the real interface: uint8 crops + K' + camera-to-world in,
(B, M, S, feature_dim) out. The concatenated 2 * width channels are mapped to ``feature_dim`` by a fixed
random linear map so a default build has the real cache shapes (S = 512, D = 2048 at 224 x 448).

Weights come from ``torch.Generator().manual_seed(seed)`` in a fixed parameter order, independent of the
global RNG and of torch's module initialisers, so the same seed gives bit-identical weights in every
process (and bit-identical CPU outputs for the same torch build and thread count).
"""

from __future__ import annotations

import math
from typing import Annotated, Sequence

import torch

from .base import Range, TeacherError, TeacherInfo, register_teacher
from .geometry_teacher import GeometryTeacher
from .geometry_transformer import GeometryTransformerConfig, VisualGeometryTransformer

TINY_LICENSE = "Apache-2.0 (built-in, random weights)"
TINY_NOTICE = "built-in random-weight teacher for demos and tests; its features carry no learned geometry"


def tiny_config(
    *, embed_dim: int = 32, depth: int = 2, num_heads: int = 1, dino_depth: int = 1, patch_size: int = 14
) -> GeometryTransformerConfig:
    return GeometryTransformerConfig(
        img_size=patch_size * 16,  # a small pos-embed grid (16 x 16), interpolated to the input like the real one
        patch_size=patch_size,
        embed_dim=embed_dim,
        depth=depth,
        num_heads=num_heads,
        num_register_tokens=4,
        dino_depth=dino_depth,
        dino_num_heads=num_heads,
        dino_num_register_tokens=4,
        init_values=0.5,  # random blocks: a larger LayerScale so the priors and attention visibly mix in
        enable_cond=True,
    )


def _seeded_init(model: torch.nn.Module, gen: torch.Generator) -> None:
    """Deterministic init in named-parameter order: N(0, 1/fan_in) matrices, small random tokens/biases."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            leaf = name.rsplit(".", 1)[-1]
            if leaf == "gamma":
                continue  # LayerScale keeps its init value
            if p.ndim >= 2 and leaf == "weight":  # Linear / Conv weights
                fan_in = math.prod(p.shape[1:])
                p.copy_(torch.randn(p.shape, generator=gen) / math.sqrt(fan_in))
            elif "norm" in name and leaf == "weight":
                p.copy_(1.0 + 0.1 * torch.randn(p.shape, generator=gen))
            else:  # biases, tokens, pos_embed
                p.copy_(0.1 * torch.randn(p.shape, generator=gen))


def build_tiny_model(seed: int = 0, **config_overrides) -> tuple[VisualGeometryTransformer, torch.Tensor]:
    """(model, projection (2C, D)) with weights from ``seed``; ``feature_dim`` given in config_overrides."""
    feature_dim = config_overrides.pop("feature_dim", 2048)
    cfg = tiny_config(**config_overrides)
    with torch.random.fork_rng(devices=[]):  # module constructors draw from the global RNG: leave it untouched
        model = VisualGeometryTransformer(cfg)
    gen = torch.Generator().manual_seed(int(seed))
    _seeded_init(model, gen)
    width = 2 * cfg.embed_dim
    projection = torch.randn(width, feature_dim, generator=gen) / math.sqrt(width)
    return model, projection


@register_teacher("tiny")
def build(
    weights=None,
    device: str = "cpu",
    *,
    seed: int = 0,
    feature_dim: Annotated[int, Range(min=1)] = 2048,
    # 32 wide, one head: ~35 ms per 3-view 224x448 frame on one CPU core (CPU SDPA is slow for small head dims)
    embed_dim: Annotated[int, Range(min=1)] = 32,
    depth: Annotated[int, Range(min=1)] = 2,
    num_heads: Annotated[int, Range(min=1)] = 1,
    dino_depth: Annotated[int, Range(min=0)] = 1,
    patch_size: Annotated[int, Range(min=1)] = 14,
    cond_flags: Sequence[Annotated[int, Range(0, 1)]] = (1, 0, 1),  # [pose, depth, intrinsics] priors on/off
    max_frames_per_call: Annotated[int, Range(min=1)] | None = None,
) -> GeometryTeacher:
    """The ``tiny`` teacher; ``weights`` must be None (its weights are built in from ``seed``)."""
    if weights is not None:
        raise TeacherError(f"teacher 'tiny' has built-in random weights; got weights={str(weights)!r}")
    if feature_dim < 1:
        raise TeacherError(f"teacher 'tiny': feature_dim must be positive, got {feature_dim}")
    if len(cond_flags) != 3:
        raise TeacherError(f"teacher 'tiny': cond_flags must be three 0/1 values [pose, depth, intrinsics], got "
                           f"{list(cond_flags)}")
    try:
        model, projection = build_tiny_model(
            seed, feature_dim=feature_dim, embed_dim=embed_dim, depth=depth, num_heads=num_heads,
            dino_depth=dino_depth, patch_size=patch_size,
        )
    except ValueError as exc:  # sizes that do not fit together, e.g. embed_dim not divisible by num_heads
        raise TeacherError(f"teacher 'tiny': {exc}") from None
    cfg = model.config
    info = TeacherInfo(
        name="tiny",
        source=f"built-in random (seed {seed})",
        feature_dim=feature_dim,
        patch_size=cfg.patch_size,
        patch_start_idx=cfg.patch_start_idx,
        layer=f"block {cfg.depth - 1} concat(frame, global) -> fixed random linear {2 * cfg.embed_dim}->{feature_dim}",
        license_name=TINY_LICENSE,
        license_notice=TINY_NOTICE,
        config={
            "seed": int(seed),
            "feature_dim": int(feature_dim),
            "cond_flags": [int(f) for f in cond_flags],
            "geometry_transformer": cfg.to_dict(),
        },
    )
    return GeometryTeacher(
        model, info, device=device, cond_flags=cond_flags, output_projection=projection,
        max_frames_per_call=max_frames_per_call,
    )
