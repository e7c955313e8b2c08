"""Training checkpoints: one file per saved step, written atomically, pruned to the latest k.

Layout under a run directory::

    <out>/checkpoints/step-00001000.pt     # torch.save of one dict, see below
    <out>/checkpoints/step-00002000.pt

A file is written to a temporary name in the same directory, fsynced and renamed into place, so a crash
mid-save never leaves a truncated ``step-*.pt`` and never touches an older checkpoint: the name itself is
the completion marker (cf. torchtitan's ``.metadata``).

The dict holds everything an exact continuation needs: ``format_version``, ``step``, ``model`` (the
unwrapped module's state dict, EMA target included where the model owns it), ``optimizer``, ``schedule``
(the LR schedule's parameters and position), ``sampler`` (epoch and samples consumed per rank), ``rng``
(Python, numpy, torch CPU and CUDA states of every rank), ``world_size``, ``config`` (the resolved
experiment config; ``load_checkpoint`` brings one recorded in an earlier form to the current one) and
``code_version``.

Loading never runs code from the file: ``torch.load(weights_only=True)`` unpickles only tensors, containers
and plain values. Everything a checkpoint holds is of those kinds (the numpy RNG state is stored as a tensor);
files written before that (numpy arrays in the RNG state) load with numpy's array reconstruction allowed too,
which builds arrays and nothing else.
"""

from __future__ import annotations

import os
import random
import re
import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from latentwam.config import experiment_from_dict, migrate_recorded
from latentwam.errors import LatentWAMError
from wamcore.faults import fault_point
from wamcore.pickle_scan import weights_only_refusal
from wamcore.processes import owner_alive, owner_tag, this_host
from latentwam.model import build_model

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
_STEP_RE = re.compile(r"^step-(\d{8})\.pt$")
# The temp file of a save: ".step-NNNNNNNN.pt.tmp<pid>@<host>" (files of earlier versions lack "@<host>").
_TEMP_RE = re.compile(r"^\.step-\d{8}\.pt\.tmp(\d+)(?:@(.+))?$")
REQUIRED_KEYS = ("format_version", "step", "model", "config")


# What unpickling a numpy array needs (checkpoints written before the numpy RNG state became a tensor): the
# array reconstruction and the dtype, which build data and call nothing else.
_OLD_FORMAT_GLOBALS: list[Any] = [np.ndarray, np.dtype, type(np.dtype(np.uint32)),
                                  getattr(np, "_core", np).multiarray._reconstruct]


class CheckpointError(LatentWAMError):
    """A checkpoint is missing, unreadable, of another format version, or incompatible with the run."""


def capture_rng_state() -> dict[str, Any]:
    """This process's RNG states (Python, numpy, torch CPU, and CUDA when initialised)."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    state = {
        "python": random.getstate(),
        # numpy's Mersenne-Twister key as a tensor: a checkpoint holds only what weights_only loading accepts
        "numpy": (kind, torch.from_numpy(np.asarray(keys, np.uint32).astype(np.int64)), pos, has_gauss, gauss),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    random.setstate(tuple(s if not isinstance(s, list) else tuple(s) for s in state["python"]))
    kind, keys, pos, has_gauss, gauss = state["numpy"]
    keys = keys.numpy() if isinstance(keys, torch.Tensor) else keys  # a tensor, or an array in older files
    np.random.set_state((kind, np.asarray(keys, np.uint32), pos, has_gauss, gauss))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def checkpoint_path(directory: str | Path, step: int) -> Path:
    return Path(directory) / f"step-{step:08d}.pt"


def list_checkpoints(directory: str | Path) -> list[tuple[int, Path]]:
    """(step, path) of the complete checkpoints in ``directory``, oldest first."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = []
    for p in directory.iterdir():
        m = _STEP_RE.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found)


