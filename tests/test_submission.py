"""The NAVSIM submission pickle: structure, class references and numpy-1.x loadability.

The pickle is loaded in a fresh interpreter where the only `navsim` / `nuplan` on sys.path are small
modules with the devkit's exact module paths and class names (the devkit's Trajectory asserts its shape in
__post_init__, so ours does too). That checks the real bytes' class references, not our writer's objects.
"""

from __future__ import annotations

import json
import pickle
import subprocess
import sys

import numpy as np
import pytest

from latentwam.submission import SubmissionError, pickle_globals, write_submission

STUB_TRAJECTORY = '''
from dataclasses import dataclass
import numpy as np
from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

@dataclass
class Trajectory:
    poses: np.ndarray
    trajectory_sampling: TrajectorySampling = TrajectorySampling(time_horizon=4, interval_length=0.5)

    def __post_init__(self):
        assert self.poses.ndim == 2 and self.poses.shape[0] == self.trajectory_sampling.num_poses
        assert self.poses.shape[1] == 3
'''

STUB_SAMPLING = '''
from dataclasses import dataclass
from typing import Optional

@dataclass
class TrajectorySampling:
    num_poses: Optional[int] = None
    time_horizon: Optional[float] = None
    interval_length: Optional[float] = None

    def __post_init__(self):
        if self.num_poses is None:
            self.num_poses = int(self.time_horizon / self.interval_length)

    def __hash__(self):  # nuplan defines it too (the class is a non-frozen dataclass used as a default)
        return hash((self.num_poses, self.time_horizon, self.interval_length))
'''

LOADER = '''
import json, pickle, sys
import numpy as np
from navsim.common.dataclasses import Trajectory
from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
with open(sys.argv[1], "rb") as f:
    sub = pickle.load(f)
out = {"keys": sorted(sub), "stage_lens": [len(sub["first_stage_predictions"]), len(sub["second_stage_predictions"])]}
trajs = {**sub["first_stage_predictions"][0], **sub["second_stage_predictions"][0]}
for tok, t in trajs.items():
    assert type(t) is Trajectory, type(t)
    assert type(t.trajectory_sampling) is TrajectorySampling
    assert t.poses.flags.writeable and t.poses.dtype == np.float32
    t.poses[0, 0] += 0.0  # NAVSIM's interpolation may write; the array must be writable
out["poses"] = {tok: t.poses.tolist() for tok, t in trajs.items()}
out["sampling"] = [[t.trajectory_sampling.num_poses, t.trajectory_sampling.time_horizon,
                    t.trajectory_sampling.interval_length] for t in trajs.values()]
out["team"] = {k: sub[k] for k in ("team_name", "authors", "email", "institution", "country / region")}
print(json.dumps(out))
'''


def _write_stubs(root):
    for pkg in ("navsim", "navsim/common", "nuplan", "nuplan/planning", "nuplan/planning/simulation",
                "nuplan/planning/simulation/trajectory"):
        (root / pkg).mkdir(parents=True, exist_ok=True)
        (root / pkg / "__init__.py").write_text("")
    (root / "navsim/common/dataclasses.py").write_text(STUB_TRAJECTORY)
    (root / "nuplan/planning/simulation/trajectory/trajectory_sampling.py").write_text(STUB_SAMPLING)


def _run(args, cwd, pythonpath=None):
    env = {"PATH": "/usr/bin:/bin", "PYTHONNOUSERSITE": "1"}
    if pythonpath:
        env["PYTHONPATH"] = str(pythonpath)
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True)


@pytest.fixture()
def submission(tmp_path):
    rng = np.random.default_rng(0)
    first = {f"{i:016x}": rng.normal(size=(8, 3)).astype(np.float64) for i in range(3)}
    second = {f"{i:017x}": rng.normal(size=(8, 3)).astype(np.float32) for i in range(2)}
    path = write_submission(
        tmp_path / "out" / "submission.pkl", first, second, team_name="team", authors=["A", "B"],
        email="a@b.c", institution="inst", country_region="Germany",
    )
    return path, first, second


def test_submission_loads_with_devkit_classes_in_fresh_process(submission, tmp_path):
    path, first, second = submission
    stubs = tmp_path / "stubs"
    _write_stubs(stubs)
    (tmp_path / "load.py").write_text(LOADER)
    proc = _run([str(tmp_path / "load.py"), str(path)], cwd=tmp_path, pythonpath=stubs)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["keys"] == sorted(["team_name", "authors", "email", "institution", "country / region",
                                  "first_stage_predictions", "second_stage_predictions"])
    assert out["stage_lens"] == [1, 1]
    assert out["team"]["country / region"] == "Germany" and out["team"]["authors"] == ["A", "B"]
    assert all(s == [8, 4.0, 0.5] for s in out["sampling"])
    for tok, poses in {**first, **second}.items():
        np.testing.assert_array_equal(np.asarray(out["poses"][tok], np.float32), poses.astype(np.float32))


def test_submission_references_devkit_paths_not_local_classes(submission, tmp_path):
    path, _, _ = submission
    # Without the devkit on the path the pickle must fail on navsim: it points at the devkit, not at us.
    proc = _run(["-c", f"import pickle; pickle.load(open({str(path)!r}, 'rb'))"], cwd=tmp_path)
    assert proc.returncode != 0 and "No module named 'navsim'" in proc.stderr
    assert "navsim" not in sys.modules  # the writer removed its temporary module entries


def test_submission_opcodes_are_numpy1_loadable(submission):
    path, _, _ = submission
    data = path.read_bytes()
    assert b"numpy._core" not in data
    assert set(pickle_globals(data)) == {
        ("navsim.common.dataclasses", "Trajectory"),
        ("nuplan.planning.simulation.trajectory.trajectory_sampling", "TrajectorySampling"),
        ("numpy", "ndarray"),
        ("builtins", "bytearray"),
    }
    assert data[:2] == b"\x80\x04"  # protocol 4, readable by NAVSIM's Python 3.9
    # A plain numpy-2 pickle of the same array is what we avoid: its reference is numpy._core.
    assert ("numpy._core.multiarray", "_reconstruct") in pickle_globals(pickle.dumps(np.zeros(3), protocol=4))


def test_submission_rejects_bad_shapes(tmp_path):
    with pytest.raises(SubmissionError, match=r"shape \(8, 3\)"):
        write_submission(tmp_path / "submission.pkl", {"a" * 16: np.zeros((6, 3))}, team_name="t",
                         authors="a", email="e", institution="i", country_region="c")
    assert not (tmp_path / "submission.pkl").exists()
