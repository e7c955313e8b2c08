"""Reader of NAVSIM / OpenScene logs: ``navsim_logs/<data_split>/<log>.pkl`` and ``sensor_blobs/<data_split>/``.

A log pickle is a plain list of per-frame dicts at 2 Hz in temporal order (OpenScene's format).
:func:`load_log` returns those raw dicts; :func:`parse_frame` validates one and turns it into a typed
:class:`FrameRecord` holding what the cache build and the NAVSIM agent use: the global pose (x, y, pyquaternion
yaw), the ego dynamics in the frame's own ego frame, the driving command, the route and, per configured camera,
the image path and calibration. Every problem raises a typed error from :mod:`navsim_io.errors` naming the
file, the token and (for calibration) the camera. The images themselves are :mod:`navsim_io.images`'s.

Like NAVSIM, this unpickles the log files: only read logs from sources you trust.
"""

from __future__ import annotations

import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cache import sample as contract
from wamcore.rigid import quaternion_yaw

from .errors import DataRootError, FrameError, ImagePathError, LogReadError, MissingCameraError
from .images import image_path_problem

#: The 8 OpenScene camera channels, in the order OpenScene writes them.
ALL_CAMERAS: tuple[str, ...] = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")

DATA_ROOT_ENV = "OPENSCENE_DATA_ROOT"


# ---------------------------------------------------------------------------------------------------
# Paths


def resolve_data_root(data_root: str | Path | None) -> Path:
    """The OpenScene data root: ``data_root`` if given, else ``$OPENSCENE_DATA_ROOT``; must be a folder."""
    if data_root is None or str(data_root) == "":
        env = os.environ.get(DATA_ROOT_ENV)
        if not env:
            raise DataRootError(
                f"no data root given: pass --data-root or set ${DATA_ROOT_ENV} to the folder that holds "
                "navsim_logs/ and sensor_blobs/"
            )
        data_root = env
    root = Path(data_root).expanduser()
    if not root.is_dir():
        raise DataRootError("data root does not exist or is not a folder", path=root)
    return root


def _list_subfolders(folder: Path) -> list[str]:
    try:
        return sorted(p.name for p in folder.iterdir() if p.is_dir())
    except OSError:
        return []


def logs_dir(data_root: str | Path, data_split: str, *, must_exist: bool = True) -> Path:
    """``<data_root>/navsim_logs/<data_split>``; a DataRootError naming the available splits if missing."""
    path = Path(data_root) / "navsim_logs" / data_split
    if must_exist and not path.is_dir():
        have = _list_subfolders(Path(data_root) / "navsim_logs")
        raise DataRootError(f"no log folder for data split {data_split!r} (navsim_logs/ has: {have})", path=path)
    return path


def sensor_root(data_root: str | Path, data_split: str, *, must_exist: bool = True) -> Path:
    """``<data_root>/sensor_blobs/<data_split>``, the folder camera ``data_path`` values are relative to."""
    path = Path(data_root) / "sensor_blobs" / data_split
    if must_exist and not path.is_dir():
        have = _list_subfolders(Path(data_root) / "sensor_blobs")
        raise DataRootError(
            f"no sensor folder for data split {data_split!r} (sensor_blobs/ has: {have})", path=path
        )
    return path


# ---------------------------------------------------------------------------------------------------
# Log pickles


def load_log(pkl_path: str | Path) -> list[dict[str, Any]]:
    """The raw frame dicts of one log pickle, in file (temporal) order."""
    pkl_path = Path(pkl_path)
    try:
        with open(pkl_path, "rb") as f:
            frames = pickle.load(f)
    except FileNotFoundError as exc:
        raise LogReadError("log pickle not found", path=pkl_path) from exc
    except OSError as exc:
        raise LogReadError(f"cannot read log pickle: {exc.strerror or exc}", path=pkl_path) from exc
    except EOFError as exc:
        raise LogReadError("log pickle is truncated (unexpected end of file)", path=pkl_path) from exc
    except Exception as exc:
        raise LogReadError(
            f"log pickle is corrupt or not a NAVSIM log ({type(exc).__name__}: {exc})", path=pkl_path
        ) from exc
    if not isinstance(frames, list):
        raise LogReadError(f"expected a list of frame dicts, got {type(frames).__name__}", path=pkl_path)
    for i, frame in enumerate(frames):
        if not isinstance(frame, dict):
            raise LogReadError(f"frame {i} is a {type(frame).__name__}, expected a dict", path=pkl_path)
    return frames


