"""The ``worldmirror`` teacher: WorldMirror's visual geometry transformer loaded from the official checkpoint.

``build_teacher("worldmirror", weights=DIR_OR_FILE)`` reads ``model.safetensors`` (tencent/HunyuanWorld-Mirror,
1.26B parameters fp32) by its own tensor names ``visual_geometry_transformer.*``; the prediction heads
(``cam_head``, ``pts_head``, ``depth_head``, ``norm_head``, ``gs_head``, ``gs_renderer``) are skipped. The
``config.json`` beside the weights (written by huggingface_hub from WorldMirror's constructor) is honoured;
it may also carry this project's size fields (``depth``, ``num_heads``, ``dino_depth``, ...; see
``GeometryTransformerConfig``) so a reduced model can be built and tested through the same path.

Features: block 23 (the last), ``concat(frame_out, global_out)``, patch tokens only -> (B, M, 512, 2048) at
224x448, with ``cond_flags = [pose, depth, intrinsics] = [1, 0, 1]`` as in Latent-WAM (paper §4.1: pose and intrinsics
priors from the calibration, no depth prior).
"""

from __future__ import annotations

import dataclasses
from typing import Annotated, Any, Sequence

import torch

from .base import Range, TeacherError, register_teacher
from .checkpoint import checkpoint_teacher_info, load_prefixed_weights, locate_checkpoint, read_config_json
from .geometry_teacher import GeometryTeacher
from .geometry_transformer import GeometryTransformerConfig, VisualGeometryTransformer
from .worldmirror_license import LICENSE_NAME, LICENSE_NOTICE, SOURCE

NAME = "worldmirror"
PREFIX = "visual_geometry_transformer."
HEAD_PREFIXES = ("cam_head.", "pts_head.", "depth_head.", "norm_head.", "gs_head.", "gs_renderer.")
DEFAULT_COND_FLAGS = (1, 0, 1)  # [pose, depth, intrinsics], Latent-WAM's setting

# DINOv2 patch-embedding variants of VGGT / WorldMirror: name -> (width, depth, heads).
DINO_VARIANTS = {
    "dinov2_vitl14_reg": (1024, 24, 16),
    "dinov2_vitb14_reg": (768, 12, 12),
    "dinov2_vits14_reg": (384, 12, 6),
}
# WorldMirror constructor arguments that do not change the geometry transformer's inference.
_IGNORED_WM_KEYS = {
    "gs_dim", "enable_cam", "enable_pts", "enable_depth", "enable_norm", "enable_gs", "fixed_patch_embed",
    "sampling_strategy", "dpt_gradient_checkpoint", "max_resolution",
}
_OFFICIAL_CONDITION_STRATEGY = ["token", "pow3r", "token"]


def geometry_config_from_json(
    teacher: str, cfg: dict[str, Any], *, ignored: set[str], defaults: GeometryTransformerConfig, source: str
) -> GeometryTransformerConfig:
    """Map a checkpoint's config.json onto ``GeometryTransformerConfig``; unknown keys are errors."""
    ours = GeometryTransformerConfig.field_names()
    shared = {"img_size", "patch_size", "embed_dim", "enable_cond", "patch_embed"}
    unknown = sorted(k for k in cfg
                     if k not in ours | shared | ignored | {"condition_strategy", "enable_interpolation"})
    if unknown:
        raise TeacherError(f"teacher {teacher!r}: {source} has keys this loader does not know: {unknown}")
    if cfg.get("enable_interpolation"):
        raise TeacherError(f"teacher {teacher!r}: {source} sets enable_interpolation=true, which is not supported")
    if "condition_strategy" in cfg and list(cfg["condition_strategy"]) != _OFFICIAL_CONDITION_STRATEGY:
        raise TeacherError(
            f"teacher {teacher!r}: {source} condition_strategy {cfg['condition_strategy']} is not the released "
            f"{_OFFICIAL_CONDITION_STRATEGY}"
        )
    values = dataclasses.asdict(defaults)
    embed = cfg.get("patch_embed", "dinov2_vitl14_reg")
    if embed == "conv":
        values["patch_embed"] = "conv"
    elif embed in DINO_VARIANTS:
        width, depth, heads = DINO_VARIANTS[embed]
        values.update(patch_embed="dinov2", dino_depth=depth, dino_num_heads=heads)
        explicit_dino = {"dino_depth", "dino_num_heads"} & set(cfg)
        if int(cfg.get("embed_dim", defaults.embed_dim)) != width and not explicit_dino:
            raise TeacherError(
                f"teacher {teacher!r}: {source}: embed_dim {cfg.get('embed_dim')} does not match the width {width} "
                f"of patch_embed {embed!r} (the DINOv2 output feeds the blocks directly)"
            )
    else:
        raise TeacherError(
            f"teacher {teacher!r}: {source}: patch_embed {embed!r} is not supported "
            f"(known: {sorted(DINO_VARIANTS) + ['conv']})"
        )
    for k in ("img_size", "patch_size", "embed_dim", "enable_cond"):
        if k in cfg:
            values[k] = cfg[k]
    for k in ours - {"patch_embed"}:
        if k in cfg:
            values[k] = cfg[k]
    try:
        return GeometryTransformerConfig(**values)
    except (TypeError, ValueError) as exc:
        raise TeacherError(f"teacher {teacher!r}: {source}: {exc}") from exc


