"""Checkpoints are shared between people: loading one (``run --resume``, ``eval``, ``predict``, ``visualize``)
must never run code from the file, and the refusal names the file."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
import torch

from latentwam.checkpoint import CheckpointError, capture_rng_state, load_checkpoint, restore_rng_state


class _Payload:
    """What a crafted checkpoint carries: unpickling it calls ``open(marker, "w")``, i.e. runs code."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def _crafted(tmp_path: Path, marker: Path) -> Path:
    path = tmp_path / "checkpoints" / "step-00000001.pt"
    path.parent.mkdir()
    torch.save({"format_version": 1, "step": 1, "model": {}, "config": {}, "payload": _Payload(marker)}, path)
    return path


def test_a_crafted_checkpoint_runs_nothing_and_the_error_names_the_file(tmp_path):
    marker = tmp_path / "ran"
    path = _crafted(tmp_path, marker)
    # The file is a real attack: a plain unpickling runs the payload.
    torch.load(path, weights_only=False)
    assert marker.exists()
    marker.unlink()
    for given in (path, tmp_path):  # the file, or the run directory (its latest checkpoint)
        with pytest.raises(CheckpointError, match=str(path)):
            load_checkpoint(given)
        assert not marker.exists()


def test_rng_state_round_trips_through_a_weights_only_load(tmp_path):
    state = capture_rng_state()
    expected = (random.random(), float(np.random.rand()), float(torch.rand(1)))
    torch.save({"rng": state}, tmp_path / "s.pt")
    restore_rng_state(torch.load(tmp_path / "s.pt", weights_only=True)["rng"])
    assert (random.random(), float(np.random.rand()), float(torch.rand(1))) == expected


def test_a_checkpoint_written_before_the_rng_state_was_a_tensor_still_loads(tmp_path):
    """Older checkpoints hold numpy's RNG state as an array: numpy's array reconstruction is allowed (it builds
    data only), so they still resume exactly."""
    old_rng = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    expected = (random.random(), float(np.random.rand()), float(torch.rand(1)))
    path = tmp_path / "step-00000001.pt"
    torch.save({"format_version": 1, "step": 1, "model": {}, "config": {}, "rng": [old_rng]}, path)
    state = load_checkpoint(path)
    restore_rng_state(state["rng"][0])
    assert (random.random(), float(np.random.rand()), float(torch.rand(1))) == expected