# ---------------------------------------------------------------------------------------------------
# Typed frames


@dataclass(frozen=True)
class CameraRecord:
    """One camera of one frame: image path (relative to the sensor root) and calibration."""

    name: str
    data_path: str
    intrinsic: np.ndarray  # (3, 3) float64, K of the full-resolution image
    sensor2lidar_rotation: np.ndarray  # (3, 3) float64, camera -> ego rotation
    sensor2lidar_translation: np.ndarray  # (3,) float64, camera -> ego translation [m]
    distortion: np.ndarray  # (5,) float64 (k1, k2, p1, p2, k3), kept as metadata, never applied (as NAVSIM)


@dataclass(frozen=True)
class FrameRecord:
    """One validated log frame."""

    token: str
    log_name: str
    timestamp: int  # microseconds
    pose: np.ndarray  # (3,) float64 global (x, y, yaw) of the rear axle, yaw as pyquaternion
    velocity: np.ndarray  # (2,) float64 (vx, vy) m/s in this frame's ego frame
    acceleration: np.ndarray  # (2,) float64 (ax, ay) m/s^2 in this frame's ego frame
    driving_command: np.ndarray  # (NUM_COMMANDS,) int64 one-hot in cache.sample.COMMAND_NAMES order
    roadblock_ids: tuple[str, ...]
    cameras: dict[str, CameraRecord] = field(default_factory=dict)
    ego_known: bool = True
    """False when the entry's dynamics or driving command are unusable: then it gives no ego status."""

    @property
    def command(self) -> int:
        """Index of the driving command in cache.sample.COMMAND_NAMES."""
        return contract.command_index(self.driving_command)

    @property
    def has_route(self) -> bool:
        return len(self.roadblock_ids) > 0

    @property
    def ego_status(self) -> np.ndarray:
        """(NUM_EGO_STATUS,) float32 in the sample contract's layout (cache.sample.EGO_STATUS_FIELDS: command
        one-hot, vx, vy, ax, ay); all NaN when the entry's dynamics or command are unusable."""
        if not self.ego_known:
            return np.full(contract.NUM_EGO_STATUS, np.nan, np.float32)
        return contract.ego_status_row(self.driving_command, self.velocity, self.acceleration)


def _as_array(value: Any, shape: tuple[int, ...], what: str, *, path, token, camera=None) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FrameError(f"{what} is not numeric: {value!r}", path=path, token=token, camera=camera) from exc
    if arr.shape != shape:
        raise FrameError(
            f"expected {what} of shape {shape}, got {arr.shape}", path=path, token=token, camera=camera
        )
    if not np.isfinite(arr).all():
        raise FrameError(f"non-finite {what}: {arr.tolist()}", path=path, token=token, camera=camera)
    return arr


def _close(a: np.ndarray, b: np.ndarray, atol: float = 1e-8) -> bool:
    """``np.allclose(a, b, atol=atol)`` (rtol 1e-5) for finite arrays, without its handling of inf, NaN and
    dtypes: it runs for every camera of every log entry, where np.allclose was a third of the planning time."""
    return bool((np.abs(a - b) <= atol + 1e-5 * np.abs(b)).all())


_PINHOLE_ROW = np.array([0.0, 0.0, 1.0])
_EYE3 = np.eye(3)


def _parse_camera(name: str, raw: Any, *, path, token) -> CameraRecord:
    if not isinstance(raw, dict):
        raise FrameError(
            f"expected a dict of calibration, got {type(raw).__name__}", path=path, token=token, camera=name
        )
    for key in ("data_path", "cam_intrinsic", "sensor2lidar_rotation", "sensor2lidar_translation", "distortion"):
        if key not in raw:
            raise FrameError(f"missing key {key!r}", path=path, token=token, camera=name)
    data_path = raw["data_path"]
    if not isinstance(data_path, str) or not data_path:
        raise FrameError(
            f"data_path must be a non-empty string, got {data_path!r}", path=path, token=token, camera=name
        )
    outside = image_path_problem(data_path)
    if outside:
        raise ImagePathError(outside, path=path, token=token, camera=name)
    k = _as_array(raw["cam_intrinsic"], (3, 3), "K (cam_intrinsic)", path=path, token=token, camera=name)
    if k[0, 0] <= 0 or k[1, 1] <= 0 or not _close(k[2], _PINHOLE_ROW):
        raise FrameError(
            f"K (cam_intrinsic) is not a pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0: {k.tolist()}",
            path=path, token=token, camera=name,
        )
    rot = _as_array(raw["sensor2lidar_rotation"], (3, 3), "sensor2lidar_rotation", path=path, token=token, camera=name)
    if not _close(rot.T @ rot, _EYE3, atol=1e-4) or np.linalg.det(rot) < 0:
        raise FrameError(
            f"sensor2lidar_rotation is not a rotation matrix: {rot.tolist()}", path=path, token=token, camera=name
        )
    trans = _as_array(
        raw["sensor2lidar_translation"], (3,), "sensor2lidar_translation", path=path, token=token, camera=name
    )
    dist = _as_array(raw["distortion"], (5,), "distortion", path=path, token=token, camera=name)
    return CameraRecord(name, data_path, k, rot, trans, dist)


