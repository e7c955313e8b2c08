"""The NAVSIM devkit's agent-facing dataclasses, as the agent uses them with or without navsim installed.

With the devkit importable (``navsim``, and nuplan-devkit for ``TrajectorySampling``) these names are the
devkit's own classes, so the agent returns what ``run_pdm_score`` expects. Without it they are this module's
dataclasses with the same names, fields and meaning (navsim/common/dataclasses.py), so the agent, its tests
and a user's own loop work from a plain install:

* ``Camera``: ``image`` (H, W, 3) uint8 RGB, ``sensor2lidar_rotation`` (3, 3), ``sensor2lidar_translation``
  (3,) (camera -> ego), ``intrinsics`` (3, 3) K of the full image, ``distortion`` (5,), ``camera_path``; a
  camera the agent's SensorConfig did not ask for is ``Camera()``, all None.
* ``Cameras``: one ``Camera`` per channel, lower-case: ``cam_f0, cam_l0, cam_l1, cam_l2, cam_r0, cam_r1, cam_r2,
  cam_b0``.
* ``EgoStatus``: ``ego_pose`` (3,) (x, y, heading) local to the current frame, ``ego_velocity`` (2,),
  ``ego_acceleration`` (2,) (each in its own frame's ego axes), ``driving_command`` (4,) one-hot,
  ``in_global_frame`` (False in an AgentInput).
* ``AgentInput``: ``ego_statuses``, ``cameras``, ``lidars``, one entry per history frame, the last = current.
* ``SensorConfig``: per sensor ``bool`` (every history frame) or ``list[int]`` (those history indices).
* ``Trajectory``: ``poses`` (num_poses, 3) float32 local to the current ego pose, ``trajectory_sampling``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

CAMERA_FIELDS: tuple[str, ...] = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")
"""NAVSIM's camera fields of ``Cameras`` and ``SensorConfig`` (the OpenScene channel names, lower-cased)."""
SENSOR_FIELDS: tuple[str, ...] = (*CAMERA_FIELDS, "lidar_pc")


@dataclass
class OwnCamera:
    image: np.ndarray | None = None
    sensor2lidar_rotation: np.ndarray | None = None
    sensor2lidar_translation: np.ndarray | None = None
    intrinsics: np.ndarray | None = None
    distortion: np.ndarray | None = None
    camera_path: Path | None = None


@dataclass
class OwnCameras:
    cam_f0: OwnCamera
    cam_l0: OwnCamera
    cam_l1: OwnCamera
    cam_l2: OwnCamera
    cam_r0: OwnCamera
    cam_r1: OwnCamera
    cam_r2: OwnCamera
    cam_b0: OwnCamera


@dataclass
class OwnLidar:
    lidar_pc: np.ndarray | None = None
    lidar_path: Path | None = None


@dataclass
class OwnEgoStatus:
    ego_pose: np.ndarray
    ego_velocity: np.ndarray
    ego_acceleration: np.ndarray
    driving_command: np.ndarray
    in_global_frame: bool = False


@dataclass
class OwnAgentInput:
    ego_statuses: list[Any]
    cameras: list[Any]
    lidars: list[Any] = field(default_factory=list)


@dataclass
class OwnSensorConfig:
    cam_f0: bool | list[int]
    cam_l0: bool | list[int]
    cam_l1: bool | list[int]
    cam_l2: bool | list[int]
    cam_r0: bool | list[int]
    cam_r1: bool | list[int]
    cam_r2: bool | list[int]
    cam_b0: bool | list[int]
    lidar_pc: bool | list[int]

    def get_sensors_at_iteration(self, iteration: int) -> list[str]:
        """The sensors loaded at history index ``iteration`` (navsim's method of the same name)."""
        return [name for name, include in dataclasses.asdict(self).items()
                if (isinstance(include, bool) and include) or (isinstance(include, list) and iteration in include)]


@dataclass
class OwnTrajectorySampling:
    """nuplan's TrajectorySampling: two of num_poses, time_horizon, interval_length give the third."""

    num_poses: int | None = None
    time_horizon: float | None = None
    interval_length: float | None = None

    def __post_init__(self) -> None:
        n, h, dt = self.num_poses, self.time_horizon, self.interval_length
        if n is None and h is not None and dt is not None:
            self.num_poses = int(round(h / dt))
        elif h is None and n is not None and dt is not None:
            self.time_horizon = n * dt
        elif dt is None and n is not None and h is not None:
            self.interval_length = h / n
        if None in (self.num_poses, self.time_horizon, self.interval_length):
            raise ValueError(f"a trajectory sampling needs two of num_poses, time_horizon, interval_length: {self}")


@dataclass
class OwnTrajectory:
    poses: np.ndarray
    trajectory_sampling: Any = field(default_factory=lambda: OwnTrajectorySampling(time_horizon=4, interval_length=0.5))


def _devkit() -> dict[str, Any] | None:
    try:
        from navsim.agents.abstract_agent import AbstractAgent
        from navsim.common.dataclasses import AgentInput, Camera, Cameras, EgoStatus, Lidar, SensorConfig, Trajectory
        from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
    except ImportError:
        return None
    return {"AbstractAgent": AbstractAgent, "AgentInput": AgentInput, "Camera": Camera, "Cameras": Cameras,
            "EgoStatus": EgoStatus, "Lidar": Lidar, "SensorConfig": SensorConfig, "Trajectory": Trajectory,
            "TrajectorySampling": TrajectorySampling}


_DEVKIT = _devkit()
NAVSIM_INSTALLED = _DEVKIT is not None
"""Whether the classes below are the devkit's (navsim and nuplan importable when this module was loaded)."""

if _DEVKIT is not None:
    AbstractAgent: Any = _DEVKIT["AbstractAgent"]
    AgentInput: Any = _DEVKIT["AgentInput"]
    Camera: Any = _DEVKIT["Camera"]
    Cameras: Any = _DEVKIT["Cameras"]
    EgoStatus: Any = _DEVKIT["EgoStatus"]
    Lidar: Any = _DEVKIT["Lidar"]
    SensorConfig: Any = _DEVKIT["SensorConfig"]
    Trajectory: Any = _DEVKIT["Trajectory"]
    TrajectorySampling: Any = _DEVKIT["TrajectorySampling"]
else:
    import torch

    class _StandaloneAgent(torch.nn.Module):
        """navsim's AbstractAgent constructor (a torch Module holding the trajectory sampling), for use
        without the devkit."""

        def __init__(self, trajectory_sampling: Any, requires_scene: bool = False):
            super().__init__()
            self.requires_scene = requires_scene
            self._trajectory_sampling = trajectory_sampling

    AbstractAgent = _StandaloneAgent
    AgentInput, Camera, Cameras, EgoStatus, Lidar = OwnAgentInput, OwnCamera, OwnCameras, OwnEgoStatus, OwnLidar
    SensorConfig, Trajectory, TrajectorySampling = OwnSensorConfig, OwnTrajectory, OwnTrajectorySampling
