"""NAVSIM v2 submission pickle, written without navsim, nuplan or numpy 1.x installed.

Format (what navsim's `navsim/planning/script/run_create_submission_pickle.py` writes): ``pickle.dump`` of

    {"team_name", "authors", "email", "institution", "country / region",      # exact key, spaces and slash
     "first_stage_predictions":  [ {token16: Trajectory, ...} ],              # a list with ONE dict
     "second_stage_predictions": [ {token17: Trajectory, ...} ]}

where ``Trajectory`` is ``navsim.common.dataclasses.Trajectory(poses (8, 3), trajectory_sampling)`` and the
sampling is ``nuplan.planning.simulation.trajectory.trajectory_sampling.TrajectorySampling(num_poses=8,
time_horizon=4.0, interval_length=0.5)``; both are plain dataclasses, so the pickle holds a class reference
by module path plus the instance ``__dict__``.

Two compatibility rules shape this writer:

* Class references. Pickle stores ``module.qualname``. When navsim / nuplan are importable we use their
  real classes; otherwise we use stand-ins that carry the exact module path and class name, and put them in
  ``sys.modules`` only for the duration of the dump (the pickler checks that the name resolves to the very
  object it saves). Loading then needs the real devkit, which is what the NAVSIM scorer has.
* numpy. numpy >= 2 pickles arrays through ``numpy._core.multiarray._reconstruct``, which numpy 1.x (the
  NAVSIM environment pins 1.23.4) cannot import (numpy/numpy#28340). We therefore reduce every array to
  ``numpy.ndarray(shape, dtype_str, bytearray(data))``: only ``numpy.ndarray`` and ``builtins.bytearray``
  are referenced, both of which exist under those names in every numpy release, and the loaded array is
  writable because its buffer is a bytearray.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import io
import os
import pickle
import sys
import types
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from latentwam.errors import LatentWAMError
from wamcore.pickle_scan import pickle_globals

TRAJECTORY_MODULE = "navsim.common.dataclasses"
SAMPLING_MODULE = "nuplan.planning.simulation.trajectory.trajectory_sampling"
NUM_POSES = 8
TIME_HORIZON_S = 4.0
INTERVAL_LENGTH_S = 0.5
PICKLE_PROTOCOL = 4  # the default protocol of the NAVSIM environment's Python 3.9
TEAM_KEYS = ("team_name", "authors", "email", "institution", "country / region")


class SubmissionError(LatentWAMError):
    """A submission cannot be written or does not have NAVSIM's structure."""


@dataclasses.dataclass
class _StandInTrajectorySampling:
    num_poses: int
    time_horizon: float
    interval_length: float


@dataclasses.dataclass
class _StandInTrajectory:
    poses: np.ndarray
    trajectory_sampling: Any


_StandInTrajectorySampling.__module__ = SAMPLING_MODULE
_StandInTrajectorySampling.__name__ = _StandInTrajectorySampling.__qualname__ = "TrajectorySampling"
_StandInTrajectory.__module__ = TRAJECTORY_MODULE
_StandInTrajectory.__name__ = _StandInTrajectory.__qualname__ = "Trajectory"


def _real_class(module: str, name: str) -> type | None:
    if module in sys.modules and getattr(sys.modules[module], "__file__", None) is None:
        return None  # a stand-in module of ours, not the devkit
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):
        return None


@contextlib.contextmanager
def _classes() -> Iterator[tuple[type, type]]:
    """Yield (Trajectory, TrajectorySampling): the devkit's classes if installed, else stand-ins that are
    resolvable under the devkit's module paths while the context is open."""
    real_traj = _real_class(TRAJECTORY_MODULE, "Trajectory")
    real_samp = _real_class(SAMPLING_MODULE, "TrajectorySampling")
    installed: list[str] = []
    try:
        for module, cls, real in (
            (TRAJECTORY_MODULE, _StandInTrajectory, real_traj),
            (SAMPLING_MODULE, _StandInTrajectorySampling, real_samp),
        ):
            if real is not None:
                continue
            parts = module.split(".")
            for i in range(1, len(parts) + 1):
                name = ".".join(parts[:i])
                if name not in sys.modules:
                    sys.modules[name] = types.ModuleType(name)
                    installed.append(name)
                if i > 1:
                    setattr(sys.modules[".".join(parts[: i - 1])], parts[i - 1], sys.modules[name])
            setattr(sys.modules[module], cls.__name__, cls)
        yield (real_traj or _StandInTrajectory, real_samp or _StandInTrajectorySampling)
    finally:
        for name in reversed(installed):
            del sys.modules[name]