#: Keys without which nothing of an entry is usable: what it is (token, log), when (timestamp) and where (pose).
_CORE_KEYS = ("token", "timestamp", "log_name", "ego2global_translation", "ego2global_rotation")


@dataclass(frozen=True)
class ParsedFrame:
    """A log entry whose core (token, timestamp, pose) is usable, with what else of it is not.

    Each ``*_problem`` is the FrameError of one unusable part of the entry, None when that part is fine. The
    record then carries NaN dynamics and ``ego_known`` False (ego status), no roadblocks (route), or no
    cameras at all (cameras), so a caller keeps what the entry still gives: its pose for trajectory targets,
    its ego status, its images."""

    record: FrameRecord
    ego_problem: FrameError | None = None
    route_problem: FrameError | None = None
    camera_problem: FrameError | None = None

    @property
    def problems(self) -> tuple[FrameError, ...]:
        """The problems in the order ``parse_frame`` checks them."""
        return tuple(p for p in (self.ego_problem, self.route_problem, self.camera_problem) if p is not None)


def parse_frame(
    raw: dict[str, Any],
    *,
    log_path: str | Path,
    cameras: Sequence[str] = contract.CAMERAS,
    index: int | None = None,
) -> FrameRecord:
    """Validate one raw frame dict and convert it to a :class:`FrameRecord` with ``cameras`` (in order).

    Raises the entry's first problem as a FrameError. ``index`` (the frame's position in its log) only makes
    error messages more precise.
    """
    parsed = parse_frame_parts(raw, log_path=log_path, cameras=cameras, index=index)
    if parsed.problems:
        raise parsed.problems[0]
    return parsed.record


def parse_frame_parts(
    raw: dict[str, Any],
    *,
    log_path: str | Path,
    cameras: Sequence[str] = contract.CAMERAS,
    index: int | None = None,
) -> ParsedFrame:
    """Like :func:`parse_frame`, but a bad ego status, route or camera is returned as a problem of the
    :class:`ParsedFrame` instead of raised: only a bad token, timestamp or pose raises (FrameError)."""
    path = log_path
    token = _frame_token(raw, path, index)
    timestamp = raw["timestamp"]
    if isinstance(timestamp, bool) or not isinstance(timestamp, (int, np.integer)):
        raise FrameError(f"timestamp must be an integer (microseconds), got {timestamp!r}", path=path, token=token)
    pose = _frame_pose(raw, path, token)
    dyn, command, ego_problem = _ego_fields(raw, path, token)
    roadblocks: tuple[str, ...] = ()
    route_problem = camera_problem = None
    try:
        roadblocks = _roadblocks(raw, path, token)
    except FrameError as exc:
        route_problem = exc
    cams: dict[str, CameraRecord] = {}
    try:
        cams = _frame_cameras(raw.get("cams"), cameras, path, token)
    except FrameError as exc:
        camera_problem = exc
    record = FrameRecord(
        token=token, log_name=str(raw["log_name"]), timestamp=int(timestamp), pose=pose,
        velocity=dyn[:2].copy(), acceleration=dyn[2:].copy(), driving_command=command.astype(np.int64),
        roadblock_ids=roadblocks, cameras=cams, ego_known=ego_problem is None,
    )
    return ParsedFrame(record, ego_problem, route_problem, camera_problem)


def _ego_fields(raw: dict[str, Any], path, token: str) -> tuple[np.ndarray, np.ndarray, FrameError | None]:
    """(dynamics (4,), command one-hot, problem): NaN dynamics, the "unknown" command where unusable; each
    is kept when only the other is bad (the sample's command does not depend on the dynamics)."""
    dyn, command, problem = np.full(4, np.nan), _UNKNOWN_COMMAND, None
    try:
        dyn = _as_array(_required(raw, "ego_dynamic_state", path, token), (4,),
                        "ego_dynamic_state [vx, vy, ax, ay]", path=path, token=token)
    except FrameError as exc:
        problem = exc
    try:
        command = _driving_command(raw, path, token)
    except FrameError as exc:
        problem = problem or exc
    return dyn, command, problem