def wm_config_from_json(cfg: dict[str, Any], source: str = "config.json") -> GeometryTransformerConfig:
    return geometry_config_from_json(
        NAME, cfg, ignored=_IGNORED_WM_KEYS, defaults=GeometryTransformerConfig(enable_cond=True), source=source
    )


@register_teacher(NAME)
def build(
    weights=None,
    device: str = "cpu",
    *,
    cond_flags: Sequence[Annotated[int, Range(0, 1)]] = DEFAULT_COND_FLAGS,
    compute_sha256: bool = True,  # once per build; a 5 GB file takes tens of seconds
    max_frames_per_call: Annotated[int, Range(min=1)] | None = None,
) -> GeometryTeacher:
    """WorldMirror from its checkpoint folder (``model.safetensors`` + ``config.json``) or weights file."""
    flags = tuple(int(f) for f in cond_flags)
    if len(flags) != 3 or any(f not in (0, 1) for f in flags):
        raise TeacherError(f"teacher {NAME!r}: cond_flags must be three 0/1 values [pose, depth, intrinsics], "
                           f"got {list(cond_flags)}")
    if flags[1]:
        raise TeacherError(
            f"teacher {NAME!r}: cond_flags {list(flags)} ask for a depth prior, which the cache pipeline does not "
            "provide (order is [pose, depth, intrinsics])"
        )
    files = locate_checkpoint(NAME, weights)
    raw_cfg = read_config_json(NAME, files.config)
    cfg = wm_config_from_json(raw_cfg, str(files.config or "default config"))
    if any(flags) and not cfg.enable_cond:
        raise TeacherError(f"teacher {NAME!r}: config has enable_cond=false, so cond_flags {list(flags)} "
                           "cannot be used")
    with torch.device("meta"):  # allocated by the loader once the file is known to fit
        model = VisualGeometryTransformer(cfg)
    report = load_prefixed_weights(NAME, model, files.weights, prefix=PREFIX, skip_prefixes=HEAD_PREFIXES)
    info = checkpoint_teacher_info(
        name=NAME, source=SOURCE, license_name=LICENSE_NAME, license_notice=LICENSE_NOTICE, cfg=cfg,
        files=files, raw_config=raw_cfg, report=report, compute_sha256=compute_sha256,
        conventions={
            "cond_flags": list(flags),
            "cond_order": ["pose", "depth", "intrinsics"],
            "pose_convention": "camera-to-world, OpenCV axes, relative to view 0; translations normalised per frame",
            "intrinsics_convention": "K' in pixels of the crop -> [fx/W, fy/H, cx/W, cy/H]",
        },
    )
    return GeometryTeacher(model, info, device=device, cond_flags=flags, max_frames_per_call=max_frames_per_call)
