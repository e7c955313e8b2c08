"""An ego-status-only planner baseline: a small MLP from the current frame's velocity, acceleration and driving
command to the 8 future poses (x, y, heading), after NAVSIM's ``EgoStatusMLP`` agent. It sees no camera, so a
camera-based planner that does not beat it is not using its cameras for anything the ego status does not say.

``fit(ego_status, command, targets)`` trains it (seeded, a fixed number of Adam steps, on the CPU), ``predict``
plans with it; ``training_arrays(cache)`` reads what a fit needs from a cache (current-frame ego status,
command, trajectory targets; never images or features). ``wam-train eval --fit-ego-baseline TRAIN_CACHE`` fits
it at evaluation time (the trainer does not train it alongside the model).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from cache.reader import CacheReader
from cache.sample import ACCELERATION_SLICE, NUM_COMMANDS, NUM_TRAJECTORY_POSES, VELOCITY_SLICE
from latentwam.errors import LatentWAMError

HIDDEN = 128
"""Width of the two hidden layers: the input is 8 numbers, so a few thousand weights per layer already fit
every command's speed-dependent curve; NAVSIM's 512 buys nothing here and costs 16x the CPU time."""

STEPS = 2000
"""Adam steps of a fit: enough for the training loss to flatten on NAVSIM-sized data (a few seconds on CPU)."""

BATCH = 4096
"""Samples per step: the whole set when it is smaller (full-batch), else a seeded draw, so a fit on a
100k-sample training cache takes as long as one on 4k samples."""

LR = 1e-3
SEED = 0
READ_CHUNK = 8192
"""Samples per ``get_batch`` when reading a training cache (bounds the RAM of the per-frame arrays)."""


class EgoBaselineError(LatentWAMError):
    """No usable training samples, or arrays of mismatching shapes."""

    def __init__(self, message: str, *, path: str | None = None, expected=None, actual=None):
        super().__init__(f"{path}: {message}" if path else message)
        self.path, self.expected, self.actual = path, expected, actual


@dataclass
class EgoMLP:
    """The fitted network and the standardisation of its inputs and targets (training-set statistics)."""

    net: nn.Sequential
    in_mean: np.ndarray  # (4,) velocity and acceleration
    in_std: np.ndarray
    out_mean: np.ndarray  # (P, 3)
    out_std: np.ndarray
    num_samples: int
    final_loss: float


def _inputs(ego_status: np.ndarray, command: np.ndarray, mean: np.ndarray, std: np.ndarray) -> torch.Tensor:
    """(N, 8) ego status and (N,) command -> (N, 8) standardised velocity/acceleration + command one-hot."""
    motion = np.concatenate([ego_status[:, VELOCITY_SLICE], ego_status[:, ACCELERATION_SLICE]], axis=1)
    onehot = np.eye(NUM_COMMANDS, dtype=np.float32)[np.asarray(command, np.int64)]
    x = np.concatenate([(motion - mean) / std, onehot], axis=1)
    return torch.from_numpy(x.astype(np.float32))


def _check(ego_status: np.ndarray, command: np.ndarray, targets: np.ndarray | None = None) -> None:
    n = len(ego_status)
    if ego_status.ndim != 2 or ego_status.shape[1] != 8 or command.shape != (n,):
        raise EgoBaselineError("ego_status must be (N, 8) and command (N,)", expected="(N, 8), (N,)",
                               actual=(ego_status.shape, command.shape))
    if targets is not None and targets.shape != (n, NUM_TRAJECTORY_POSES, 3):
        raise EgoBaselineError("targets must be (N, 8, 3)", expected=(n, NUM_TRAJECTORY_POSES, 3),
                               actual=targets.shape)


def fit(ego_status: np.ndarray, command: np.ndarray, targets: np.ndarray) -> EgoMLP:
    """Fit the MLP on (N, 8) current-frame ego status, (N,) command and (N, 8, 3) target poses (all finite).
    Deterministic: the same arrays give the same weights (same torch build and thread count); the global
    torch RNG is left as it was."""
    _check(ego_status, command, targets)
    if len(ego_status) == 0:
        raise EgoBaselineError("no training samples to fit the ego-status baseline on", expected=">= 1", actual=0)
    ego_status, targets = ego_status.astype(np.float64), targets.astype(np.float64)
    motion = np.concatenate([ego_status[:, VELOCITY_SLICE], ego_status[:, ACCELERATION_SLICE]], axis=1)
    in_mean, in_std = motion.mean(0), np.maximum(motion.std(0), 1e-3)
    out_mean, out_std = targets.mean(0), np.maximum(targets.std(0), 1e-3)
    x = _inputs(ego_status, command, in_mean, in_std)
    y = torch.from_numpy(((targets - out_mean) / out_std).reshape(len(targets), -1).astype(np.float32))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(SEED)
        net = nn.Sequential(nn.Linear(x.shape[1], HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, HIDDEN), nn.ReLU(),
                            nn.Linear(HIDDEN, y.shape[1]))
    gen = torch.Generator().manual_seed(SEED)
    opt = torch.optim.Adam(net.parameters(), lr=LR)
    loss = torch.zeros(())
    with torch.enable_grad():
        for _ in range(STEPS):
            sel = torch.randint(len(x), (BATCH,), generator=gen) if len(x) > BATCH else slice(None)
            loss = nn.functional.mse_loss(net(x[sel]), y[sel])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    net.eval()
    return EgoMLP(net, in_mean, in_std, out_mean, out_std, num_samples=len(x), final_loss=float(loss.detach()))


def predict(model: EgoMLP, ego_status: np.ndarray, command: np.ndarray) -> np.ndarray:
    """(N, 8) current-frame ego status, (N,) command -> (N, 8, 3) planned poses."""
    _check(ego_status, command)
    with torch.no_grad():
        out = model.net(_inputs(ego_status.astype(np.float64), command, model.in_mean, model.in_std)).numpy()
    return out.reshape(len(out), NUM_TRAJECTORY_POSES, 3).astype(np.float64) * model.out_std + model.out_mean


def training_arrays(cache: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ego status (N, 8), command (N,), targets (N, 8, 3)) of the samples of ``cache`` whose target is finite
    and whose current-frame ego status is known; read without images or features, ``READ_CHUNK`` samples at
    a time."""
    reader = CacheReader(cache, images=False, features=False)
    status, cmds, trajs = [], [], []
    for start in range(0, len(reader), READ_CHUNK):
        b = reader.get_batch(np.arange(start, min(start + READ_CHUNK, len(reader))))
        rows = np.arange(len(b["command"]))
        keep = b["trajectory_valid"] & b["ego_valid"][rows, b["current_index"]]
        status.append(b["ego_status"][rows, b["current_index"]][keep])
        cmds.append(b["command"][keep])
        trajs.append(b["trajectory"][keep])
    if not status or not sum(len(c) for c in cmds):
        raise EgoBaselineError("no sample with a finite trajectory target and a known ego status to fit the "
                               "ego-status baseline on", path=str(cache), expected=">= 1 sample", actual=0)
    return np.concatenate(status), np.concatenate(cmds), np.concatenate(trajs)


__all__ = ["BATCH", "EgoBaselineError", "EgoMLP", "HIDDEN", "STEPS", "fit", "predict", "training_arrays"]
