"""The sample contract: what one Latent-WAM sample means, shared by the pipeline that writes it and the
trainer, evaluation and agents that read it. Every other module takes these facts from here.

* Cameras: CAM_L0, CAM_F0, CAM_R0 in that order (paper §4.1: left, front, right views of the current frame).
* Frames: a sample references the frames at ``FRAME_OFFSETS`` (2 Hz steps) around its current frame 0: one
  history frame 1.5 s back, the current frame, and the frames 2 s and 4 s ahead that the world model predicts
  (paper §3.3, §4.1).
* Ego status, per frame, float32 ``[command one-hot (4), vx, vy, ax, ay]`` in that frame's own ego frame:
  NAVSIM's ``EgoStatus`` (driving_command, ego_velocity, ego_acceleration) in TransFuser's order.
* Driving command order (OpenScene ``driving_command``): left, forward, right, unknown.
* Trajectory target: ``NUM_TRAJECTORY_POSES`` SE(2) poses (x forward, y left, heading CCW in rad, wrapped to
  [-pi, pi] as ``wamcore.rigid.wrap_angle`` does) at ``POSE_INTERVAL_S`` steps, local to the current ego pose
  (NAVSIM's 4 s horizon).
* The crop the encoder sees: ``CROP_HW`` (height, width) = 224 x 448, a centre crop of the 1920x1080 camera
  image resized to 455x256 (paper App. B.1). Sizes are (height, width) everywhere in code; only the on-disk
  preprocessing record of the cache keeps its original ``*_size_wh`` keys (see ``cache.preprocess``).
"""

from __future__ import annotations

import numpy as np

CAMERAS: tuple[str, ...] = ("CAM_L0", "CAM_F0", "CAM_R0")
"""Default camera order of a cache and of the model's views."""

FRAME_OFFSETS: tuple[int, ...] = (-3, 0, 4, 8)
"""Default frame offsets of a sample relative to its current frame, in 0.5 s log steps."""

FRAME_INTERVAL_S = 0.5
"""Time between consecutive log frames (OpenScene logs are 2 Hz)."""

COMMAND_NAMES: tuple[str, ...] = ("left", "forward", "right", "unknown")
"""Driving-command one-hot order."""

NUM_COMMANDS = len(COMMAND_NAMES)

EGO_STATUS_FIELDS: tuple[str, ...] = (*(f"command_{c}" for c in COMMAND_NAMES), "vx", "vy", "ax", "ay")
"""Names of the ego-status columns, in order."""

NUM_EGO_STATUS = len(EGO_STATUS_FIELDS)
COMMAND_SLICE = slice(0, NUM_COMMANDS)
"""The command one-hot inside an ego-status row."""
VELOCITY_SLICE = slice(NUM_COMMANDS, NUM_COMMANDS + 2)
"""(vx, vy) in m/s inside an ego-status row."""
ACCELERATION_SLICE = slice(NUM_COMMANDS + 2, NUM_COMMANDS + 4)
"""(ax, ay) in m/s^2 inside an ego-status row."""

NUM_TRAJECTORY_POSES = 8
"""Poses of a trajectory target (NAVSIM: 4 s at 2 Hz)."""
POSE_INTERVAL_S = 0.5
"""Time between trajectory poses."""

SOURCE_HW: tuple[int, int] = (1080, 1920)
"""(height, width) of the OpenScene camera images."""
RESIZE_HW: tuple[int, int] = (256, 455)
"""(height, width) the source is resized to before cropping (paper App. B.1)."""
CROP_HW: tuple[int, int] = (224, 448)
"""(height, width) of the centre crop the encoder sees (paper App. B.1; 16 x 32 patches of 14 px)."""


def ego_status_row(driving_command: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray) -> np.ndarray:
    """(NUM_EGO_STATUS,) float32 ego-status row ``[command one-hot (4), vx, vy, ax, ay]`` from NAVSIM's
    ``EgoStatus`` fields (``driving_command`` one-hot, ``ego_velocity``, ``ego_acceleration``), as the cache
    stores it and the model reads it."""
    row = np.concatenate([np.asarray(driving_command, np.float32).reshape(NUM_COMMANDS),
                          np.asarray(velocity, np.float32).reshape(2), np.asarray(acceleration, np.float32).reshape(2)])
    return row.astype(np.float32, copy=False)


def command_index(driving_command: np.ndarray) -> int:
    """Index in ``COMMAND_NAMES`` of a driving-command one-hot (the sample's ``command``)."""
    return int(np.argmax(np.asarray(driving_command)))