def _candidates(path: Path) -> list[Path]:
    """The checkpoints a directory argument means, newest first: those of ``<path>/checkpoints`` (a run
    directory) or else of ``path`` itself."""
    for directory in (path / "checkpoints", path):
        found = list_checkpoints(directory)
        if found:
            return [p for _, p in reversed(found)]
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint file or directory")
    raise CheckpointError(f"{path}: no step-NNNNNNNN.pt checkpoint in it or in its checkpoints/ folder")


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Write ``state`` to ``path`` atomically (temp file in the same directory, fsync, rename)."""
    path = Path(path)
    for key in REQUIRED_KEYS:
        assert key in state, f"checkpoint state lacks {key!r}"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{owner_tag()}")
    try:
        with open(tmp, "wb") as f:
            fault_point(f"before_write:{path}")
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        fault_point(f"before_rename:{path}")
        os.replace(tmp, path)
        fault_point(f"after_rename:{path}")
    finally:
        if tmp.exists():
            tmp.unlink()
    try:  # make the rename itself durable
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass
    return path


class CheckpointUnreadableError(CheckpointError):
    """A checkpoint file cannot be unpickled (truncated, overwritten, not a torch file, or holding code);
    ``reason`` is the loader's own first line."""

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`; errors name the file and the problem. Given a
    directory, the latest checkpoint in it; when that one cannot be read (a disk that filled up, a copy cut
    short), the newest readable earlier one, saying so on stderr in one line naming both files. A file given
    by name is read or refused, never replaced by another."""
    path = Path(path)
    if path.is_file():
        return _load_file(path, map_location)
    candidates = _candidates(path)
    first: CheckpointUnreadableError | None = None
    for candidate in candidates:
        try:
            state = _load_file(candidate, map_location)
        except CheckpointUnreadableError as exc:
            first = first or exc
            continue
        if first is not None:
            logger.warning("the latest checkpoint %s cannot be read (%s); using the previous one, %s",
                           candidates[0], first.reason, candidate)
        return state
    assert first is not None
    raise first


def _load_file(path: Path, map_location: str | torch.device) -> dict[str, Any]:
    try:
        # Only tensors, containers and plain values (and, for files written before the numpy RNG state was
        # a tensor, numpy arrays): a crafted pickle that would run code is refused, not run.
        with torch.serialization.safe_globals(_OLD_FORMAT_GLOBALS):
            state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises several unrelated types for a corrupt file
        refused = weights_only_refusal(path, exc, _OLD_FORMAT_GLOBALS)  # a crafted file: one line, no unsafe advice
        if refused is not None:
            raise CheckpointUnreadableError(f"{path}: refused: {refused}", refused) from None
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CheckpointUnreadableError(f"{path}: cannot read checkpoint: {exc}", reason) from exc
    if not isinstance(state, dict) or any(k not in state for k in REQUIRED_KEYS):
        raise CheckpointError(f"{path}: not a Latent-WAM checkpoint (expected keys {list(REQUIRED_KEYS)})")
    if state["format_version"] != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format_version {state['format_version']} is not the supported {FORMAT_VERSION}"
        )
    state["config"] = migrate_recorded(state["config"])  # the current config form, whichever this file holds
    state["path"] = str(path)
    return state


class CheckpointManager:
    """Owns the checkpoint policy: save every ``every`` steps and at the end, keep the latest ``keep``."""

    def __init__(self, directory: str | Path, *, every: int, keep: int):
        self.directory = Path(directory)
        self.every = every
        self.keep = keep

    def due(self, step: int, *, last: bool = False) -> bool:
        return last or (self.every > 0 and step % self.every == 0)

    def save(self, step: int, state: dict[str, Any]) -> Path:
        path = save_checkpoint(checkpoint_path(self.directory, step), state)
        self._prune()
        return path

    def latest(self) -> Path | None:
        found = list_checkpoints(self.directory)
        return found[-1][1] if found else None

    def _prune(self) -> None:
        remove_stale_checkpoint_temps(self.directory)
        if self.keep <= 0:
            return
        for _, old in list_checkpoints(self.directory)[: -self.keep]:
            try:
                old.unlink()
            except OSError:
                pass  # a checkpoint we fail to delete costs disk space, never the run


def remove_stale_checkpoint_temps(directory: str | Path) -> list[Path]:
    """Remove the temp files of saves whose process no longer runs (killed mid-save: the rename never came),
    keeping those of live writers and of other hosts (unknown). Returns the removed files."""
    directory = Path(directory)
    removed = []
    for p in directory.iterdir() if directory.is_dir() else ():
        m = _TEMP_RE.match(p.name)
        if m and owner_alive(int(m[1]), m[2] or this_host()) is False:
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def load_trained_model(path: str | Path, *, device: str | torch.device = "cpu"):
    """(model in eval mode on ``device``, its ``ExperimentConfig``, the checkpoint dict without tensors) from
    a training checkpoint. The architecture comes from the checkpoint's recorded config, never from the CLI."""
    state = load_checkpoint(path, map_location="cpu")
    try:
        experiment = experiment_from_dict(state["config"])
    except ValueError as exc:
        raise CheckpointError(f"{state['path']}: its recorded config no longer loads: {exc}") from exc
    model = build_model(experiment.model, load_weights=False)  # the checkpoint holds the trained weights
    missing, unexpected = model.load_state_dict(state["model"], strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{state['path']}: model weights do not fit the recorded config: missing "
                              f"{missing[:5]}, unexpected {unexpected[:5]}")
    model.to(device).eval()
    info = {k: v for k, v in state.items() if k not in ("model", "optimizer", "rng")}
    return model, experiment, info
