"""Camera preprocessing geometry and NAVSIM's SE(2)/quaternion math.

Pixel convention (used by every function here and by the synthetic world's renderer): continuous image
coordinates have the image's top-left *corner* at (0, 0), so pixel (col i, row j) covers
[i, i+1) x [j, j+1) and its centre is at (i + 0.5, j + 0.5); ``u = K @ p_cam / z`` is in these
coordinates. Under this convention ``cv2.resize`` (INTER_AREA and INTER_LINEAR both align pixel areas:
dst centre x' + 0.5 = (x + 0.5) * s) is exactly the scaling ``u' = s * u``, and a crop is exactly the
shift ``u'' = u' - offset``; this is why the paper's K' formula (App. B.2) is exact here.
(With OpenCV's other convention, pixel centres on integers, the scaling would be off by 0.5 * (1 - s)
px, 0.38 px at 1920 -> 455. NAVSIM/nuPlan do not document which one their K uses; the difference stays
below half a crop pixel.)

Camera frames use OpenCV axes (x right, y down, z forward); NAVSIM's ``sensor2lidar_rotation`` /
``sensor2lidar_translation`` map a camera point to the ego ("lidar") frame: ``p_ego = R @ p_cam + t``
(as navsim's camera loader and OpenScene's calibration store them). SE(2) poses are (x, y, heading) with x forward, y left, heading CCW.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from cache.sample import CROP_HW, RESIZE_HW, SOURCE_HW, wrap_angle
from wamcore.config import ConfigError

from .errors import ImageError

# ---------------------------------------------------------------------------------------------------
# Angles, SE(2) and quaternions


def absolute_to_relative_se2(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Global (x, y, heading) poses ``(..., 3)`` expressed in the frame of ``origin`` ``(3,)``.

    NAVSIM's ``convert_absolute_to_relative_se2_array`` does the same: the offset is rotated
    by -theta_0 and the heading difference is wrapped with atan2.
    """
    poses = np.asarray(poses, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    x0, y0, t0 = origin
    c, s = np.cos(t0), np.sin(t0)
    dx = poses[..., 0] - x0
    dy = poses[..., 1] - y0
    out = np.empty(poses.shape, dtype=np.float64)  # (..., 3)
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    out[..., 2] = wrap_angle(poses[..., 2] - t0)
    return out


def relative_to_absolute_se2(local_poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Inverse of :func:`absolute_to_relative_se2` (nuPlan ``relative_to_absolute_poses``); heading wrapped."""
    local_poses = np.asarray(local_poses, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    x0, y0, t0 = origin
    c, s = np.cos(t0), np.sin(t0)
    xl = local_poses[..., 0]
    yl = local_poses[..., 1]
    out = np.empty(local_poses.shape, dtype=np.float64)  # (..., 3)
    out[..., 0] = x0 + c * xl - s * yl
    out[..., 1] = y0 + s * xl + c * yl
    out[..., 2] = wrap_angle(t0 + local_poses[..., 2])
    return out


def quaternion_yaw(q_wxyz: np.ndarray) -> float:
    """Yaw of a quaternion given as [qw, qx, qy, qz], exactly as pyquaternion's ``yaw_pitch_roll[0]``.

    pyquaternion normalises first and then uses atan2(2(qw qz - qx qy), 1 - 2(qy^2 + qz^2)) -- note the
    minus sign: it is the yaw of the decomposition R = R_x(roll) R_y(pitch) R_z(yaw), not the textbook
    z-y-x yaw (+ qx qy). NAVSIM takes every ego heading from it (``Quaternion(*ego2global_rotation).yaw_pitch_roll[0]``).
    """
    q = np.asarray(q_wxyz, dtype=np.float64)
    w, x, y, z = q / np.sqrt(np.dot(q, q))
    return float(np.arctan2(2.0 * (w * z - x * y), 1.0 - 2.0 * (y * y + z * z)))


def quaternion_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of [w, x, y, z] quaternions (rotation b first, then a)."""
    aw, ax, ay, az = np.asarray(a, dtype=np.float64)
    bw, bx, by, bz = np.asarray(b, dtype=np.float64)
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quaternion_from_yaw_pitch_roll(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """[w, x, y, z] of R = R_x(roll) R_y(pitch) R_z(yaw), the decomposition pyquaternion's yaw inverts,
    so ``quaternion_yaw(quaternion_from_yaw_pitch_roll(y, p, r)) == y`` up to rounding."""
    qx = np.array([np.cos(roll / 2), np.sin(roll / 2), 0.0, 0.0])
    qy = np.array([np.cos(pitch / 2), 0.0, np.sin(pitch / 2), 0.0])
    qz = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    return quaternion_multiply(quaternion_multiply(qx, qy), qz)


def quaternion_to_rotation(q_wxyz: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix of a [w, x, y, z] quaternion (normalised first)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    w, x, y, z = q / np.sqrt(np.dot(q, q))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


# ---------------------------------------------------------------------------------------------------
# Extrinsics


def cam2ego_matrix(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Camera -> ego 4x4 ``[[R, t], [0, 1]]`` from sensor2lidar_rotation (..., 3, 3) and _translation (..., 3)."""
    rotation = np.asarray(rotation, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    out = np.zeros(rotation.shape[:-2] + (4, 4), dtype=np.float64)  # (..., 4, 4)
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def ego2cam_matrix(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Ego -> camera 4x4, the inverse of :func:`cam2ego_matrix`: ``[[R^T, -R^T t], [0, 1]]``."""
    rotation = np.asarray(rotation, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    rt = np.swapaxes(rotation, -1, -2)  # (..., 3, 3)
    out = np.zeros(rotation.shape[:-2] + (4, 4), dtype=np.float64)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, translation)
    out[..., 3, 3] = 1.0
    return out


def rigid_inverse(transform: np.ndarray) -> np.ndarray:
    """Inverse of rigid 4x4 transforms (..., 4, 4) without a general matrix inverse."""
    transform = np.asarray(transform, dtype=np.float64)
    return ego2cam_matrix(transform[..., :3, :3], transform[..., :3, 3])


def relative_cam2world(cam2ego: np.ndarray) -> np.ndarray:
    """Camera-to-world poses relative to view 0: ``inv(c2e_0) @ c2e_i`` for (M, 4, 4) -> (M, 4, 4).

    This is what the geometry teacher takes (OpenCV axes, view 0 = identity, as
    VGGT and WorldMirror define their camera inputs). The world frame is view 0's camera frame.
    """
    cam2ego = np.asarray(cam2ego, dtype=np.float64)
    if cam2ego.ndim != 3 or cam2ego.shape[1:] != (4, 4):
        raise ValueError(f"expected cam2ego of shape (M, 4, 4), got {cam2ego.shape}")
    return rigid_inverse(cam2ego[0])[None] @ cam2ego  # (M, 4, 4)


def project_points(
    intrinsics: np.ndarray, ego2cam: np.ndarray, points_ego: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project ego-frame points (N, 3) with K (3, 3) and ego->camera (4, 4).

    Returns ``(uv (N, 2), depth (N,))`` in the corner pixel convention of this module; points with
    depth <= 0 get meaningless uv (the caller filters on depth).
    """
    points_ego = np.asarray(points_ego, dtype=np.float64)
    p_cam = points_ego @ ego2cam[:3, :3].T + ego2cam[:3, 3]  # (N, 3)
    z = p_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = p_cam @ np.asarray(intrinsics, dtype=np.float64).T  # (N, 3)
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, z


# ---------------------------------------------------------------------------------------------------
# Image preprocessing (paper App. B.1) and intrinsics (App. B.2)

_INTERPOLATION = {"area": cv2.INTER_AREA, "linear": cv2.INTER_LINEAR}


@dataclass(frozen=True)
class PreprocessConfig:
    """Resize then centre-crop; all sizes are (height, width) pairs in pixels."""

    source_hw: tuple[int, int] = SOURCE_HW
    """(H, W) of the camera images as stored (NAVSIM: 1080x1920); other sizes raise an ImageError."""
    resize_hw: tuple[int, int] = RESIZE_HW
    """(H, W) after the resize (paper App. B.1)."""
    crop_hw: tuple[int, int] = CROP_HW
    """(H, W) of the centre crop (paper App. B.1); must fit inside resize_hw."""
    interpolation: str = "area"
    """cv2 resize filter: "area" (default: an anti-aliased box filter, right for a 4.2x downscale;
    it keeps blob centroids exact) or "linear" (samples 2x2 source pixels, aliases at this scale).
    The paper does not say which it used."""

    def __post_init__(self) -> None:
        for name in ("source_hw", "resize_hw", "crop_hw"):
            value = getattr(self, name)
            if (
                not isinstance(value, (tuple, list))
                or len(value) != 2
                or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0 for v in value)
            ):
                raise ConfigError(f"expected a (height, width) pair of positive integers, got {value!r}", key=name)
            object.__setattr__(self, name, (int(value[0]), int(value[1])))
        (rh, rw), (ch, cw) = self.resize_hw, self.crop_hw
        if cw > rw or ch > rh:
            raise ConfigError(
                f"crop_hw {self.crop_hw} must fit inside resize_hw {self.resize_hw}: "
                "lower crop_hw or raise resize_hw",
                key="crop_hw",
            )
        if self.interpolation not in _INTERPOLATION:
            raise ConfigError(
                f"expected one of {sorted(_INTERPOLATION)}, got {self.interpolation!r}", key="interpolation"
            )

    @property
    def scale(self) -> tuple[float, float]:
        """(s_x, s_y) = resize / source (paper App. B.2)."""
        return (self.resize_hw[1] / self.source_hw[1], self.resize_hw[0] / self.source_hw[0])


def crop_offsets(cfg: PreprocessConfig) -> tuple[int, int]:
    """(o_x, o_y): the integer pixel offsets of the centre crop in the resized image, ``(resize - crop) // 2``.

    The paper writes Delta = (resize - crop) / 2, which is 3.5 px in x at its sizes (455 -> 448); a pixel
    grid can only be cut at whole pixels, so the crop starts at column 3 and K' subtracts the 3 px that
    were actually cut (using 3.5 would put K' half a pixel off the stored pixels). Equal to the paper's
    value whenever resize - crop is even (y: 16).
    """
    (rh, rw), (ch, cw) = cfg.resize_hw, cfg.crop_hw
    return ((rw - cw) // 2, (rh - ch) // 2)


def preprocess_image(image: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    """Resize a (H, W, 3) uint8 image to ``resize_hw`` and centre-crop it to ``crop_hw``.

    Returns a C-contiguous (crop_h, crop_w, 3) uint8 array.
    """
    sh, sw = cfg.source_hw
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ImageError(f"expected a (H, W, 3) uint8 image, got {image.shape} {image.dtype}")
    if image.shape[:2] != (sh, sw):
        raise ImageError(
            f"expected an image of {sw}x{sh} (the source size), got {image.shape[1]}x{image.shape[0]}: "
            "set the source size (wam-cache build --source-size WxH) to the size of the stored images"
        )
    rh, rw = cfg.resize_hw
    if (rh, rw) == (sh, sw):
        resized = image
    else:
        # cv2 takes the destination size as (width, height)
        resized = cv2.resize(image, (rw, rh), interpolation=_INTERPOLATION[cfg.interpolation])  # (rh, rw, 3)
    ox, oy = crop_offsets(cfg)
    ch, cw = cfg.crop_hw
    return np.ascontiguousarray(resized[oy : oy + ch, ox : ox + cw])


def adjust_intrinsics(intrinsics: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    """K' of the crop from K of the source image, paper App. B.2: f'_x = f_x s_x, c'_x = c_x s_x - o_x,
    f'_y = f_y s_y, c'_y = c_y s_y - o_y, with (o_x, o_y) = :func:`crop_offsets`.

    Accepts (..., 3, 3); computed as ``A @ K`` with A = [[s_x, 0, -o_x], [0, s_y, -o_y], [0, 0, 1]], which is
    the paper's formula for a pinhole K (and also scales a skew term consistently). Returns float64.
    """
    k = np.asarray(intrinsics, dtype=np.float64)
    if k.shape[-2:] != (3, 3):
        raise ValueError(f"expected K of shape (..., 3, 3), got {k.shape}")
    sx, sy = cfg.scale
    ox, oy = crop_offsets(cfg)
    a = np.array([[sx, 0.0, -ox], [0.0, sy, -oy], [0.0, 0.0, 1.0]])
    return a @ k