#: The command of an entry whose own command is unusable: "unknown", the last of cache.sample.COMMAND_NAMES.
_UNKNOWN_COMMAND = np.eye(contract.NUM_COMMANDS, dtype=np.int64)[contract.NUM_COMMANDS - 1]


def _required(raw: dict[str, Any], key: str, path, token: str) -> Any:
    if key not in raw:
        raise FrameError(f"missing key {key!r}", path=path, token=token)
    return raw[key]


def _roadblocks(raw: dict[str, Any], path, token: str) -> tuple[str, ...]:
    roadblocks = _required(raw, "roadblock_ids", path, token)
    if roadblocks is None or isinstance(roadblocks, str) or not hasattr(roadblocks, "__len__"):
        raise FrameError(f"roadblock_ids must be a list of ids, got {roadblocks!r}", path=path, token=token)
    return tuple(str(r) for r in roadblocks)


def _frame_token(raw: Any, path, index: int | None) -> str:
    """The frame's token, once the entry is a dict with a token and every core key."""
    token = raw.get("token") if isinstance(raw, dict) else None
    if not isinstance(raw, dict):
        raise FrameError(f"frame {index} is a {type(raw).__name__}, expected a dict", path=path)
    if not isinstance(token, str) or not token:
        where = f"frame {index}: " if index is not None else ""
        raise FrameError(f"{where}missing or invalid 'token': {token!r}", path=path)
    for key in _CORE_KEYS:
        if key not in raw:
            raise FrameError(f"missing key {key!r}", path=path, token=token)
    return token


def _frame_pose(raw: dict[str, Any], path, token: str) -> np.ndarray:
    """(x, y, heading) of the ego in the global frame, heading as NAVSIM takes it (pyquaternion's yaw)."""
    translation = _as_array(
        raw["ego2global_translation"], (3,), "pose (ego2global_translation)", path=path, token=token
    )
    quat = _as_array(
        raw["ego2global_rotation"], (4,), "pose (ego2global_rotation [qw,qx,qy,qz])", path=path, token=token
    )
    if np.dot(quat, quat) < 1e-12:
        raise FrameError(f"pose (ego2global_rotation) is a zero quaternion: {quat.tolist()}", path=path, token=token)
    return np.array([translation[0], translation[1], quaternion_yaw(quat)], dtype=np.float64)


def _driving_command(raw: dict[str, Any], path, token: str) -> np.ndarray:
    """The driving command, a one-hot in the sample contract's command order."""
    n = contract.NUM_COMMANDS
    value = _required(raw, "driving_command", path, token)
    try:
        command = np.asarray(value)
        valid_command = command.shape == (n,) and np.all((command == 0) | (command == 1)) and int(command.sum()) == 1
    except (TypeError, ValueError):
        valid_command = False
    if not valid_command:
        raise FrameError(
            f"driving_command must be a one-hot of {n} ({', '.join(contract.COMMAND_NAMES)}), got {value!r}",
            path=path, token=token,
        )
    return command


def _frame_cameras(cams_raw: Any, cameras: Sequence[str], path, token: str) -> dict[str, CameraRecord]:
    """The configured cameras of the frame, in order; every one must be there."""
    if cams_raw is None:
        raise MissingCameraError("missing key 'cams'", path=path, token=token)
    if not isinstance(cams_raw, dict):
        raise MissingCameraError(f"'cams' must be a dict of cameras, got {type(cams_raw).__name__}",
                                 path=path, token=token)
    cams: dict[str, CameraRecord] = {}
    for name in cameras:
        if name not in cams_raw:
            raise MissingCameraError(
                f"frame has no camera {name} (it has: {sorted(cams_raw)})", path=path, token=token, camera=name
            )
        cams[name] = _parse_camera(name, cams_raw[name], path=path, token=token)
    return cams


def read_log(pkl_path: str | Path, *, cameras: Sequence[str] = contract.CAMERAS) -> list[FrameRecord]:
    """:func:`load_log` + :func:`parse_frame` for every frame: the typed frames of one log."""
    raw_frames = load_log(pkl_path)
    return [parse_frame(raw, log_path=pkl_path, cameras=cameras, index=i) for i, raw in enumerate(raw_frames)]
