"""The ``vggt`` teacher: VGGT's aggregator (facebook/VGGT-1B or VGGT-1B-Commercial), same blocks as WorldMirror.

Differences from ``worldmirror``: no prior tokens (layout ``[camera, register x 4, patches]``,
``patch_start_idx = 5``), checkpoint prefix ``aggregator.``, and the special tokens are called
``camera_token`` / ``register_token`` in the file. Features: the last block's concat(frame, global) patch
tokens, (B, M, 512, 2048) at 224x448. The model itself has no autocast; like VGGT's README we run it under
bf16 autocast on CUDA.
"""

from __future__ import annotations

from typing import Annotated

import torch

from .base import Range, TeacherError, register_teacher
from .checkpoint import checkpoint_teacher_info, load_prefixed_weights, locate_checkpoint, read_config_json
from .geometry_teacher import GeometryTeacher
from .geometry_transformer import GeometryTransformerConfig, VisualGeometryTransformer
from .worldmirror import geometry_config_from_json

NAME = "vggt"
SOURCE = "facebook/VGGT-1B (or facebook/VGGT-1B-Commercial)"
PREFIX = "aggregator."
HEAD_PREFIXES = ("camera_head.", "point_head.", "depth_head.", "track_head.")
RENAME = {"camera_token": "cam_token", "register_token": "reg_token"}  # file name -> our name
CONSTANT_BUFFERS = ("_resnet_mean", "_resnet_std")  # ImageNet constants, present in some exports
LICENSE_NAME = "VGGT License (facebook/VGGT-1B weights: non-commercial; VGGT-1B-Commercial: commercial use allowed)"
LICENSE_NOTICE = ("the facebook/VGGT-1B checkpoint is for non-commercial use; "
                  "check which checkpoint you hold and its terms")
_IGNORED_VGGT_KEYS = {"enable_camera", "enable_point", "enable_depth", "enable_track"}


def vggt_config_from_json(cfg: dict, source: str = "config.json") -> GeometryTransformerConfig:
    if cfg.get("enable_cond"):
        raise TeacherError(f"teacher {NAME!r}: {source}: VGGT has no prior inputs (enable_cond must be false)")
    return geometry_config_from_json(
        NAME, {**cfg, "enable_cond": False}, ignored=_IGNORED_VGGT_KEYS,
        defaults=GeometryTransformerConfig(enable_cond=False), source=source,
    )


@register_teacher(NAME)
def build(
    weights=None,
    device: str = "cpu",
    *,
    compute_sha256: bool = True,
    max_frames_per_call: Annotated[int, Range(min=1)] | None = None,
) -> GeometryTeacher:
    """VGGT from its checkpoint folder (``model.safetensors`` or ``model.pt`` + ``config.json``)."""
    files = locate_checkpoint(NAME, weights)
    raw_cfg = read_config_json(NAME, files.config)
    cfg = vggt_config_from_json(raw_cfg, str(files.config or "default config"))
    with torch.device("meta"):  # allocated by the loader once the file is known to fit
        model = VisualGeometryTransformer(cfg)
    report = load_prefixed_weights(
        NAME, model, files.weights, prefix=PREFIX, skip_prefixes=HEAD_PREFIXES, rename=RENAME,
        skip_names=CONSTANT_BUFFERS,
    )
    info = checkpoint_teacher_info(
        name=NAME, source=SOURCE, license_name=LICENSE_NAME, license_notice=LICENSE_NOTICE, cfg=cfg,
        files=files, raw_config=raw_cfg, report=report, compute_sha256=compute_sha256,
        conventions={
            "cond_flags": [0, 0, 0],
            "pose_convention": "not used (VGGT takes no priors)",
        },
    )
    return GeometryTeacher(model, info, device=device, cond_flags=(0, 0, 0), max_frames_per_call=max_frames_per_call)