class _Numpy1Pickler(pickle.Pickler):
    """Pickles numpy arrays as ``numpy.ndarray(shape, dtype, bytearray)`` (see the module docstring)."""

    def reducer_override(self, obj: Any) -> Any:
        if isinstance(obj, np.ndarray):
            if obj.dtype.hasobject:
                raise SubmissionError(f"cannot write an object array of dtype {obj.dtype}")
            arr = np.ascontiguousarray(obj)
            return np.ndarray, (tuple(int(s) for s in arr.shape), arr.dtype.str, bytearray(arr.tobytes()))
        if isinstance(obj, np.generic):
            return type(obj.item()), (obj.item(),)  # numpy scalars become Python scalars
        return NotImplemented


def make_trajectory(poses: np.ndarray, cls_traj: type, cls_sampling: type) -> Any:
    """One NAVSIM ``Trajectory`` of 8 (x, y, heading) poses local to the current ego rear axle."""
    poses = np.asarray(poses, dtype=np.float32)
    if poses.shape != (NUM_POSES, 3):
        raise SubmissionError(f"a trajectory must have shape ({NUM_POSES}, 3), got {poses.shape}")
    if not np.isfinite(poses).all():
        raise SubmissionError("a trajectory has non-finite poses")
    sampling = cls_sampling(num_poses=NUM_POSES, time_horizon=TIME_HORIZON_S, interval_length=INTERVAL_LENGTH_S)
    return cls_traj(poses=poses, trajectory_sampling=sampling)


def _check_tokens(predictions: Mapping[str, np.ndarray], stage: str) -> None:
    for token in predictions:
        if not isinstance(token, str) or not token:
            raise SubmissionError(f"{stage}: token {token!r} is not a non-empty string")


def write_submission(
    path: str | Path,
    first_stage: Mapping[str, np.ndarray],
    second_stage: Mapping[str, np.ndarray] | None = None,
    *,
    team_name: str,
    authors: str | list[str],
    email: str,
    institution: str,
    country_region: str,
) -> Path:
    """Write a NAVSIM v2 submission pickle atomically (temp file + rename).

    Args:
        path: output file; NAVSIM's upload expects the name ``submission.pkl``.
        first_stage: token -> (8, 3) poses for the original scenes.
        second_stage: token -> (8, 3) poses for the synthetic (stage-two) scenes, empty when not given.

    Returns:
        The path written.
    """
    path = Path(path)
    second_stage = second_stage or {}
    _check_tokens(first_stage, "first_stage_predictions")
    _check_tokens(second_stage, "second_stage_predictions")
    if not first_stage:
        raise SubmissionError("no first-stage predictions to write")
    buf = io.BytesIO()
    with _classes() as (cls_traj, cls_sampling):
        submission = {
            "team_name": str(team_name),
            "authors": authors if isinstance(authors, list) else str(authors),
            "email": str(email),
            "institution": str(institution),
            "country / region": str(country_region),
            "first_stage_predictions": [
                {str(t): make_trajectory(p, cls_traj, cls_sampling) for t, p in first_stage.items()}
            ],
            "second_stage_predictions": [
                {str(t): make_trajectory(p, cls_traj, cls_sampling) for t, p in second_stage.items()}
            ],
        }
        _Numpy1Pickler(buf, protocol=PICKLE_PROTOCOL).dump(submission)
    data = buf.getvalue()
    bad = [g for g in pickle_globals(data) if g[0].startswith("numpy._core")]
    assert not bad, f"writer emitted numpy-2-only references {bad}"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path
