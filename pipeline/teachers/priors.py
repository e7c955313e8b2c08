"""Camera priors fed to the geometry transformer (WorldMirror's conventions, as its
``extract_priors`` computes them).

* Pose prior: camera-to-world 3x4 (OpenCV axes) -> ``[t'(3), q(4)]`` with the camera positions of each
  batch element normalised into the unit cube (``normalize_positions``) and the rotation as an XYZW
  (scalar-last) unit quaternion with a non-negative real part.
* Intrinsics prior: K in pixels of the image fed in -> ``[fx / W, fy / H, cx / W, cy / H]``.
* Depth prior: z-depth, 0 = invalid, normalised per view between its own 1st and 99th percentiles of
  the positive values.

All math is float32 (float64 inputs are kept in float64).
"""

from __future__ import annotations

import torch

# WorldMirror's normalize_poses: a margin of 0.1 on each side of the unit cube, quantile bounds above 10 views.
POSE_MARGIN = 0.1
POSE_QUANTILE_MIN_VIEWS = 10
POSE_QUANTILES = (0.05, 0.95)
POSE_SCALE_CLAMP = (1e-6, 1e6)


def normalize_positions(positions: torch.Tensor) -> torch.Tensor:
    """(B, S, 3) camera positions -> (B, S, 3) in [0, 1], per batch element; the rig's scale is discarded."""
    if positions.ndim != 3 or positions.shape[-1] != 3:
        raise ValueError(f"positions must be (B, S, 3), got {tuple(positions.shape)}")
    s = positions.shape[1]
    if s > POSE_QUANTILE_MIN_VIEWS:
        lo = torch.quantile(positions, POSE_QUANTILES[0], dim=1, keepdim=True)
        hi = torch.quantile(positions, POSE_QUANTILES[1], dim=1, keepdim=True)
    else:
        lo = positions.amin(dim=1, keepdim=True)
        hi = positions.amax(dim=1, keepdim=True)
    scale = (hi - lo).amax(dim=-1, keepdim=True).clamp(*POSE_SCALE_CLAMP)  # (B, 1, 1)
    centre = (lo + hi) / 2
    out = (positions - centre) / (scale / (1 - 2 * POSE_MARGIN)) + 0.5
    return out.clamp(0.0, 1.0)


def rotation_to_quaternion_xyzw(rot: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions ``[x, y, z, w]`` with ``w >= 0``.

    Picks, per matrix, the best-conditioned of the four standard formulas (largest of 1+-m00+-m11+-m22).
    """
    if rot.shape[-2:] != (3, 3):
        raise ValueError(f"rotations must be (..., 3, 3), got {tuple(rot.shape)}")
    m = rot.reshape(-1, 3, 3)
    m00, m01, m02 = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    m10, m11, m12 = m[:, 1, 0], m[:, 1, 1], m[:, 1, 2]
    m20, m21, m22 = m[:, 2, 0], m[:, 2, 1], m[:, 2, 2]
    # 4 * (w^2, x^2, y^2, z^2)
    sq = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1
    ).clamp_min(0.0)
    # Row k: the quaternion (w, x, y, z) multiplied by 4 * component k.
    cand = torch.stack(
        [
            torch.stack([sq[:, 0], m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, sq[:, 1], m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, sq[:, 2], m12 + m21], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, sq[:, 3]], dim=-1),
        ],
        dim=1,
    )  # (N, 4, 4)
    best = sq.argmax(dim=-1)  # (N,)
    q = cand[torch.arange(m.shape[0]), best] / (2.0 * sq[torch.arange(m.shape[0]), best].sqrt()[:, None])
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[:, :1] < 0, -q, q)  # real part non-negative
    return q[:, [1, 2, 3, 0]].reshape(*rot.shape[:-2], 4)


def pose_prior(cam2world: torch.Tensor) -> torch.Tensor:
    """(B, S, 4, 4) or (B, S, 3, 4) camera-to-world -> (B, S, 7) ``[t'(3), q_xyzw(4)]``."""
    if cam2world.ndim != 4 or cam2world.shape[-2] not in (3, 4) or cam2world.shape[-1] != 4:
        raise ValueError(f"cam2world must be (B, S, 4, 4), got {tuple(cam2world.shape)}")
    c2w = cam2world if cam2world.dtype == torch.float64 else cam2world.float()
    t = normalize_positions(c2w[..., :3, 3])
    q = rotation_to_quaternion_xyzw(c2w[..., :3, :3])
    return torch.cat([t, q], dim=-1)


def intrinsics_prior(intrinsics: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(B, S, 3, 3) K in pixels of the (height, width) image -> (B, S, 4) ``[fx/W, fy/H, cx/W, cy/H]``."""
    if intrinsics.shape[-2:] != (3, 3):
        raise ValueError(f"intrinsics must be (..., 3, 3), got {tuple(intrinsics.shape)}")
    k = intrinsics if intrinsics.dtype == torch.float64 else intrinsics.float()
    return torch.stack(
        [k[..., 0, 0] / width, k[..., 1, 1] / height, k[..., 0, 2] / width, k[..., 1, 2] / height], dim=-1
    )


def normalize_depth(depth: torch.Tensor, lo_q: float = 0.01, hi_q: float = 0.99) -> torch.Tensor:
    """(N, H, W) z-depth (0 = invalid) -> (N, H, W) in [0, 1] between each view's own percentiles.

    Invalid pixels stay 0. A view without valid pixels stays all-zero.
    """
    out = torch.zeros_like(depth, dtype=torch.float32)
    for i in range(depth.shape[0]):
        d = depth[i].float()
        valid = d > 0
        if not bool(valid.any()):
            continue
        vals = d[valid]
        lo, hi = torch.quantile(vals, lo_q), torch.quantile(vals, hi_q)
        norm = ((d - lo) / (hi - lo).clamp_min(1e-6)).clamp(0.0, 1.0)
        out[i] = torch.where(valid, norm, torch.zeros_like(norm))
    return out
