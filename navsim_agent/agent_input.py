"""A NAVSIM ``AgentInput`` for one token, built from the raw logs and images by the project's own NAVSIM reader.

It is built the way navsim's ``AgentInput.from_scene_dict_list`` builds it for ``run_pdm_score``: the
``num_history_frames`` log frames ending at the token's frame (the current frame is the last); per frame an
``EgoStatus`` whose ``ego_pose`` is local to the current frame (float32), ``ego_velocity`` /
``ego_acceleration`` from ``ego_dynamic_state`` (float32, each in its own frame's ego axes) and the raw
``driving_command``; per frame a ``Cameras`` in which the cameras the SensorConfig asks for at that history
index hold their decoded image and calibration and every other camera is ``Camera()``; an empty ``Lidar()``
per frame (the agent asks for no LiDAR). Images are decoded by the decoder the cache build uses
(``navsim_io.images.load_image``: libjpeg-turbo, as navsim's PIL load), so an agent fed this input sees
the very pixels the cache's crops were cut from.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from navsim_io.images import load_image
from navsim_io.logs import FrameRecord, load_log, parse_frame_parts
from wamcore.rigid import absolute_to_relative_se2

from . import navsim_types as nt
from .errors import AgentInputError


def agent_input_from_log(log_path: str | Path, sensor_root: str | Path, token: str, *, sensor_config: Any,
                         num_history_frames: int = 4) -> Any:
    """The AgentInput navsim gives an agent for ``token`` of the log ``log_path`` (images under
    ``sensor_root``, the split's sensor_blobs folder), loading the sensors ``sensor_config`` asks for."""
    frames = load_log(log_path)
    tokens = [str(f.get("token")) for f in frames]
    if token not in tokens:
        raise AgentInputError(f"token {token!r} is not a frame of this log", path=log_path)
    now = tokens.index(token)
    if now + 1 < num_history_frames:
        raise AgentInputError(f"token {token!r} is frame {now} of its log: fewer than {num_history_frames} "
                              f"history frames precede it", path=log_path)
    window = list(range(now + 1 - num_history_frames, now + 1))  # the last one is the current frame
    wanted = [[s for s in sensor_config.get_sensors_at_iteration(h) if s in nt.CAMERA_FIELDS]
              for h in range(num_history_frames)]  # lower-case camera names per history index
    parsed = [parse_frame_parts(frames[i], log_path=log_path, cameras=[w.upper() for w in names], index=i)
              for i, names in zip(window, wanted)]
    local = absolute_to_relative_se2(np.stack([p.record.pose for p in parsed]), parsed[-1].record.pose)  # (T, 3)
    ego_statuses, cameras, lidars = [], [], []
    for h, (i, part) in enumerate(zip(window, parsed)):
        rec = part.record
        ego_statuses.append(nt.EgoStatus(
            ego_pose=np.asarray(local[h], np.float32), ego_velocity=np.asarray(rec.velocity, np.float32),
            ego_acceleration=np.asarray(rec.acceleration, np.float32),
            driving_command=np.asarray(frames[i]["driving_command"])))
        if part.camera_problem is not None:
            raise part.camera_problem
        cameras.append(_cameras(rec, wanted[h], sensor_root))
        lidars.append(nt.Lidar())
    return nt.AgentInput(ego_statuses, cameras, lidars)


def _cameras(rec: FrameRecord, wanted: list[str], sensor_root: str | Path) -> Any:
    """One frame's ``Cameras``: the ``wanted`` ones (lower-case names) loaded, the others ``Camera()``."""
    loaded = {}
    has_path = "camera_path" in {f.name for f in dataclasses.fields(nt.Camera)}  # navsim >= 2 added it
    for name in wanted:
        cam = rec.cameras[name.upper()]
        loaded[name] = nt.Camera(
            image=load_image(sensor_root, cam.data_path, token=rec.token),
            sensor2lidar_rotation=cam.sensor2lidar_rotation, sensor2lidar_translation=cam.sensor2lidar_translation,
            intrinsics=cam.intrinsic, distortion=cam.distortion, **({"camera_path": cam.data_path} if has_path else {}))
    return nt.Cameras(**{name: loaded.get(name, nt.Camera()) for name in nt.CAMERA_FIELDS})
