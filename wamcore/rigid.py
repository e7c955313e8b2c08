"""Rigid-body math of NAVSIM's frames: angles, SE(2) poses, quaternions, camera extrinsics and projection.

Pixel convention (of :func:`project_points`, of the cache's preprocessing ``cache.preprocess`` and of the
synthetic world's renderer ``demoworld.render``): continuous image coordinates have the image's top-left
*corner* at (0, 0), so pixel (col i, row j) covers [i, i+1) x [j, j+1) and its centre is at (i + 0.5, j + 0.5);
``u = K @ p_cam / z`` is in these coordinates.

Camera frames use OpenCV axes (x right, y down, z forward); NAVSIM's ``sensor2lidar_rotation`` /
``sensor2lidar_translation`` map a camera point to the ego ("lidar") frame: ``p_ego = R @ p_cam + t``
(as navsim's camera loader and OpenScene's calibration store them). SE(2) poses are (x, y, heading) with x
forward, y left, heading CCW. A leaf of the project: numpy only.
"""

from __future__ import annotations

import numpy as np

# ---------------------------------------------------------------------------------------------------
# Angles, SE(2) and quaternions


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi] the way NAVSIM does (``atan2(sin a, cos a)``), in float64."""
    a = np.asarray(angle, dtype=np.float64)
    wrapped: np.ndarray = np.arctan2(np.sin(a), np.cos(a))
    return wrapped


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
    z-y-x yaw (+ qx qy). NAVSIM takes every ego heading from it
    (``Quaternion(*ego2global_rotation).yaw_pitch_roll[0]``).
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
