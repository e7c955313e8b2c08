"""Runtime wrapper: a ``VisualGeometryTransformer`` behind the teacher interface of ``base.py``.

It owns what every geometry teacher does the same way: input checks, uint8 -> [0, 1] float, the prior
vectors from K' and camera-to-world, eval / no-grad / bf16 autocast on CUDA (the official inference scripts
run these models in bf16 on GPU), chunking over frames, slicing the patch tokens of the last block, and an
optional fixed output projection (the built-in ``tiny`` teacher uses one to reach ``feature_dim``).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from .base import TeacherError, TeacherInfo
from .geometry_transformer import VisualGeometryTransformer
from .priors import intrinsics_prior, pose_prior


class GeometryTeacher:
    """``teacher(images (B,M,H,W,3) uint8, intrinsics (B,M,3,3), cam2world (B,M,4,4)) -> (B,M,S,D) float32``,
    or written into ``out=`` (cast to its dtype)."""

    def __init__(
        self,
        model: VisualGeometryTransformer,
        info: TeacherInfo,
        *,
        device: str | torch.device = "cpu",
        cond_flags: Sequence[int] = (0, 0, 0),
        output_projection: torch.Tensor | None = None,  # (2C, D), applied in float32
        autocast_dtype: torch.dtype | None = torch.bfloat16,  # used on CUDA only
        max_frames_per_call: int | None = None,  # chunk B to bound activation memory; None = all at once
    ):
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.info = info
        self.cond_flags = tuple(int(f) for f in cond_flags)
        if self.cond_flags[1:2] == (1,):
            raise TeacherError(
                f"teacher {info.name!r}: cond_flags {list(self.cond_flags)} ask for a depth prior, which the cache "
                "pipeline does not provide (order is [pose, depth, intrinsics])"
            )
        self.projection = None if output_projection is None else output_projection.to(self.device, torch.float32)
        self.autocast_dtype = autocast_dtype
        self.max_frames_per_call = max_frames_per_call
        self.patch_size = model.patch_size

    @property
    def feature_dim(self) -> int:
        return self.info.feature_dim

    def _check(self, images: torch.Tensor, intrinsics: torch.Tensor, cam2world: torch.Tensor) -> None:
        name = self.info.name
        if images.ndim != 5 or images.shape[-1] != 3:
            raise TeacherError(f"teacher {name!r}: images must be (B, M, H, W, 3), got {tuple(images.shape)}")
        if images.dtype != torch.uint8:
            raise TeacherError(f"teacher {name!r}: images must be uint8, got {images.dtype}")
        b, m, h, w, _ = images.shape
        if h % self.patch_size or w % self.patch_size:
            raise TeacherError(f"teacher {name!r}: image size {h}x{w} is not a multiple of the patch size "
                               f"{self.patch_size}")
        if tuple(intrinsics.shape) != (b, m, 3, 3):
            raise TeacherError(f"teacher {name!r}: intrinsics must be {(b, m, 3, 3)}, got {tuple(intrinsics.shape)}")
        if tuple(cam2world.shape) != (b, m, 4, 4):
            raise TeacherError(f"teacher {name!r}: cam2world must be {(b, m, 4, 4)}, got {tuple(cam2world.shape)}")
        for label, t in (("intrinsics", intrinsics), ("cam2world", cam2world)):
            bad = ~torch.isfinite(t).reshape(b, -1).all(dim=1)
            if bool(bad.any()):
                raise TeacherError(f"teacher {name!r}: non-finite {label} in frame(s) "
                                   f"{bad.nonzero().flatten().tolist()} of the batch")

    supports_out = True  # __call__ takes ``out=`` (base.Teacher)

    @torch.no_grad()
    def __call__(self, images, intrinsics, cam2world, out: torch.Tensor | None = None) -> torch.Tensor:
        images = torch.as_tensor(np.asarray(images) if not isinstance(images, torch.Tensor) else images)
        intrinsics = torch.as_tensor(intrinsics)
        cam2world = torch.as_tensor(cam2world)
        self._check(images, intrinsics, cam2world)
        b = images.shape[0]
        if out is not None and out.shape[:2] != images.shape[:2]:
            raise TeacherError(f"teacher {self.info.name!r}: out must be (B, M, S, D) with (B, M) = "
                               f"{tuple(images.shape[:2])}, got {tuple(out.shape)}")
        step = self.max_frames_per_call or b
        outs = [self._run(images[i : i + step], intrinsics[i : i + step], cam2world[i : i + step],
                          None if out is None else out[i : i + step]) for i in range(0, b, step)]
        if out is not None:
            return out
        return outs[0] if len(outs) == 1 else torch.cat(outs, dim=0)

    def _run(self, images: torch.Tensor, intrinsics: torch.Tensor, cam2world: torch.Tensor,
             out: torch.Tensor | None = None, rows_per_block: int = 1024) -> torch.Tensor:
        dev = self.device
        _, _, h, w, _ = images.shape
        x = images.to(dev, non_blocking=True).permute(0, 1, 4, 2, 3).float().div_(255.0)  # (B, M, 3, H, W)
        kwargs = {}
        if self.model.config.enable_cond:
            kwargs = dict(
                pose=pose_prior(cam2world.to(dev)) if self.cond_flags[0] else None,
                rays=intrinsics_prior(intrinsics.to(dev), h, w) if self.cond_flags[2] else None,
                cond_flags=self.cond_flags,
            )
        use_amp = dev.type == "cuda" and self.autocast_dtype is not None
        with torch.autocast(device_type=dev.type, dtype=self.autocast_dtype or torch.bfloat16, enabled=use_amp):
            feats = self.model.patch_features(x, **kwargs)  # (B, M, S, 2C)
        feats = feats.float()
        b, m, n, c = feats.shape
        if out is None:
            if self.projection is not None:
                feats = torch.mm(feats.reshape(-1, c), self.projection).reshape(b, m, n, -1)  # 2-D GEMM: faster on CPU
            return feats
        if self.projection is None:
            out.copy_(feats)  # cast (and device copy) in one pass
            return out
        # Projected a block of rows at a time, each block cast into ``out`` while it is still in cache: the
        # whole float32 result (100 MB for 8 frames at D = 2048) is never materialised. Same values as the
        # one-GEMM path: every output element is the same length-2C dot product.
        flat, dst = feats.reshape(-1, c), out.view(-1, out.shape[-1])  # view: a strided ``out`` fails, never copies
        for r in range(0, flat.shape[0], rows_per_block):
            dst[r : r + rows_per_block].copy_(torch.mm(flat[r : r + rows_per_block], self.projection))
        return out
