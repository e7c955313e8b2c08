"""The demo world's camera rig: NAVSIM's 8 cameras with nuPlan-like calibration (the front camera forward,
L0/R0 yawed +-55 deg, L1/R1 +-90, L2/R2 +-140, B0 back), as the logs record it and the renderer projects with it.
Camera axes are OpenCV's (``wamcore.rigid``); ``sensor2lidar_*`` map camera to ego, as in OpenScene."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from navsim_io.logs import ALL_CAMERAS


@dataclass(frozen=True)
class RigCamera:
    name: str
    intrinsic: np.ndarray  # (3, 3) for the rendered image size
    sensor2lidar_rotation: np.ndarray  # (3, 3) camera (OpenCV axes) -> ego
    sensor2lidar_translation: np.ndarray  # (3,) [m]
    distortion: np.ndarray  # (5,), zeros: the renders are ideal pinhole images


# (yaw deg CCW from forward, x, y, z [m] in the rear-axle ego frame, principal-point shift px at 1920x1080)
_RIG = {
    "CAM_F0": (0.0, 1.75, 0.00, 1.55, (2.0, -4.0)),
    "CAM_L0": (55.0, 1.60, 0.45, 1.55, (-3.0, 2.5)),
    "CAM_R0": (-55.0, 1.60, -0.45, 1.55, (1.5, 3.0)),
    "CAM_L1": (90.0, 1.00, 0.90, 1.60, (0.0, 0.0)),
    "CAM_R1": (-90.0, 1.00, -0.90, 1.60, (0.0, 0.0)),
    "CAM_L2": (140.0, 0.00, 0.85, 1.60, (0.0, 0.0)),
    "CAM_R2": (-140.0, 0.00, -0.85, 1.60, (0.0, 0.0)),
    "CAM_B0": (180.0, -0.80, 0.00, 1.60, (0.0, 0.0)),
}
_FOCAL_PX_1920 = 1545.0  # nuPlan-like focal length for 1920x1080 (about 64 deg horizontal field of view)
_CAM_PITCH_DOWN_RAD = math.radians(2.0)


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


# OpenCV camera axes (x right, y down, z forward) expressed in the ego frame of a forward camera.
_CV_TO_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def navsim_like_rig(image_size: tuple[int, int] = (1920, 1080)) -> dict[str, RigCamera]:
    """The 8-camera rig: front camera forward, L0/R0 yawed +-55 deg, L1/R1 +-90, L2/R2 +-140, B0 back."""
    w, h = image_size
    sx, sy = w / 1920.0, h / 1080.0
    rig = {}
    for i, name in enumerate(ALL_CAMERAS):
        yaw_deg, x, y, z, (dcx, dcy) = _RIG[name]
        roll = math.radians(0.3 * ((i % 3) - 1))  # a slightly imperfect mount, as real rigs are
        rot = _rot_z(math.radians(yaw_deg)) @ _rot_y(_CAM_PITCH_DOWN_RAD) @ _rot_x(roll) @ _CV_TO_FORWARD
        k = np.array(
            [
                [_FOCAL_PX_1920 * sx, 0.0, w / 2 + dcx * sx],
                [0.0, _FOCAL_PX_1920 * sy, h / 2 + dcy * sy],
                [0.0, 0.0, 1.0],
            ]
        )
        rig[name] = RigCamera(name, k, rot, np.array([x, y, z], dtype=np.float64), np.zeros(5))
    return rig
